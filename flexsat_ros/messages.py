"""Topic names, QoS and conversions between the pure loop's numbers and standard ROS 2 messages.

Every topic name is relative, so a node namespace or a remap moves the whole set.
Times on the wire are integer nanoseconds of sim time (``builtin_interfaces/Time``).
"""
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

# Loop topics: every sample matters (lockstep waits for them, the bag keeps them), so reliable, with a
# writer history deep enough that a reader preempted for a while (a recorder on a loaded machine) can
# still be sent what it missed. Depth costs nothing per message here (bench/pingpong.py --depth).
LOOP_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1000,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

MEASUREMENT = 'flexsat/measurement'    # sensor_msgs/JointState, joint "pitch": psi [rad], psi_dot [rad/s]
REFERENCE = 'flexsat/reference'        # geometry_msgs/Vector3Stamped: x=v1, y=v2 [rad], z=v3 [rad/s]
TORQUE = 'flexsat/torque'              # geometry_msgs/WrenchStamped: torque.z = u [N m], body frame
TRUTH = 'flexsat/truth'                # sensor_msgs/JointState: pitch, p1..pN, tip, disturbance
CONTROLLER_STATE = 'flexsat/controller_state'  # sensor_msgs/JointState: e, ky_hat, U_hat_1..3, ...
CLOCK = '/clock'                       # rosgraph_msgs/Clock, from the plant in lockstep

BODY_FRAME = 'body'
DIAGNOSTICS = '/diagnostics'           # diagnostic_msgs/DiagnosticArray, run counters at 1 Hz and at the end
ORBIT_FRAME = 'orbit'                  # local vertical / local horizontal frame of the reference

MEASUREMENT_JOINT = 'pitch'
CONTROLLER_STATE_NAMES = ('e', 'ky_hat', 'U_hat_1', 'U_hat_2', 'U_hat_3', 'u', 'u_unlimited', 'saturated')


def truth_names(num_modes: int) -> list[str]:
    """Joint names of the truth stream: pitch, the modes, the tip and the disturbance torque."""
    return ['pitch', *(f'p{i}' for i in range(1, num_modes + 1)), 'tip', 'disturbance']


def to_ns(stamp) -> int:
    """builtin_interfaces/Time (or rosgraph Clock.clock) to integer nanoseconds."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def set_stamp(stamp, t_ns: int) -> None:
    stamp.sec, stamp.nanosec = divmod(t_ns, 1_000_000_000)

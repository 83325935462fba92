"""Topic names, QoS and conversions between the pure loop's numbers and standard ROS 2 messages.

Every topic name is relative, so a node namespace or a remap moves the whole set.
Times on the wire are integer nanoseconds of sim time (``builtin_interfaces/Time``).
"""
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

# Loop topics: every sample matters (lockstep waits for them), so reliable, small history.
LOOP_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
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

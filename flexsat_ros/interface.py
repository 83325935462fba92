"""The bus and bag interface of flexsat_ros, stated once: nodes, topics, types, QoS, frames, bag keys.

Plain data, no rclpy import, so bag-only tools (report, regress, campaign) load without ROS.
Every topic name is relative except /clock and /diagnostics, so a namespace or a remap moves the set.
Times on the wire are integer nanoseconds of sim time (``builtin_interfaces/Time``).
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Topic:
    name: str
    type: str          # pkg/msg/Type
    content: str


# Loop topics (reliable, volatile, publishers KEEP_LAST LOOP_QOS_DEPTH: a reader preempted for a while, such
# as a recorder on a loaded machine, is still sent what it missed; depth costs nothing per message; the loop
# nodes' readers KEEP_ALL, so what is lost is what a publisher dropped, reported and counted).
MEASUREMENT = Topic('flexsat/measurement', 'sensor_msgs/msg/JointState',
                    'joint pitch: position psi [rad], velocity psi_dot [rad/s]; stamp t_k')
REFERENCE = Topic('flexsat/reference', 'geometry_msgs/msg/Vector3Stamped',
                  'x = v1 = psi* [rad], y = v2 [rad], z = v3 = dv2/dt [rad/s]; frame orbit; stamp t_k')
TORQUE = Topic('flexsat/torque', 'geometry_msgs/msg/WrenchStamped',
               'torque.z = u [N m], frame body; stamped with the t_k it answers')
TRUTH = Topic('flexsat/truth', 'sensor_msgs/msg/JointState',
              'joints pitch, p1..pN, tip, disturbance; effort of pitch = torque applied over [t_k, t_k+1)')
CONTROLLER_STATE = Topic('flexsat/controller_state', 'sensor_msgs/msg/JointState',
                         'position of e, ky_hat, U_hat_1..3, u, u_unlimited, saturated')
RUN = Topic('flexsat/run', 'std_msgs/msg/Header',
            'latched run start from the plant: frame_id = run id, stamp = start time (sim, 0)')
CLOCK = Topic('/clock', 'rosgraph_msgs/msg/Clock', 'sim time t_k, from the plant')
DIAGNOSTICS = Topic('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray',
                    'node status: counters, faults by reason, level OK/WARN/ERROR; sim-time stamps')
PARAMETER_EVENTS = Topic('/parameter_events', 'rcl_interfaces/msg/ParameterEvent', 'parameter changes')
ROSOUT = Topic('/rosout', 'rcl_interfaces/msg/Log', 'node logs')

LOOP_TOPICS = (MEASUREMENT, REFERENCE, TORQUE, TRUTH, CONTROLLER_STATE, CLOCK)
RECORDED_TOPICS = (*LOOP_TOPICS, RUN, DIAGNOSTICS, PARAMETER_EVENTS, ROSOUT)
TOPIC_TYPES = {t.name: t.type for t in RECORDED_TOPICS}
#: role (short name) -> topic, as bag readers name the streams
ROLES = {'measurement': MEASUREMENT, 'reference': REFERENCE, 'torque': TORQUE, 'truth': TRUTH,
         'controller_state': CONTROLLER_STATE, 'clock': CLOCK}

# The link node's side of the torque path: the controller is remapped to publish here
# (flexsat/torque:=flexsat/link/torque); the link forwards, impaired, to flexsat/torque.
LINK_TORQUE = Topic('flexsat/link/torque', 'geometry_msgs/msg/WrenchStamped',
                    'the controller\'s torque before the link node (same content as flexsat/torque)')

LOOP_QOS_DEPTH = 1000
DIAGNOSTICS_QOS_DEPTH = 10

BODY_FRAME = 'body'      # spacecraft body frame (torque)
ORBIT_FRAME = 'orbit'    # local vertical / local horizontal frame of the reference

MEASUREMENT_JOINT = 'pitch'
CONTROLLER_STATE_NAMES = ('e', 'ky_hat', 'U_hat_1', 'U_hat_2', 'U_hat_3', 'u', 'u_unlimited', 'saturated')

# Nodes: name -> module (run with ``python -m``).
# The loop nodes declare their parameters from params.TABLE under the same name.
LOOP_NODES = ('reference', 'controller', 'plant')
NODES = {
    'plant': 'flexsat_ros.nodes.plant',
    'controller': 'flexsat_ros.nodes.controller',
    'reference': 'flexsat_ros.nodes.reference',
    'recorder': 'flexsat_ros.nodes.recorder',
    'replay': 'flexsat_ros.nodes.replay',
    'link': 'flexsat_ros.nodes.link',
}
#: node -> the executable setup.py installs (`ros2 run flexsat_ros <executable>`, a venv's bin/): the node's
#: name, but no name of a standard command (a bare `link` would shadow coreutils' link(1) on PATH)
EXECUTABLES = {**{name: name for name in NODES}, 'link': 'link_emulator'}

# Bag metadata.yaml custom_data keys (string values).
BAG_RUN_PARAMS = 'flexsat_ros/run_params'     # the run's resolved parameters, ROS params YAML
BAG_CASE = 'flexsat_ros/case'                 # case name (A1, ...) if given
BAG_RECORDER = 'flexsat_ros/recorder'         # who recorded, when
BAG_LOSS = 'flexsat_ros/loss'                 # YAML {topic: {published, recorded, lost, publishers}}
BAG_RUN_STATUS = 'flexsat_ros/run_status'     # YAML {complete, partial, reasons}: the recorder's verdict


def truth_names(num_modes: int) -> list[str]:
    """Joint names of the truth stream: pitch, the modes, the tip and the disturbance torque."""
    return ['pitch', *(f'p{i}' for i in range(1, num_modes + 1)), 'tip', 'disturbance']


def split_type(type_name: str) -> tuple[str, str]:
    """'pkg/msg/Type' (or 'pkg/Type') -> ('pkg', 'Type'); ValueError otherwise."""
    parts = type_name.split('/')
    if len(parts) == 3 and parts[1] == 'msg' and all(parts):
        return parts[0], parts[2]
    if len(parts) == 2 and all(parts):
        return parts[0], parts[1]
    raise ValueError(f'{type_name!r}: expected a message type pkg/msg/Type')


def to_ns(stamp) -> int:
    """builtin_interfaces/Time (or rosgraph Clock.clock) to integer nanoseconds."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def set_stamp(stamp, t_ns: int) -> None:
    stamp.sec, stamp.nanosec = divmod(t_ns, 1_000_000_000)


def status_name(node: str, namespace: str = '/') -> str:
    """The DiagnosticStatus name a node publishes on /diagnostics: 'flexsat plant', 'flexsat sat1/plant'."""
    ns = namespace.strip('/')
    return f'flexsat {ns}/{node}' if ns else f'flexsat {node}'


def status_values(status) -> dict:
    """A diagnostic_msgs/DiagnosticStatus as a dict: its key/values (numbers and booleans converted)
    plus 'level' (0 OK, 1 WARN, 2 ERROR) and 'message'."""
    out = {}
    for kv in status.values:
        text = kv.value
        if text in ('True', 'False'):
            out[kv.key] = text == 'True'
            continue
        for kind in (int, float):
            try:
                out[kv.key] = kind(text)
                break
            except ValueError:
                continue
        else:
            out[kv.key] = text
    level = status.level
    out.update(level=level if isinstance(level, int) else int.from_bytes(level, 'little'),
               message=status.message)
    return out

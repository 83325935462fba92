"""rclpy QoS profiles of the interface (flexsat_ros.interface states them as plain data)."""
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..interface import DIAGNOSTICS_QOS_DEPTH, LOOP_QOS_DEPTH

LOOP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=LOOP_QOS_DEPTH,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
# Latched: a node that joins late still gets the last run start.
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
DIAGNOSTICS_QOS = DIAGNOSTICS_QOS_DEPTH

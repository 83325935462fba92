"""rclpy QoS profiles of the interface (flexsat_ros.interface states them as plain data)."""
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..interface import DIAGNOSTICS_QOS_DEPTH, LOOP_QOS_DEPTH

LOOP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=LOOP_QOS_DEPTH,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
# A loop subscription's reader: every sample kept until the node takes it, so none is dropped unseen; one
# its publisher's queue dropped before delivery is reported as message_lost (nodes/peers.py counts it).
LOOP_READER_QOS = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)
# Latched: a node that joins late still gets the last run start.
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
DIAGNOSTICS_QOS = DIAGNOSTICS_QOS_DEPTH

"""Who publishes on a node's loop subscriptions: one node per topic, or the run is not to be trusted.

Jazzy's rclpy gives no publisher id per message (ros2/rclpy#1465), so the check is on the ROS graph: each
loop subscription's matched event (a publisher came or went) marks its topic, and the topic's publishers
are looked up by node name. A run's loop topic has one publishing node (a restarted node keeps its name);
publishers of a second node -- a replayed bag, another bench on the domain, a rogue -- are named in a
reason that makes the run unhealthy. Node names the graph has not learnt yet are looked up again at the
next check (``check``, on the node's status timer), and at the end (``check(final=True)``).

The same subscriptions count what never reached the node: a loop reader keeps every sample until taken
(qos.LOOP_READER_QOS), so a message is lost only when its publisher's queue dropped it first (a flood
faster than the node takes it), and the middleware reports that as message_lost: counted as fault 'lost'.
"""
from __future__ import annotations

from typing import Callable

from rclpy.event_handler import SubscriptionEventCallbacks

UNKNOWN = '_NODE_NAME_UNKNOWN_'


class PeerWatch:
    """``callbacks(topic)`` for each watched subscription. A topic whose publishers are of more than one
    node adds a reason to ``reasons`` (logged as an error), then ``then()`` is called; messages lost are
    counted in ``faults`` (nodes.faults.Faults)."""

    def __init__(self, node, faults, then: Callable[[], None] = lambda: None):
        self._node = node
        self._faults = faults
        self._then = then
        self.reasons: list[str] = []
        self._matched: dict[str, tuple[int, int]] = {}  # topic -> (publishers ever matched, matched now)
        self._named: dict[str, dict[tuple, str]] = {}   # topic -> {publisher gid: its node}
        self._pending: set[str] = set()                 # topics whose publishers are not all named
        self._reported: set[str] = set()
        self._lost: dict[str, int] = {}                 # topic -> messages lost so far

    def callbacks(self, topic: str) -> SubscriptionEventCallbacks:
        name = self._node.resolve_topic_name(topic)
        return SubscriptionEventCallbacks(matched=lambda info: self._on_matched(name, info),
                                          message_lost=lambda info: self._on_lost(name, info))

    def _on_lost(self, topic: str, info) -> None:
        # From the total, as for matched: an event taken twice reads a change of 0.
        n = info.total_count - self._lost.get(topic, 0)
        if n <= 0:
            return
        self._lost[topic] = info.total_count
        self._faults.report('lost', f'{topic}: {n} message(s) dropped by their publisher before this node '
                                    'took them (queue overflow)', n)

    def _on_matched(self, topic: str, info) -> None:
        # From the counts, not the *_change fields: an event taken twice reads a change of 0.
        before = self._matched.get(topic, (0, 0))[0]
        if info.total_count > before:
            self._pending.add(topic)
        self._matched[topic] = (max(info.total_count, before), info.current_count)
        self.check()

    def check(self, final: bool = False) -> None:
        """Name the publishers of every topic with one not named yet; report a second node. A publisher
        that left before the graph named it counts as another node, "(unnamed)"."""
        for topic in list(self._pending):
            total, now = self._matched[topic]
            named = self._named.setdefault(topic, {})
            listed = self._node.get_publishers_info_by_topic(topic)
            for p in listed:
                if p.node_name != UNKNOWN:
                    named[tuple(p.endpoint_gid)] = f'{p.node_namespace.rstrip("/")}/{p.node_name}'
            # Settled once every publisher matched now is listed by name: the rest left unnamed.
            settled = final or (len(listed) >= now and all(p.node_name != UNKNOWN for p in listed))
            if not settled:
                continue
            self._pending.discard(topic)
            nodes = sorted(set(named.values())) + ['(unnamed)'] * max(total - len(named), 0)
            if len(nodes) > 1 and topic not in self._reported:
                self._reported.add(topic)
                reason = (f'{topic} has publishers of {len(nodes)} nodes: {", ".join(nodes)} '
                          '(a loop topic has one: foreign traffic on the run)')
                self.reasons.append(reason)
                self._node.get_logger().error(reason)
                self._then()

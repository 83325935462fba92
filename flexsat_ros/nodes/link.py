"""The link node: a network emulator on the torque path, between controller and plant.

Subscribes flexsat/link/torque (the controller, remapped: ``-r flexsat/torque:=flexsat/link/torque``)
Publishes  flexsat/torque (to the plant) and /diagnostics (1 Hz: counts of what it received, forwarded,
           delayed, dropped, duplicated; seconds spent without a plant or a controller)

link_mode lockstep: by sample index in sim time, deterministic (model/network.py LockstepLink): the answer
    to t_k is the torque in force at t_k; a sample nothing arrived for is not answered, and the plant's
    timeout machinery takes over. A repeated torque (the controller answering a resent sample) is ignored.
link_mode realtime: each copy that survives is published link_delay + jitter later in wall time, unchanged.
A missing plant or controller is logged when it goes missing and when it comes back, and counted; a sample
time going back (a restarted plant) starts the link's lockstep state afresh.
"""
from __future__ import annotations

import heapq
import itertools
import threading
import time
from dataclasses import asdict

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import WrenchStamped
from rclpy.clock import Clock, ClockType
from rclpy.node import Node

from .. import interface as m
from ..model.network import Counts, Impairment, LockstepLink
from . import parameters
from .qos import LOOP_QOS
from .spin import run_node

PEER_CHECK_PERIOD = 1.0    # s (wall)


class LinkNode(Node):
    def __init__(self, **kwargs):
        super().__init__('link', **kwargs)
        parameters.use_sim_time_by_default(self)
        self.values = parameters.declare(self, 'link')
        self.impairment = Impairment.from_params(self.values)
        self.mode = self.values['link_mode']
        self.lockstep = LockstepLink(self.impairment) if self.mode == 'lockstep' else None
        self.counts = self.lockstep.counts if self.lockstep else Counts()
        self.missing = {'plant': 0, 'controller': 0}        # seconds seen missing
        self.restarts = 0
        self._missing_now: set[str] = set()
        self._last_stamp = -1
        self.pub = self.create_publisher(WrenchStamped, m.TORQUE.name, LOOP_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, m.DIAGNOSTICS.name, m.DIAGNOSTICS_QOS_DEPTH)
        self.create_subscription(WrenchStamped, m.LINK_TORQUE.name, self._on_torque, LOOP_QOS)
        # Wall time: /clock stops when the plant does (or never starts), the checks must not.
        self.create_timer(PEER_CHECK_PERIOD, self._check_peers, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._heap: list = []          # realtime: (due wall time, sequence, message)
        self._sequence = itertools.count()
        self._cond = threading.Condition()
        if self.mode == 'realtime':    # a daemon: it ends with the process
            threading.Thread(target=self._deliver, name='link-deliver', daemon=True).start()
        i = self.impairment
        self.get_logger().info(
            f'{self.mode}: {m.LINK_TORQUE.name} -> {m.TORQUE.name}, delay {i.delay:g} s, jitter '
            f'uniform [0, {i.jitter:g}) s, loss {i.loss:g}, duplicate {i.duplicate:g}, seed {i.seed}')

    def _on_torque(self, msg: WrenchStamped):
        t = m.to_ns(msg.header.stamp)
        if t == self._last_stamp:          # the controller answering a resent sample again
            return
        if t < self._last_stamp:
            self._restart(t)
        self._last_stamp = t
        if self.lockstep:
            u = self.lockstep.answer(t, msg.wrench.torque.z)
            if u is not None:
                msg.wrench.torque.z = u
                self.pub.publish(msg)
            return
        delays, duplicated = self.impairment.fate(self.counts.received)
        now = time.monotonic()
        with self._cond:
            self.counts.note(delays, duplicated)
            for d in delays:
                heapq.heappush(self._heap, (now + d, next(self._sequence), msg))
            self._cond.notify()

    def _restart(self, t: int):
        """Sample time went back: a restarted plant, a new run with the link's draws from the start."""
        self.get_logger().warning(f'sample time went back to {t * 1e-9:.3f} s: new run, link state reset')
        self.restarts += 1
        if self.lockstep:
            self.lockstep = LockstepLink(self.impairment, self.counts)

    def _deliver(self):
        """Realtime: publish each copy when it is due."""
        with self._cond:
            while True:
                if not self._heap:
                    self._cond.wait()
                    continue
                wait = self._heap[0][0] - time.monotonic()
                if wait > 0.0:
                    self._cond.wait(wait)
                    continue
                msg = heapq.heappop(self._heap)[-1]
                self.counts.forwarded += 1
                self.pub.publish(msg)

    def _check_peers(self):
        present = {'plant': self.pub.get_subscription_count() > 0,
                   'controller': self.count_publishers(m.LINK_TORQUE.name) > 0}
        for peer, here in present.items():
            if not here:
                self.missing[peer] += PEER_CHECK_PERIOD
                if peer not in self._missing_now:
                    topic = m.TORQUE.name if peer == 'plant' else m.LINK_TORQUE.name
                    self.get_logger().warning(f'no {peer} on {topic}: nothing to forward '
                                              f'{"to" if peer == "plant" else "from"} (counted)')
                    self._missing_now.add(peer)
            elif peer in self._missing_now:
                self.get_logger().info(f'{peer} connected')
                self._missing_now.discard(peer)
        self._publish_diagnostics()

    def status(self) -> dict:
        return {**asdict(self.counts), 'restarts': self.restarts,
                'seconds_without_plant': self.missing['plant'],
                'seconds_without_controller': self.missing['controller']}

    def _publish_diagnostics(self):
        status = DiagnosticStatus(level=DiagnosticStatus.OK, name='flexsat link', hardware_id='sil',
                                  message=f'{self.mode}; ' + (f'no {", no ".join(sorted(self._missing_now))}'
                                                              if self._missing_now else 'connected'))
        if self._missing_now:
            status.level = DiagnosticStatus.WARN
        status.values = [KeyValue(key=k, value=str(v)) for k, v in self.status().items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(msg)


def main(args=None):
    return run_node('link', LinkNode, args)


if __name__ == '__main__':
    raise SystemExit(main())

"""The network the link node emulates on the torque path: delay, jitter, loss and duplication, seeded.

Every message gets its own draws from a generator seeded by (seed, key), so what happens to a message
depends on the seed and its key only, never on timing: in lockstep the key is the sample time t_k [ns]
(a run is reproducible and the fate of each sample can be computed offline), in realtime the message's
arrival count. A message is lost with probability ``loss``; with probability ``duplicate`` a second copy
is sent; each copy that is not lost (independently, same probability) arrives after
delay + jitter * U, U uniform on [0, 1).

Lockstep (sim time, the plant waiting for each answer): the copies of the torque answering t_j arrive at
t_j + delay + jitter * U. The answer to sample t_k is the newest torque among the copies arriving in
(t_(k-1), t_k], re-stamped t_k: the torque in force at t_k, so a delay counts in whole samples, rounded
up. Until the first copy arrives the torque in force is 0, and that is the answer. After that, if no copy
arrives in the window, or only copies older than the last torque answered, the link does not answer t_k
and the plant's timeout machinery applies its ``timeout_action`` (hold keeps the torque in force, which
is what the network would do). The exact sub-sample delay is the plant's torque_delay.
"""
from __future__ import annotations

import heapq
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Impairment:
    delay: float = 0.0         # s
    jitter: float = 0.0        # s, uniform extra delay on [0, jitter)
    loss: float = 0.0          # probability per copy
    duplicate: float = 0.0     # probability of a second copy
    seed: int = 0

    @classmethod
    def from_params(cls, values: dict) -> 'Impairment':
        return cls(values['link_delay'], values['link_jitter'], values['link_loss'],
                   values['link_duplicate'], values['link_seed'])

    def fate(self, key: int) -> tuple[list[float], bool]:
        """(delays [s] of the copies that arrive, duplicated?) for the message with this key."""
        rng = np.random.Generator(np.random.PCG64([self.seed, key]))
        lost, dup, lost2, U, U2 = rng.random(5)
        duplicated = bool(dup < self.duplicate)
        delays = []
        if lost >= self.loss:
            delays.append(self.delay + self.jitter * U)
        if duplicated and lost2 >= self.loss:
            delays.append(self.delay + self.jitter * U2)
        return delays, duplicated


@dataclass
class Counts:
    received: int = 0
    forwarded: int = 0
    delayed: int = 0           # copies that arrived later than they were sent
    dropped: int = 0           # copies lost
    duplicated: int = 0        # messages sent twice
    stale: int = 0             # lockstep: arrived but older than the torque already in force
    unanswered: int = 0        # lockstep: samples the link did not answer

    def note(self, delays: list[float], duplicated: bool) -> None:
        self.received += 1
        self.duplicated += duplicated
        self.dropped += 1 + duplicated - len(delays)
        self.delayed += sum(1 for d in delays if d > 0.0)


@dataclass
class LockstepLink:
    """The lockstep link by sample index (module docstring): ``answer(t_k, u_k)`` once per sample."""
    impairment: Impairment
    counts: Counts = field(default_factory=Counts)
    _in_flight: list = field(default_factory=list, init=False)     # heap of (arrival ns, stamp ns, u)
    _last_stamp: int = field(default=-1, init=False)

    def answer(self, t_ns: int, u: float) -> float | None:
        """The torque to send as the answer to t_ns, or None (let the plant time out)."""
        delays, duplicated = self.impairment.fate(t_ns)
        self.counts.note(delays, duplicated)
        for d in delays:
            heapq.heappush(self._in_flight, (t_ns + int(round(d * 1e9)), t_ns, u))
        arrived = []
        while self._in_flight and self._in_flight[0][0] <= t_ns:
            arrived.append(heapq.heappop(self._in_flight))
        if not arrived:
            if self._last_stamp < 0:       # nothing has arrived yet: no torque in force
                self.counts.forwarded += 1
                return 0.0
            self.counts.unanswered += 1
            return None
        _, stamp, value = max(arrived, key=lambda a: a[1])
        if stamp <= self._last_stamp:
            self.counts.stale += len(arrived)
            self.counts.unanswered += 1
            return None
        self.counts.stale += len(arrived) - 1
        self._last_stamp = stamp
        self.counts.forwarded += 1
        return value

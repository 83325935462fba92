"""Operating-system options of the plant's realtime mode, and the watch on its deadlines.

The options act on this process when the run starts: garbage collection frozen and off (no collection
pause inside a cycle), SCHED_FIFO at a priority, CPU affinity. Each is reported: applied, or refused with
the reason (SCHED_FIFO needs root or CAP_SYS_NICE). DeadlineWatch says, with numbers, when the machine
does not hold the asked rate, rather than letting the run degrade silently.
"""
from __future__ import annotations

import gc
import os
from collections import deque

WATCH_WINDOW = 100       # ticks over which missed deadlines are counted
WATCH_LIMIT = 0.05       # a larger share missed: the machine does not hold the rate


def apply_options(priority: int, cpus: str, freeze_gc: bool) -> list[tuple[bool, str]]:
    """Apply the options to this process; (applied, what happened) for each one asked for."""
    out = []
    if freeze_gc:
        gc.collect()
        gc.freeze()
        gc.disable()
        out.append((True, 'garbage collection frozen and disabled for the run'))
    if cpus:
        try:
            chosen = {int(c) for c in cpus.replace(',', ' ').split()}
            os.sched_setaffinity(0, chosen)
            out.append((True, f'pinned to CPU {", ".join(map(str, sorted(chosen)))}'))
        except (OSError, ValueError) as exc:
            out.append((False, f'CPU affinity {cpus!r} refused: {getattr(exc, "strerror", None) or exc}'))
    if priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            out.append((True, f'SCHED_FIFO priority {priority}'))
        except OSError as exc:
            out.append((False, f'SCHED_FIFO priority {priority} refused: {exc.strerror} '
                               '(needs root or CAP_SYS_NICE; e.g. run the plant under chrt -f)'))
    return out


class DeadlineWatch:
    """Counts missed deadlines over the last WATCH_WINDOW ticks; a warning once per window above WATCH_LIMIT."""

    def __init__(self, rate_hz: float):
        self.rate_hz = rate_hz
        self._ticks: deque = deque(maxlen=WATCH_WINDOW)
        self._quiet = 0

    def tick(self, missed: bool, age_p50_us=lambda: None) -> str | None:
        """Count one tick; the warning text when it is due (``age_p50_us()`` is called only then)."""
        self._ticks.append(missed)
        self._quiet = max(self._quiet - 1, 0)
        n, m = len(self._ticks), sum(self._ticks)
        if n < WATCH_WINDOW or m <= WATCH_LIMIT * n or self._quiet:
            return None
        self._quiet = WATCH_WINDOW
        p50 = age_p50_us()
        age = f', median torque age {p50 / 1e3:.2f} ms' if p50 is not None else ''
        return (f'this machine does not hold {self.rate_hz:g} Hz: {m} of the last {n} deadlines missed'
                f'{age} (period {1e3 / self.rate_hz:.3g} ms)')

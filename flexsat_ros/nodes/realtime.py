"""Operating-system options of the plant's realtime mode, and the watch on its deadlines.

The options act on this process when the run starts: garbage collection frozen and off (no collection
pause inside a cycle), SCHED_FIFO at a priority, CPU affinity. Each is reported: applied, or refused with
the reason (SCHED_FIFO needs root or CAP_SYS_NICE). Whether the machine holds the asked rate is said
with numbers, at the start from a short calibration and during the run by DeadlineWatch, rather than
letting the run degrade silently. Latencies are kept as HdrHistograms: fixed memory however long the run.
"""
from __future__ import annotations

import gc
import math
import os
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
from hdrh.histogram import HdrHistogram

WATCH_WINDOW = 100       # ticks over which missed deadlines are counted
WATCH_LIMIT = 0.05       # a larger share missed: the machine does not hold the rate
CALIBRATION_STEPS = 50   # model steps timed at the start
CALIBRATION_WAKES = 20   # short sleeps timed at the start
CALIBRATION_LIMIT = 0.5  # plant step + wake-up overshoot above this share of the period: too slow
HIGHEST_US = 3_600_000_000   # latencies recorded up to 1 h, 3 significant digits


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


def set_niceness(niceness: int) -> None:
    """Every thread of this process (Linux keeps the nice value per thread) at ``niceness`` at least."""
    for tid in os.listdir('/proc/self/task'):
        try:
            now = os.getpriority(os.PRIO_PROCESS, int(tid))
            if niceness > now:
                os.setpriority(os.PRIO_PROCESS, int(tid), niceness)
        except OSError:     # the thread has ended
            pass


def gc_collections() -> int:
    """Garbage collections of this process so far, all generations."""
    return sum(g['collections'] for g in gc.get_stats())


@dataclass(frozen=True)
class Calibration:
    step_us: float           # median wall time of one plant step (integration of a period)
    wake_us: float           # median overshoot of a short sleep
    period_us: float

    @property
    def share(self) -> float:
        return (self.step_us + self.wake_us) / self.period_us

    @property
    def too_slow(self) -> bool:
        return self.share > CALIBRATION_LIMIT

    def text(self, rate_hz: float) -> str:
        head = (f'this machine may not hold {rate_hz:g} Hz' if self.too_slow else f'calibration at {rate_hz:g} Hz')
        return (f'{head}: a plant step takes {self.step_us:.0f} us and a wake-up overshoots by {self.wake_us:.0f} us '
                f'(medians of {CALIBRATION_STEPS} and {CALIBRATION_WAKES}), {100 * self.share:.0f} % of the '
                f'{self.period_us:.0f} us period before the other nodes\' share')


def calibrate(step, period_s: float) -> Calibration:
    """Time ``step()`` CALIBRATION_STEPS times and the overshoot of CALIBRATION_WAKES sleeps of a tenth
    of the period (at most 1 ms)."""
    steps = []
    for _ in range(CALIBRATION_STEPS):
        t = time.perf_counter()
        step()
        steps.append(time.perf_counter() - t)
    nap, wakes = min(period_s / 10, 1e-3), []
    for _ in range(CALIBRATION_WAKES):
        t = time.perf_counter()
        time.sleep(nap)
        wakes.append(time.perf_counter() - t - nap)
    return Calibration(float(np.median(steps)) * 1e6, max(float(np.median(wakes)) * 1e6, 0.0), period_s * 1e6)


class Latency:
    """One latency series of a run: all of it in an HdrHistogram, the last WATCH_WINDOW values as given."""

    def __init__(self):
        self.hist = HdrHistogram(1, HIGHEST_US, 3)
        self.recent: deque = deque(maxlen=WATCH_WINDOW)

    def record(self, seconds: float) -> None:
        self.hist.record_value(min(max(int(seconds * 1e6), 1), HIGHEST_US))
        self.recent.append(seconds)

    def recent_median_us(self) -> float | None:
        return float(np.median(self.recent)) * 1e6 if self.recent else None

    def summary(self, key: str, percentiles: bool = True) -> dict:
        """{key_p50_us, key_p99_us, key_max_us} (µs, 3 significant digits; the percentiles take ms, the
        maximum nothing), or {} before any value."""
        h = self.hist
        if not h.get_total_count():
            return {}
        out = {}
        if percentiles:
            p = h.get_percentile_to_value_dict([50, 99])
            out = {f'{key}_p50_us': p[50], f'{key}_p99_us': p[99]}
        return {**out, f'{key}_max_us': h.get_max_value()}


class Ticker:
    """A thread of its own that wakes at the absolute instants ``t0 + k period`` (monotonic clock) and
    calls ``tick(now)``; after a late wake-up (``tick`` steps every period that has ended) it sleeps to
    the next instant still ahead, so the schedule never drifts. Started by the thread that applied the
    options, it inherits their scheduling policy and CPUs."""

    def __init__(self, period_s: float, tick, on_error):
        self.period = period_s
        self.t0 = time.monotonic()
        self._tick, self._on_error = tick, on_error
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name='flexsat_realtime', daemon=True)
        self._thread.start()

    def instant(self, k: int) -> float:
        return self.t0 + k * self.period

    def _run(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            time.sleep(max(self.instant(math.floor((now - self.t0) / self.period) + 1) - now, 0.0))
            if self._stop.is_set():
                return
            try:
                self._tick(time.monotonic())
            except Exception as exc:    # noqa: BLE001 (the run fails with the reason, never silently)
                self._on_error(exc)
                return

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)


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

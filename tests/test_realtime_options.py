"""nodes/realtime.py: the realtime options report what they did or why they were refused, the watch on
deadlines warns, with numbers, once per window when the machine does not hold the rate; the ticker wakes
on absolute instants; the calibration and the latency histograms."""
import gc
import math
import os
import threading
import time

import numpy as np

from flexsat_ros.nodes.realtime import (WATCH_LIMIT, WATCH_WINDOW, DeadlineWatch, Latency, Ticker, apply_options,
                                        calibrate)


def test_options_are_applied_or_refused_with_the_reason():
    before = os.sched_getaffinity(0)
    try:
        out = apply_options(0, '0', True)
        assert out[0] == (True, 'garbage collection frozen and disabled for the run') and not gc.isenabled()
        assert out[1] == (True, 'pinned to CPU 0') and os.sched_getaffinity(0) == {0}
        bad = apply_options(0, '4096', False)
        assert bad[0][0] is False and "CPU affinity '4096' refused" in bad[0][1]
        assert apply_options(0, 'x', False)[0][0] is False
        fifo = apply_options(5, '', False)[0]
        assert fifo[1] == 'SCHED_FIFO priority 5' if fifo[0] else 'CAP_SYS_NICE' in fifo[1]
    finally:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.sched_setaffinity(0, before)
        gc.enable()
        gc.unfreeze()


def test_deadline_watch_warns_once_per_window_with_numbers():
    watch = DeadlineWatch(1000.0)
    limit = int(WATCH_LIMIT * WATCH_WINDOW)
    assert all(watch.tick(k < limit) is None for k in range(WATCH_WINDOW))     # at the limit: quiet
    warnings = [watch.tick(True, lambda: 2500.0) for _ in range(3 * WATCH_WINDOW)]
    said = [w for w in warnings if w]
    assert len(said) == 3, said
    assert said[0].startswith('this machine does not hold 1000 Hz: ') and 'median torque age 2.50 ms' in said[0]
    assert 'of the last 100 deadlines missed' in said[0] and '(period 1 ms)' in said[0]


def test_ticker_wakes_at_each_absolute_instant_and_skips_those_passed():
    """Every call comes at or after an instant t0 + k T, one per instant at most; a tick that overruns
    2.5 periods is followed by a wake at the next instant still ahead (no burst of late calls)."""
    T, calls, done = 0.002, [], threading.Event()

    def tick(now):
        calls.append(now)
        if len(calls) == 1:
            time.sleep(2.5 * T)
        if len(calls) == 20:
            done.set()

    ticker = Ticker(T, tick, on_error=lambda exc: calls.append(exc))
    try:
        assert done.wait(30.0)
    finally:
        ticker.stop()
    index = [math.floor((now - ticker.t0) / T) for now in calls[:20]]
    assert all(now >= ticker.instant(k) for now, k in zip(calls, index))
    assert all(b > a for a, b in zip(index, index[1:])), index
    assert index[1] >= index[0] + 3, 'the instants passed during the overrun were woken for'


def test_ticker_reports_an_exception_in_its_tick():
    errors = []
    ticker = Ticker(0.001, lambda now: 1 / 0, on_error=errors.append)
    ticker._thread.join(30.0)
    assert len(errors) == 1 and isinstance(errors[0], ZeroDivisionError)
    ticker.stop()


def test_calibration_says_when_the_plant_step_alone_is_too_slow():
    slow = calibrate(lambda: time.sleep(0.002), 0.001)
    assert slow.too_slow and slow.step_us >= 2000.0
    text = slow.text(1000.0)
    assert text.startswith('this machine may not hold 1000 Hz: a plant step takes ') and '1000 us period' in text
    fast = calibrate(lambda: None, 1.0)
    assert not fast.too_slow and fast.text(1.0).startswith('calibration at 1 Hz: ')


def test_latency_keeps_percentiles_to_three_digits_in_fixed_memory():
    lat = Latency()
    assert lat.summary('age') == {}
    values = np.linspace(1e-4, 1e-2, 10001)
    for v in values:
        lat.record(v)
    s = lat.summary('age')
    for key, want in (('age_p50_us', 5050.0), ('age_p99_us', np.percentile(values, 99) * 1e6), ('age_max_us', 1e4)):
        assert abs(s[key] - want) <= 2e-3 * want, (key, s[key], want)
    assert lat.recent_median_us() == np.median(values[-WATCH_WINDOW:]) * 1e6
    lat.record(1e9)                                     # beyond the range: kept at its top, not lost
    assert lat.hist.get_total_count() == len(values) + 1

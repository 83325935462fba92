"""nodes/realtime.py: the realtime options report what they did or why they were refused, and the watch
on deadlines warns, with numbers, once per window when the machine does not hold the rate."""
import gc
import os

from flexsat_ros.nodes.realtime import WATCH_LIMIT, WATCH_WINDOW, DeadlineWatch, apply_options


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

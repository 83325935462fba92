"""Signals held back while a block runs, then delivered: for work a SIGINT/SIGTERM must not cut in two
(a bag chunk and its metadata) or must not reach inside (rclpy's C++, which turns a KeyboardInterrupt
raised in a callback into a RuntimeError)."""
from __future__ import annotations

import os
import signal
import threading
from contextlib import contextmanager


@contextmanager
def signals_deferred():
    """SIGINT/SIGTERM handlers run after the block, not inside it (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    saved = {}
    for s in (signal.SIGINT, signal.SIGTERM):
        previous = signal.getsignal(s)
        if previous is not None:
            saved[s] = signal.signal(s, lambda n, _f: caught.append(n))
    try:
        yield
    finally:
        for s, handler in saved.items():
            signal.signal(s, handler)
        for n in caught:
            if callable(saved[n]):
                saved[n](n, None)
            elif saved[n] == signal.SIG_DFL:
                os.kill(os.getpid(), n)

"""Compilation of the model's kernels with numba (docs/engine.md says why numba and what it costs).

A kernel is plain Python over numpy arrays; ``kernel`` compiles it on first call, with IEEE semantics
(no fast-math: no reassociation, no fused multiply-add). The kernels the lockstep nodes call give the
whole-run loop's numbers bit for bit (tests/test_engine.py). That holds per call site, not for any kernel
anywhere: LLVM may compile a kernel inlined into another differently (``advance`` called alone and inside
``period`` differ by an ulp in a few % of periods), so exactness is claimed for, and tested on, the calls
the nodes make. Division follows numpy (x / 0 is inf or nan, never an exception): a diverging run is stopped
by the model's checks, not by the compiler's.

Compiled code is cached next to the sources, else in the user's cache directory (numba's own locators, or
NUMBA_CACHE_DIR); where neither is writable (a read-only install without a home) kernels compile in
every process instead of failing.

Compiled where it pays: the law's and the generator's sample (adaptive.sample, reference.propagate) are
plain functions their modules run as written, so the controller and reference nodes never import numba
(0.34 s) nor load a kernel (0.2 s) for a few microseconds of scalar arithmetic per sample; the whole-run
loop compiles them (``compiled``). Interpreted and compiled they give the same numbers bit for bit: the
same IEEE operations in the same order, no fast-math, and math.expm1 from the same C library
(tests/test_engine.py).
"""
from __future__ import annotations

import types

import numba


def kernel(fn):
    try:
        return numba.njit(cache=True, error_model='numpy', nogil=True)(fn)
    except RuntimeError:                # numba: 'cannot cache function ...: no locator available'
        return numba.njit(cache=False, error_model='numpy', nogil=True)(fn)


def compiled(fn, **callees):
    """A plain function ``fn`` (a module that runs it as written) compiled as a kernel, each of its
    ``callees`` (the name it calls -> the plain function) compiled with it."""
    scope = dict(fn.__globals__, **{name: compiled(c) for name, c in callees.items()})
    copy = types.FunctionType(fn.__code__, scope, fn.__name__, fn.__defaults__, fn.__closure__)
    copy.__qualname__, copy.__module__, copy.__doc__ = fn.__qualname__, fn.__module__, fn.__doc__
    return kernel(copy)

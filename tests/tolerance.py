"""Floating-point comparisons that state where their tolerance comes from (pure numpy, no ROS).

Every check is, elementwise,

    |actual - desired| <= (ulps * cond * EPS + method_tol) * scale

scale       what the error is relative to. Default: max |desired| over the whole array, so an entry near
            zero is judged at the size of the numbers it was computed from, not at its own. An array
            broadcasts (one scale per column, say); 'each' takes |desired| entry by entry, for a vector
            of separate quantities none of which is near zero.
ulps        round-off, in units of EPS (the spacing of floats at 1.0) at that scale, with headroom for any
            x86-64 BLAS kernel: summation order, FMA or not, SIMD width.
cond        how much the operation amplifies round-off (a solve or an inverse: ``skeel_cond``); 1 if none.
method_tol  the relative error of a method whose error is truncation, not round-off (an ODE solver's
            tolerance, a quadrature's, a finite-difference step's), at the same scale.

Bit-identity (the same code on the same machine) is not a tolerance: those checks use ``==``.
"""
from __future__ import annotations

import math

import numpy as np

EPS = float(np.finfo(float).eps)

# numpy's Gauss-Legendre rules (numpy.polynomial.legendre.leggauss) are accurate to about 1e-13 relative, not
# to round-off: their nodes are off by a fraction of an ulp in a systematic way, which a polynomial of degree
# d feels d times. Measured on x^8 over [0, 1]: 114 ulps (68 nodes), 68 (160), 215 (248), 514 (496 nodes).
LEGGAUSS_TOL = 2e-13


def skeel_cond(M, x=None):
    """Skeel's condition number of solving M y = b: || |M^-1| |M| |x| ||_inf / ||x||_inf for the solution
    x (one per column if x is 2-D), || |M^-1| |M| ||_inf without x. A backward-stable solve or inverse
    (LU, Cholesky) errs by at most a small multiple of n EPS cond ||x||_inf (Higham, Accuracy and
    Stability of Numerical Algorithms, sec. 7.2)."""
    M = np.asarray(M, dtype=float)
    G = np.abs(np.linalg.inv(M)) @ np.abs(M)
    if x is None:
        return float(G.sum(axis=1).max())
    ax = np.abs(np.asarray(x, dtype=float))
    return (G @ ax).max(axis=0) / np.maximum(ax.max(axis=0), np.finfo(float).tiny)


def bound(desired, *, ulps=0.0, cond=1.0, method_tol=0.0, scale=None):
    """The elementwise bound (ulps * cond * EPS + method_tol) * scale, shaped like ``desired``."""
    desired = np.asarray(desired, dtype=float)
    if scale is None:
        scale = float(np.max(np.abs(desired))) if desired.size else 0.0
    elif isinstance(scale, str):
        if scale != 'each':
            raise ValueError(f"scale must be a number, an array or 'each', not {scale!r}")
        scale = np.abs(desired)
    return np.broadcast_to((ulps * np.asarray(cond, dtype=float) * EPS + method_tol)
                           * np.asarray(scale, dtype=float), desired.shape)


def assert_close(actual, desired, *, ulps=0.0, cond=1.0, method_tol=0.0, scale=None, err_msg=''):
    """Assert |actual - desired| <= bound(...) elementwise (see the module docstring); on failure, name
    the worst entry, its error in ulps of its scale, and the bound."""
    a, d = np.asarray(actual, dtype=float), np.asarray(desired, dtype=float)
    if a.shape != d.shape:
        raise AssertionError(f'{err_msg}: shapes differ, {a.shape} != {d.shape}')
    b = bound(d, ulps=ulps, cond=cond, method_tol=method_tol, scale=scale)
    err = np.abs(a - d)
    bad = ~(err <= b)                       # NaN fails
    if not bad.any():
        return
    excess = np.where(bad, np.nan_to_num(err / np.where(b > 0, b, np.finfo(float).tiny), nan=np.inf), 0.0)
    i = tuple(int(k) for k in np.unravel_index(int(np.argmax(excess)), a.shape))
    s = float(bound(d, ulps=1.0, scale=scale)[i]) / EPS          # the scale at the worst entry
    ulps_off = float(err[i]) / (EPS * s) if s > 0 else math.inf
    raise AssertionError(
        f'{err_msg + ": " if err_msg else ""}{int(bad.sum())} of {a.size} entries out of bound; worst at '
        f'{i}: actual {float(a[i])!r}, desired {float(d[i])!r}, |diff| {float(err[i]):.3g} = {ulps_off:.3g} '
        f'ulps of scale {s:.3g}; bound {float(b[i]):.3g} (ulps={ulps}, cond={float(np.max(cond)):.3g}, '
        f'method_tol={float(np.max(method_tol)):.3g})')


def loop_cond(m: dict, lam: float) -> float:
    """How much the adaptive loop amplifies round-off, from a run's summary metrics ``m`` (report.metrics):
    u = ky_hat e, e = (psi_dot - v3) + lam (psi - v2) a small difference of terms ~ lam |psi|, so the plant
    state's round-off reaches u (and through u the next states) times |ky_hat| 2 lam |psi| / max |u|.
    At least 2: plain round-off when the gain is small."""
    return max(2.0, abs(m['ky_hat_final']) * 2.0 * lam * abs(m['final_pitch']) / m['max_abs_torque'])


def metric_scale(m: dict, key: str) -> float:
    """The scale of summary metric ``key`` of ``m`` (report.metrics, plain or flattened 'U_hat_final[i]'):
    the size of the series it is taken from. A peak is its own; the final tip deflection (the tip swings
    through zero) is judged at the tip's peak; other final values are their own (the pitch rises toward
    its target, the estimates drift from their start values)."""
    if key == 'final_tip_deflection':
        return abs(m['max_abs_tip_deflection'])
    return float(np.max(np.abs(m[key])))

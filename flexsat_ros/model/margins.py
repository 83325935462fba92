"""How much torque delay the sampled loop tolerates: predicted (linear) and simulated (nonlinear).

Predicted. The plant is linearized at x = 0 (model (13): gravity gradient and quadratic terms dropped), the
law frozen at its initial gain: u_k = ky_hat(0) e_k, e_k = H x_k (the feedforward U_hat v does not change
stability). With sample-and-hold at period T and a torque delay D = (m + f) T, the torque answering t_j acts
from t_j + D, so one period is

    x_(k+1) = Phi x_k + G_b u_(k-m) + G_a u_(k-m-1)
    G_b = int_0^((1-f)T) e^(A s) B ds,   G_a = e^(A (1-f) T) int_0^(fT) e^(A s) B ds   (f = 0: G_a = 0)

and the state augmented with the torques still in flight, z_k = [x_k, u_(k-1), .., u_(k-q)], evolves by
one matrix F(D). The loop is stable iff its spectral radius rho(F(D)) < 1; rho is continuous in D (at a
whole number of periods the extra torque only adds an eigenvalue at 0). The critical delay is the first D
with rho = 1: a scan on a grid of T / SCAN_PER_PERIOD brackets it, brentq refines it.

Simulated. The nonlinear offline loop (model.loop.simulate, adaptation running) with torque_delay = D over
a window, judged by thirds; stability criterion: the run stays finite, |e| stays below GROWTH_FACTOR times
the largest |e| of the same run without delay, and the fast part of the tracking error (its
second difference, which the slow maneuver hardly excites) does not grow from the middle third to the
last, unless it stays below FAST_FLOOR times the RMS of e there (the maneuver's own floor). Bisection on D
between a stable and an unstable delay.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize

from . import NonFiniteError, ValidityError
from .config import period_ns, spacecraft_params
from .loop import simulate
from .spacecraft import Spacecraft

SCAN_PER_PERIOD = 10       # scan points per sample period
MAX_DELAY = 1.0            # s: the scan gives up (the loop tolerates more than this)
SIM_WINDOW = 6.0           # s of the nonlinear run judged
SIM_TOLERANCE = 1e-5       # s: bisection stops when the bracket is this narrow
GROWTH_FACTOR = 10.0
WIDEN = 3                  # times the bracket is moved up when its upper end is still stable
FAST_FLOOR = 1e-3

#: The margin table: rates and initial gains it spans.
TABLE_RATES = (50.0, 100.0, 200.0, 1000.0)
TABLE_GAINS = (-1e5, -1e4, -1e3)


@dataclass
class SampledLoop:
    """The linear plant of one case, discretized once per period T (the delay's split is computed per D)."""
    A: np.ndarray
    B: np.ndarray
    K: np.ndarray             # u = K x: ky_hat H
    T: float

    def __post_init__(self):
        self.Phi, self.G = self._hold(self.T)

    @classmethod
    def from_params(cls, values: dict, ky_hat: float | None = None, rate_hz: float | None = None):
        sc = Spacecraft(spacecraft_params(values))
        A, B, H = sc.linear_model(values['lam'])
        ky = values['ky_hat_initial'] if ky_hat is None else ky_hat
        T = period_ns(values['rate_hz'] if rate_hz is None else rate_hz) * 1e-9
        return cls(A, B, ky * H, T)

    def _hold(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """(e^(A h), int_0^h e^(A s) B ds)."""
        n = self.A.shape[0]
        Z = np.zeros((n + 1, n + 1))
        Z[:n, :n] = self.A
        Z[:n, n] = self.B
        E = scipy.linalg.expm(Z * h)
        return E[:n, :n], E[:n, n]

    def closed_loop(self, delay: float) -> np.ndarray:
        """F(delay): the one-period map of [x_k, u_(k-1), .., u_(k-q)]."""
        T_ns = round(self.T * 1e9)
        m, f_ns = divmod(int(round(delay * 1e9)), T_ns)
        f = f_ns / T_ns
        lags = {}
        if f_ns:
            Phi_b, G_b = self._hold((1.0 - f) * self.T)
            _, G_f = self._hold(f * self.T)
            lags[m], lags[m + 1] = G_b, Phi_b @ G_f
        else:
            lags[m] = self.G
        n, q = self.A.shape[0], max(lags)
        F = np.zeros((n + q, n + q))
        F[:n, :n] = self.Phi
        for j, G in lags.items():
            if j == 0:
                F[:n, :n] += np.outer(G, self.K)
            else:
                F[:n, n + j - 1] = G
        if q:
            F[n, :n] = self.K
            F[n + 1:, n:n + q - 1] = np.eye(q - 1)
        return F

    def spectral_radius(self, delay: float) -> float:
        return float(np.max(np.abs(np.linalg.eigvals(self.closed_loop(delay)))))

    def critical_delay(self, max_delay: float = MAX_DELAY) -> float | None:
        """The smallest delay with spectral radius 1: 0.0 if unstable without delay, None if the loop
        is still stable at ``max_delay``."""
        if self.spectral_radius(0.0) >= 1.0:
            return 0.0
        step = self.T / SCAN_PER_PERIOD
        lo = 0.0
        while lo < max_delay:
            hi = min(lo + step, max_delay)
            if self.spectral_radius(hi) >= 1.0:
                return scipy.optimize.brentq(lambda d: self.spectral_radius(d) - 1.0, lo, hi,
                                             xtol=1e-9, rtol=1e-9)
            lo = hi
        return None


def margin_table(values: dict, rates=TABLE_RATES, gains=TABLE_GAINS) -> list[dict]:
    """Critical delay over rate_hz x ky_hat_initial, the rest of the case unchanged."""
    return [dict(rate_hz=r, ky_hat_initial=g,
                 critical_delay_s=SampledLoop.from_params(values, ky_hat=g, rate_hz=r).critical_delay())
            for g in gains for r in rates]


# --- the nonlinear loop ----------------------------------------------------------------------------
def _tracking_error(values: dict, delay: float, window: float) -> np.ndarray | None:
    """e_k of one nonlinear run with torque_delay = delay; None if it did not stay finite and valid."""
    try:
        with np.errstate(over='ignore', invalid='ignore'):
            e = simulate(dict(values, torque_delay=delay, duration=window)).e
    except (NonFiniteError, ValidityError):
        return None
    return e if np.all(np.isfinite(e)) else None


def simulated_stable(values: dict, delay: float, window: float = SIM_WINDOW,
                     envelope: float = math.inf) -> bool:
    """The stated criterion (module docstring) for one nonlinear run; ``envelope`` bounds |e|."""
    e = _tracking_error(values, delay, window)
    return e is not None and judge(e, envelope)


def judge(e: np.ndarray, envelope: float = math.inf) -> bool:
    """The stability criterion on a tracking-error series e_k (offline or recorded over ROS)."""
    if not np.all(np.isfinite(e)) or np.max(np.abs(e)) > envelope:
        return False
    third = len(e) // 3
    fast = np.diff(e, 2)
    middle, last = _rms(fast[third:2 * third]), _rms(fast[2 * third:])
    return not (last > middle and last > FAST_FLOOR * _rms(e[2 * third:]))


def envelope_of(values: dict, window: float = SIM_WINDOW) -> float | None:
    """GROWTH_FACTOR times the largest |e| of the run without delay; None if that run is unstable."""
    e0 = _tracking_error(values, 0.0, window)
    if e0 is None or not judge(e0):
        return None
    return GROWTH_FACTOR * float(np.max(np.abs(e0)))


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x)))


def simulated_boundary(values: dict, lo: float, hi: float, window: float = SIM_WINDOW,
                       tol: float = SIM_TOLERANCE) -> float | None:
    """Bisect the delay between ``lo`` (must be stable) and ``hi`` (moved up WIDEN times at most until
    unstable): the midpoint of the final bracket; 0.0 if the loop is unstable without delay, None if no
    bracket was found."""
    envelope = envelope_of(values, window)
    if envelope is None:
        return 0.0

    def stable(d):
        return simulated_stable(values, d, window, envelope)

    if not stable(lo):
        return None
    for _ in range(WIDEN):               # the nonlinear boundary may lie beyond the linear guess
        if not stable(hi):
            break
        lo, hi = hi, hi + 2.0 * (hi - lo)
    else:
        return None
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if stable(mid):
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def bracket_around(delay: float, T: float) -> tuple[float, float]:
    """A search bracket around a predicted critical delay: half a period either side."""
    return max(0.0, delay - 0.5 * T), delay + 0.5 * T


def percent_of(latency: float, margin: float) -> float:
    """latency as a percentage of a margin (inf for a zero margin)."""
    return math.inf if margin <= 0.0 else 100.0 * latency / margin

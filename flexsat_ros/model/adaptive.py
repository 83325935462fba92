"""The simplified adaptive output-feedback law of eqs. (32), (37) and (41).

    y   = psi_dot + lam psi                       controlled output (8), lam > 0
    ym  = v3 + lam v2                             reference output (9)
    e   = y - ym                                  tracking error
    u   = ky_hat e + U_hat . v                    control (32): four adjustable parameters
    dky_hat/dt  = -(e^2 + sigma ky_hat) / gamma                       (37), (41)
    dU_hat_i/dt = -(e v_i + sigma U_hat_i) / Gamma_i

``rate_convention`` names the reading of gamma and Gamma: 'divide' as above (eq. 37 as printed),
'multiply' (both multiply the rates), 'mixed' (gamma divides, Gamma multiplies).

Discrete use, as a sampled controller runs it: at sample t_k the estimates are first carried from the
previous sample over dt = t_k - t_(k-1), with e and v held at their previous values (exact for the linear
sigma leakage), using the gains in force now; then u_k is computed. So a gain change shows in the very next
torque. An optional |u| limit clamps the output and flags saturation.

Never non-finite: an adaptation step that would give a non-finite estimate is refused (the previous
estimates are kept and ``refused`` counts it), and a sample whose torque would be non-finite raises
NonFiniteError with the law's state unchanged. Inputs are checked where they enter (the nodes).

One sample is ``sample``: the controller node runs it as written through ``AdaptiveLaw``, and the
whole-run loop (model/loop.py) compiles it for every run and sample, the same numbers (model/jit.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import NonFiniteError

# ``sample`` outcomes: the law's state is kept unless OK (or REFUSED: the adaptation step alone refused).
OK, REFUSED, BAD_ERROR, BAD_TORQUE = 0, 1, 2, 3


@dataclass(frozen=True)
class Gains:
    lam: float
    gamma: float
    Gamma: tuple
    sigma: float
    rate_convention: str               # 'divide', 'multiply' or 'mixed'
    torque_limit: float                # 0: no limit
    adaptation_enabled: bool

    def rate_weights(self) -> tuple[float, float, float, float]:
        """The factors multiplying -(e^2 + sigma ky_hat) and -(e v_i + sigma U_hat_i)."""
        k = 1.0 / self.gamma if self.rate_convention in ('divide', 'mixed') else self.gamma
        if self.rate_convention == 'divide':
            U = tuple(1.0 / g for g in self.Gamma)
        else:
            U = tuple(self.Gamma)
        return (k,) + U


@dataclass
class ControlOutput:
    u: float                 # torque sent [N m], after the limit
    u_unlimited: float
    e: float
    saturated: bool
    ky_hat: float
    U_hat: tuple


def _carried(theta, drive, a, sigma, dt):
    """theta' = -a (drive + sigma theta) over dt, drive held: exact, phi1(z) = expm1(z) / z."""
    z = -a * sigma * dt
    phi1 = math.expm1(z) / z if z != 0.0 else 1.0
    return theta + -a * (drive + sigma * theta) * dt * phi1


def sample(theta, last, weights, sigma, lam, limit, dt, adapt, psi, psi_dot, v, out):
    """One sample of the law, in place: theta = [ky_hat, U_hat] carried over dt with last = (e, v) of the
    previous sample when ``adapt``, then the control. out = [u, u_unlimited, e, saturated]; last becomes
    this sample's (e, v). Returns OK, REFUSED, BAD_ERROR or BAD_TORQUE (theta and last then unchanged)."""
    e = (psi_dot - v[2]) + lam * (psi - v[1])
    if not math.isfinite(e):
        return BAD_ERROR
    status = OK
    t0, t1, t2, t3 = theta[0], theta[1], theta[2], theta[3]
    if adapt:
        e_prev = last[0]
        n0 = _carried(t0, e_prev * e_prev, weights[0], sigma, dt)
        n1 = _carried(t1, e_prev * last[1], weights[1], sigma, dt)
        n2 = _carried(t2, e_prev * last[2], weights[2], sigma, dt)
        n3 = _carried(t3, e_prev * last[3], weights[3], sigma, dt)
        if math.isfinite(n0) and math.isfinite(n1) and math.isfinite(n2) and math.isfinite(n3):
            theta[0], theta[1], theta[2], theta[3] = n0, n1, n2, n3
        else:
            status = REFUSED
    u_free = theta[0] * e + theta[1] * v[0] + theta[2] * v[1] + theta[3] * v[2]
    if not math.isfinite(u_free):
        theta[0], theta[1], theta[2], theta[3] = t0, t1, t2, t3
        out[2] = e
        return BAD_TORQUE
    u = u_free
    saturated = limit > 0.0 and abs(u_free) > limit
    if saturated:
        u = math.copysign(limit, u_free)
    last[0] = e
    last[1], last[2], last[3] = v[0], v[1], v[2]
    out[0], out[1], out[2], out[3] = u, u_free, e, 1.0 if saturated else 0.0
    return status


def torque_message(t_ns: int, ky_hat: float, e: float) -> str:
    return f'non-finite torque at t = {t_ns * 1e-9:.3f} s (ky_hat = {ky_hat:g}, e = {e:g}): sample refused'


def error_message(t_ns: int) -> str:
    return f'non-finite tracking error at t = {t_ns * 1e-9:.3f} s'


class AdaptiveLaw:
    """The law and its state (ky_hat, U_hat, the previous sample); ``cfg`` is a model.config.LawConfig.

    ``gains`` and ``cfg`` may be replaced between samples (live parameter changes)."""

    def __init__(self, cfg):
        self.cfg = cfg
        self.gains = cfg.gains
        self.refused = 0           # adaptation steps refused for a non-finite result
        self._out = np.zeros(4)
        self.reset()

    def reset(self) -> None:
        """Estimates back to their initial values; the next sample starts a fresh history."""
        self.theta = np.array([self.cfg.ky_hat_initial, *self.cfg.U_hat_initial], dtype=float)
        self._last = np.zeros(4)   # (e, v) of the previous sample
        self._t_prev = None

    @property
    def ky_hat(self) -> float:
        return float(self.theta[0])

    @property
    def U_hat(self) -> list[float]:
        return self.theta[1:].tolist()

    def update(self, t_ns: int, psi: float, psi_dot: float, v) -> ControlOutput:
        """Control for the sample at t_ns (integer ns; samples must not go back in time)."""
        t_prev = self._t_prev
        if t_prev is not None and t_ns < t_prev:
            raise ValueError(f'sample time went back ({t_ns} < {t_prev} ns)')
        g = self.gains
        adapt = t_prev is not None and g.adaptation_enabled and t_ns > t_prev
        dt = (t_ns - t_prev) * 1e-9 if adapt else 0.0
        status = sample(self.theta, self._last, np.array(g.rate_weights()), g.sigma, g.lam, g.torque_limit, dt,
                        adapt, psi, psi_dot, np.asarray(v, dtype=float), self._out)
        if status == BAD_ERROR:
            raise NonFiniteError(error_message(t_ns))
        if status == BAD_TORQUE:
            raise NonFiniteError(torque_message(t_ns, self.ky_hat, self._out.item(2)))
        self.refused += status == REFUSED
        self._t_prev = t_ns
        u, u_free, e, sat = self._out.tolist()
        return ControlOutput(u, u_free, e, sat != 0.0, self.ky_hat, tuple(self.U_hat))

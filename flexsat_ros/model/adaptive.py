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
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from . import NonFiniteError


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


class AdaptiveLaw:
    """The law and its state (ky_hat, U_hat, the previous sample); ``cfg`` is a model.config.LawConfig.

    ``gains`` and ``cfg`` may be replaced between samples (live parameter changes)."""

    def __init__(self, cfg):
        self.cfg = cfg
        self.gains = cfg.gains
        self.refused = 0           # adaptation steps refused for a non-finite result
        self.reset()

    def reset(self) -> None:
        """Estimates back to their initial values; the next sample starts a fresh history."""
        self.ky_hat = float(self.cfg.ky_hat_initial)
        self.U_hat = [float(x) for x in self.cfg.U_hat_initial]
        self._last = None          # (t_ns, e, v) of the previous sample

    def error(self, psi: float, psi_dot: float, v) -> float:
        lam = self.gains.lam
        return (psi_dot - v[2]) + lam * (psi - v[1])

    def _adapt(self, dt: float, e: float, v) -> None:
        g = self.gains
        weights = g.rate_weights()
        drives = (e * e, e * v[0], e * v[1], e * v[2])
        theta = [self.ky_hat] + self.U_hat
        for i in range(4):
            a = weights[i]
            z = -a * g.sigma * dt
            # theta' = -a (drive + sigma theta): exact with drive held, phi1(z) = expm1(z)/z.
            phi1 = math.expm1(z) / z if z != 0.0 else 1.0
            theta[i] += -a * (drives[i] + g.sigma * theta[i]) * dt * phi1
        if not all(map(math.isfinite, theta)):
            self.refused += 1
            return
        self.ky_hat = theta[0]
        self.U_hat = theta[1:]

    def update(self, t_ns: int, psi: float, psi_dot: float, v) -> ControlOutput:
        """Control for the sample at t_ns (integer ns; samples must not go back in time)."""
        if self._last is not None:
            t_prev, e_prev, v_prev = self._last
            if t_ns < t_prev:
                raise ValueError(f'sample time went back ({t_ns} < {t_prev} ns)')
        v = (float(v[0]), float(v[1]), float(v[2]))
        e = self.error(psi, psi_dot, v)
        if not math.isfinite(e):
            raise NonFiniteError(f'non-finite tracking error at t = {t_ns * 1e-9:.3f} s')
        kept = (self.ky_hat, self.U_hat)
        if self._last is not None and self.gains.adaptation_enabled and t_ns > t_prev:
            self._adapt((t_ns - t_prev) * 1e-9, e_prev, v_prev)
        u_free = self.ky_hat * e + self.U_hat[0] * v[0] + self.U_hat[1] * v[1] + self.U_hat[2] * v[2]
        if not math.isfinite(u_free):
            self.ky_hat, self.U_hat = kept
            raise NonFiniteError(f'non-finite torque at t = {t_ns * 1e-9:.3f} s (ky_hat = {self.ky_hat:g}, '
                                 f'e = {e:g}): sample refused')
        limit = self.gains.torque_limit
        u = u_free
        saturated = limit > 0.0 and abs(u_free) > limit
        if saturated:
            u = math.copysign(limit, u_free)
        self._last = (t_ns, e, v)
        return ControlOutput(u, u_free, e, saturated, self.ky_hat, tuple(self.U_hat))

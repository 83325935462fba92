"""Model objects at the table's defaults, for the tests; closed forms and reference code kept out of the model."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from flexsat_ros import params
from flexsat_ros.model import config
from flexsat_ros.model.adaptive import AdaptiveLaw
from flexsat_ros.model.reference import CommandGenerator

DEFAULTS = params.defaults()
NOMINAL = config.spacecraft_params(DEFAULTS)


def gains(**changes):
    """The table's default gains with ``changes``."""
    return replace(config.gains(DEFAULTS), **changes)


def law(g, ky_hat_initial: float, U_hat_initial) -> AdaptiveLaw:
    return AdaptiveLaw(config.LawConfig(g, ky_hat_initial, tuple(U_hat_initial)))


def generator(zeta_c: float, omega_c: float, target: float) -> CommandGenerator:
    return CommandGenerator(config.GeneratorConfig(zeta_c, omega_c, target))


def num_samples(values: dict) -> int:
    return config.loop_config(values).num_samples


def mass_matrix_direct(sc, p: np.ndarray) -> np.ndarray:
    """M(p) assembled entry by entry from its definition, for checking Spacecraft.mass_matrix."""
    n = sc.N
    M = np.empty((n + 1, n + 1))
    M[0, 0] = sc.params.J + 2.0 * sc.params.J1 + sum(
        p[i] * sc.Mpp[i, j] * p[j] for i in range(n) for j in range(n))
    M[0, 1:] = M[1:, 0] = sc.m_psip
    M[1:, 1:] = sc.Mpp
    return M


def closed_form(t: float, zeta_c: float, omega_c: float, target: float, v2_0: float = 0.0,
                v3_0: float = 0.0) -> np.ndarray:
    """v(t) for constant target, by the textbook solution of the second-order error e = v2 - psi*."""
    wn, z = omega_c, zeta_c
    e0, de0 = v2_0 - target, v3_0
    if abs(z - 1.0) < 1e-12:
        e = (e0 + (de0 + wn * e0) * t) * np.exp(-wn * t)
        de = (de0 - wn * (de0 + wn * e0) * t) * np.exp(-wn * t)
    elif z < 1.0:
        wd = wn * np.sqrt(1 - z * z)
        a, b = e0, (de0 + z * wn * e0) / wd
        ex = np.exp(-z * wn * t)
        e = ex * (a * np.cos(wd * t) + b * np.sin(wd * t))
        de = ex * ((-z * wn * a + wd * b) * np.cos(wd * t) + (-z * wn * b - wd * a) * np.sin(wd * t))
    else:
        r = wn * np.sqrt(z * z - 1)
        l1, l2 = -z * wn + r, -z * wn - r
        c1 = (de0 - l2 * e0) / (l1 - l2)
        c2 = e0 - c1
        e = c1 * np.exp(l1 * t) + c2 * np.exp(l2 * t)
        de = c1 * l1 * np.exp(l1 * t) + c2 * l2 * np.exp(l2 * t)
    return np.array([target, target + e, de])

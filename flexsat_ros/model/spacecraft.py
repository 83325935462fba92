"""The orbiting flexible spacecraft of Maganti & Singh (2007): modal model, eq. (2), linear model (13).

Symbols (the paper's):
    psi     pitch angle relative to the local vertical/local horizontal frame [rad]
    p       N elastic generalized coordinates of the admissible functions phi_i [m]
    q       (psi, p);  x = (q, q_dot) the mechanical state
    J, J1   hub inertia, rigid inertia of one appendage [kg m^2]
    rho, EI, CI, Lb, r   mass per length, bending stiffness, Kelvin-Voigt damping, length, hub radius
    Omega   orbital rate [rad/s];  u control torque, d disturbance torque [N m]
    Mpp, m_psip, Kpp, Cpp   modal integrals (3); M(p) = M(0) + (p' Mpp p) e0 e0'
The equations are those of docs/model.md (eq. 2), written as M(p) q_ddot = F(x, u + d).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace

import numpy as np
import scipy.linalg

MU_EARTH = 3.986004418e14   # m^3/s^2
R_EARTH = 6378137.0         # m


def orbit_rate(altitude: float) -> float:
    """Circular-orbit rate Omega [rad/s] at ``altitude`` metres."""
    return math.sqrt(MU_EARTH / (R_EARTH + altitude) ** 3)


@dataclass(frozen=True)
class SpacecraftParams:
    """Physical parameters (SI), symbols as above; made from the parameter table by model.config."""
    num_modes: int
    J: float
    J1: float
    rho: float
    EI: float
    CI: float
    Lb: float
    r: float
    Omega: float

    def with_(self, **changes) -> 'SpacecraftParams':
        return replace(self, **changes)


def _phi(i: np.ndarray, x: np.ndarray, Lb: float):
    """phi_i(x) and phi_i''(x) of eq. (46) on a grid: arrays of shape (len(i), len(x))."""
    a = np.outer(i * math.pi / Lb, x)
    sign = (-1.0) ** (i + 1)
    phi = 1.0 - np.cos(a) + 0.5 * sign[:, None] * a ** 2
    ddphi = (i * math.pi / Lb)[:, None] ** 2 * (np.cos(a) + sign[:, None])
    return phi, ddphi


def tip_shape(num_modes: int) -> np.ndarray:
    """phi_i(Lb), so that the tip deflection is delta = tip_shape . p."""
    i = np.arange(1, num_modes + 1, dtype=float)
    return 1.0 - (-1.0) ** i + 0.5 * (-1.0) ** (i + 1) * (i * math.pi) ** 2


def deflection_shape(num_modes: int, x: float, Lb: float) -> np.ndarray:
    """phi_i(x) of eq. (46), so that the deflection x metres along the beam (x = l - r) is this . p."""
    phi, _ = _phi(np.arange(1, num_modes + 1, dtype=float), np.array([float(x)]), Lb)
    return phi[:, 0]


def shape_at_Lb(sp: SpacecraftParams) -> np.ndarray:
    """phi_i(Lb - r): eq. (1) read at l = Lb (1 m short of the tip for the paper's r = 1 m).

    The paper's reported peak "tip" deflections match this reading, not the tip l = r + Lb
    (docs/reproduction.md); the physical tip remains ``tip_shape``.
    """
    return deflection_shape(sp.num_modes, sp.Lb - sp.r, sp.Lb)


@functools.lru_cache(maxsize=16)
def _gauss_legendre(nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and weights on [-1, 1], computed once per count (a campaign builds many models)."""
    xg, wg = np.polynomial.legendre.leggauss(nodes)
    xg.flags.writeable = wg.flags.writeable = False
    return xg, wg


def modal_integrals(sp: SpacecraftParams, nodes: int | None = None):
    """(Mpp, m_psip, Kpp, Cpp) of eq. (3) by Gauss-Legendre quadrature on [0, Lb].

    The integrands are polynomials times cosines of frequency up to 2 N pi / Lb, so ``4 N + 48`` nodes
    converge them to round-off (checked by a test against twice as many).
    """
    n = sp.num_modes
    nodes = nodes or 4 * n + 48
    xg, wg = _gauss_legendre(nodes)
    x = 0.5 * sp.Lb * (xg + 1.0)
    w = 0.5 * sp.Lb * wg
    phi, ddphi = _phi(np.arange(1, n + 1, dtype=float), x, sp.Lb)
    Mpp = 2.0 * sp.rho * (phi * w) @ phi.T
    m_psip = 2.0 * sp.rho * (phi * w) @ (x + sp.r)
    Kpp = 2.0 * sp.EI * (ddphi * w) @ ddphi.T
    # Symmetrize away quadrature round-off so Cholesky-based checks see exact symmetry.
    Mpp = 0.5 * (Mpp + Mpp.T)
    Kpp = 0.5 * (Kpp + Kpp.T)
    Cpp = (sp.CI / sp.EI) * Kpp
    return Mpp, m_psip, Kpp, Cpp


class Spacecraft:
    """The N-mode model with its constant matrices computed once.

    State layout: x = [psi, p_1..p_N, psi_dot, p_dot_1..p_dot_N] (length 2N + 2).
    """

    def __init__(self, sp: SpacecraftParams):
        self.params = sp
        n = self.N = sp.num_modes
        self.Mpp, self.m_psip, self.Kpp, self.Cpp = modal_integrals(sp)
        self.M0 = np.zeros((n + 1, n + 1))
        self.M0[0, 0] = sp.J + 2.0 * sp.J1
        self.M0[0, 1:] = self.M0[1:, 0] = self.m_psip
        self.M0[1:, 1:] = self.Mpp
        self.K = scipy.linalg.block_diag(0.0, self.Kpp)
        self.C = scipy.linalg.block_diag(0.0, self.Cpp)
        self.M0_inv = scipy.linalg.inv(self.M0)
        self.w = self.M0_inv[:, 0].copy()     # M(0)^-1 e0: Sherman-Morrison direction
        self.tip = tip_shape(n)

    # --- pieces of eq. (2) -------------------------------------------------------------------------
    def split(self, x: np.ndarray):
        n = self.N
        return x[0], x[1:n + 1], x[n + 1], x[n + 2:2 * n + 2]

    def mass_matrix(self, p: np.ndarray) -> np.ndarray:
        """M(p) = M(0) + (p' Mpp p) e0 e0' (eq. 5)."""
        M = self.M0.copy()
        M[0, 0] += p @ self.Mpp @ p
        return M

    def forces(self, x: np.ndarray, torque: float) -> np.ndarray:
        """F(x, u + d) with M(p) q_ddot = F: every term of eq. (2) except the inertial ones."""
        psi, p, psid, pd = self.split(x)
        Om2 = self.params.Omega ** 2
        Mp = self.Mpp @ p
        s = p @ Mp
        F = np.empty(self.N + 1)
        F[0] = (torque - 3.0 * Om2 * math.sin(2 * psi) * (self.params.J1 - 0.5 * s)
                - 2.0 * (psid + self.params.Omega) * (Mp @ pd)
                - 3.0 * Om2 * math.cos(2 * psi) * (self.m_psip @ p))
        F[1:] = (-1.5 * Om2 * math.sin(2 * psi) * self.m_psip - self.Cpp @ pd - self.Kpp @ p
                 + (psid ** 2 + 2.0 * self.params.Omega * psid + 3.0 * Om2 * math.sin(psi) ** 2) * Mp)
        return F

    def rhs(self, x: np.ndarray, torque: float) -> np.ndarray:
        """dx/dt of the full nonlinear model, solved with a dense M(p) (reference implementation)."""
        n = self.N
        qdd = np.linalg.solve(self.mass_matrix(x[1:n + 1]), self.forces(x, torque))
        return np.concatenate([x[n + 1:], qdd])

    # --- linear model (13) ---------------------------------------------------------------------------
    def linear_model(self, lam: float):
        """(A, B, H) at x = 0 with h(x) dropped; y = psi_dot + lam psi = H x."""
        n = self.N
        A = np.zeros((2 * n + 2, 2 * n + 2))
        A[:n + 1, n + 1:] = np.eye(n + 1)
        A[n + 1:, :n + 1] = -self.M0_inv @ self.K
        A[n + 1:, n + 1:] = -self.M0_inv @ self.C
        B = np.zeros(2 * n + 2)
        B[n + 1:] = self.w
        H = np.zeros(2 * n + 2)
        H[0], H[n + 1] = lam, 1.0
        return A, B, H

    # --- outputs ------------------------------------------------------------------------------------
    def tip_deflection(self, x: np.ndarray) -> float:
        return float(self.tip @ x[1:self.N + 1])

    def tip_rate(self, x: np.ndarray) -> float:
        return float(self.tip @ x[self.N + 2:2 * self.N + 2])

    def energy(self, x: np.ndarray) -> float:
        """Jacobi integral of eq. (2) in the orbiting frame; conserved when u = d = 0 and CI = 0.

        With Omega = 0 it is the kinetic plus strain energy.
        """
        sp = self.params
        psi, p, psid, pd = self.split(x)
        qd = x[self.N + 1:]
        s = p @ self.Mpp @ p
        Om2 = sp.Omega ** 2
        kinetic = 0.5 * qd @ self.mass_matrix(p) @ qd
        strain = 0.5 * p @ self.Kpp @ p
        frame = -0.5 * Om2 * (sp.J + 2 * sp.J1 + s)
        gravity = (-0.75 * Om2 * math.cos(2 * psi) * (2 * sp.J1 - s)
                   + 1.5 * Om2 * math.sin(2 * psi) * (self.m_psip @ p) - 0.25 * Om2 * (2 * sp.J1 + s))
        return float(kinetic + strain + frame + gravity)

    def oscillation_rate(self) -> float:
        """Largest |Im lambda| of the linear model: the fastest motion that is not damped out at once."""
        A, _, _ = self.linear_model(1.0)
        return float(np.max(np.abs(np.linalg.eigvals(A).imag)))

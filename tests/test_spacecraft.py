"""The modal model of flexsat_ros.model.spacecraft against closed forms and an independent derivation.

The equations of motion are checked against a Lagrangian written here from scratch: point masses of the
two appendages (deflection w(x) = sum phi_i(x) p_i, antisymmetric), inertial rate Omega + psi_dot, the
gravity-gradient potential -(Omega^2/2) sum dm (3 (rho . e_r)^2 - |rho|^2) with the appendages along the
local vertical at psi = 0, strain energy and Kelvin-Voigt dissipation. Its derivatives are taken by the
complex step (exact to round-off), so no tolerance hides a wrong term.
"""
import math

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from flexsat_ros.model.spacecraft import (Spacecraft, SpacecraftParams, _phi, modal_integrals,
                                          orbit_rate, tip_shape)

from nominal import NOMINAL, mass_matrix_direct  # noqa: E402
from tolerance import EPS, LEGGAUSS_TOL, assert_close, skeel_cond  # noqa: E402


# --- the admissible functions, written again from eq. (46) ------------------------------------------------
def phi(i, x, Lb):
    a = i * math.pi * x / Lb
    return 1.0 - np.cos(a) + 0.5 * (-1.0) ** (i + 1) * a ** 2


def ddphi(i, x, Lb):
    k = i * math.pi / Lb
    return k * k * (np.cos(k * x) + (-1.0) ** (i + 1))


def test_orbit_rate_400km():
    assert orbit_rate(400e3) == pytest.approx(1.13137e-3, rel=1e-5)
    assert NOMINAL.Omega == pytest.approx(1.13137e-3, rel=1e-5)


def test_admissible_functions_clamped_free():
    """phi(0) = phi'(0) = 0 (clamped at the hub), phi''(Lb) = phi'''(Lb) = 0 (free tip), and _phi agrees."""
    Lb, h = 30.0, 1e-3
    i = np.arange(1, 11, dtype=float)
    x = np.array([0.0, h, 2 * h, Lb - 2 * h, Lb - h, Lb])
    ph, dd = _phi(i, x, Lb)
    for k, ii in enumerate(i):
        # the same formula in another order of operations: round-off at the row's largest |value|
        assert_close(ph[k], phi(ii, x, Lb), ulps=16)
        assert_close(dd[k], ddphi(ii, x, Lb), ulps=16)
    assert np.all(ph[:, 0] == 0.0)
    assert np.all(np.abs((ph[:, 1] - ph[:, 0]) / h) < 1e-2 * (i * math.pi / Lb) ** 2)   # phi'(0) ~ O(h)
    assert_close(dd[:, -1], 0.0 * i, ulps=4, scale=(i * math.pi / Lb) ** 2)   # k^2 (cos(i pi) + s_i): two terms k^2
    third = (dd[:, -1] - dd[:, -2]) / h
    assert np.all(np.abs(third) < 1e-2 * (i * math.pi / Lb) ** 4)


@pytest.mark.parametrize('N', [1, 5, 20, 50])
def test_modal_matrices_symmetric_positive_definite(N):
    Mpp, m, Kpp, Cpp = modal_integrals(NOMINAL.with_(num_modes=N))
    for A in (Mpp, Kpp):
        assert A.shape == (N, N)
        np.testing.assert_array_equal(A, A.T)     # modal_integrals symmetrizes: (a + b) / 2 is exact
        L = np.linalg.cholesky(A)           # raises LinAlgError unless positive definite
        assert np.all(np.diag(L) > 0)
    assert m.shape == (N,)
    # M(0) itself must be positive definite: the rigid inertia exceeds what the modes can carry.
    np.linalg.cholesky(Spacecraft(NOMINAL.with_(num_modes=N)).M0)


@pytest.mark.parametrize('N', [1, 5, 20, 50])
def test_quadrature_converged(N):
    sp = NOMINAL.with_(num_modes=N)
    default = modal_integrals(sp)
    doubled = modal_integrals(sp, nodes=2 * (4 * N + 48))
    for a, b in zip(default, doubled):
        # Round-off of n- and 2n-term sums (n = 4N + 48) and the rules' own accuracy, at each entry's
        # sum |terms|: |b_a| for m (phi_a has one sign), sqrt(b_aa b_bb) for a matrix (Cauchy-Schwarz).
        scale = np.abs(b) if b.ndim == 1 else np.sqrt(np.outer(np.diag(b), np.diag(b)))
        assert_close(a, b, ulps=1.5 * (4 * N + 48), method_tol=LEGGAUSS_TOL, scale=scale)


@pytest.mark.parametrize('N', [1, 5, 20])
def test_stiffness_closed_form(N):
    """Kpp_ij = 2 EI k_i^2 k_j^2 Lb (delta_ij / 2 + s_i s_j), k_i = i pi / Lb, s_i = (-1)^(i+1):
    the cosines integrate to zero over whole half-periods."""
    sp = NOMINAL.with_(num_modes=N)
    _, _, Kpp, Cpp = modal_integrals(sp)
    i = np.arange(1, N + 1, dtype=float)
    k2 = (i * math.pi / sp.Lb) ** 2
    s = (-1.0) ** (i + 1)
    K = 2 * sp.EI * np.outer(k2, k2) * sp.Lb * (0.5 * np.eye(N) + np.outer(s, s))
    # an (4N + 48)-node sum (worst case n/2 ulps of sqrt(K_aa K_bb)) and the rule; a few roundings in K
    assert_close(Kpp, K, ulps=(4 * N + 48) / 2 + 8, method_tol=LEGGAUSS_TOL,
                 scale=np.sqrt(np.outer(np.diag(K), np.diag(K))))
    np.testing.assert_array_equal(Cpp, sp.CI / sp.EI * Kpp)     # the same product: exact


def test_mass_integrals_adaptive_quadrature():
    """Mpp and m_psip of N = 5 against scipy's adaptive quad of the formulas of eq. (3)."""
    sp = NOMINAL
    Mpp, m, _, _ = modal_integrals(sp)
    for a in range(1, 6):
        ref = 2 * sp.rho * scipy.integrate.quad(lambda x: (x + sp.r) * phi(a, x, sp.Lb), 0, sp.Lb,
                                                epsabs=0, epsrel=1e-13, limit=200)[0]
        # quad's epsrel and our rule's accuracy, at |m_a| (phi_a has one sign, so that is sum |terms|)
        assert_close(m[a - 1], ref, method_tol=1e-13 + LEGGAUSS_TOL, scale=abs(ref))
        for b in range(1, 6):
            ref = 2 * sp.rho * scipy.integrate.quad(lambda x: phi(a, x, sp.Lb) * phi(b, x, sp.Lb), 0,
                                                    sp.Lb, epsabs=0, epsrel=1e-13, limit=200)[0]
            assert_close(Mpp[a - 1, b - 1], ref, method_tol=1e-13 + LEGGAUSS_TOL,
                         scale=math.sqrt(Mpp[a - 1, a - 1] * Mpp[b - 1, b - 1]))     # Cauchy-Schwarz


def test_clamped_modes_converge_to_euler_bernoulli_cantilever():
    """The generalized eigenvalues of (Kpp, Mpp) are the hub-clamped appendage: as N grows they approach
    (beta_n Lb)^2 sqrt(EI / (rho Lb^4)) with cos(beta L) cosh(beta L) = -1 (Rayleigh-Ritz: from above)."""
    import scipy.optimize
    sp = NOMINAL
    roots = [scipy.optimize.brentq(lambda b: math.cos(b) * math.cosh(b) + 1, lo, lo + 3)
             for lo in (1.0, 4.0, 7.0)]
    exact = np.array(roots) ** 2 * math.sqrt(sp.EI / (sp.rho * sp.Lb ** 4))
    assert exact[0] == pytest.approx(0.33833, rel=1e-4)
    prev = None
    for N, rel in ((5, 2e-2), (20, 1e-4), (50, 1e-5)):
        Mpp, _, Kpp, _ = modal_integrals(sp.with_(num_modes=N))
        w = np.sqrt(scipy.linalg.eigh(Kpp, Mpp, eigvals_only=True)[:3])
        np.testing.assert_allclose(w, exact, rtol=rel)
        assert np.all(w >= exact * (1 - 1e-9))
        if prev is not None:
            assert np.all(w <= prev * (1 + 1e-9))
        prev = w


def test_tip_shape_formula():
    i = np.arange(1, 31, dtype=float)
    formula = 1.0 - (-1.0) ** i + 0.5 * (-1.0) ** (i + 1) * (i * math.pi) ** 2
    np.testing.assert_array_equal(tip_shape(30), formula)       # the same expression: exact
    # phi at x = Lb: a = i pi x / Lb rounds 3 times, a^2 doubles it; no entry is near zero
    assert_close(tip_shape(30), phi(i, 30.0, 30.0), ulps=8, scale='each')
    assert_close(tip_shape(3)[0], 2 + math.pi ** 2 / 2, ulps=4)
    sc = Spacecraft(NOMINAL)
    x = np.zeros(12)
    x[1:6] = [0.1, -0.2, 0.03, 0.0, 0.01]
    x[7:12] = [1.0, 0, 0, 0, 0]
    assert_close(sc.tip_deflection(x), sum(phi(k + 1, 30.0, 30.0) * x[1 + k] for k in range(5)), ulps=16,
                 scale=sum(abs(phi(k + 1, 30.0, 30.0) * x[1 + k]) for k in range(5)))   # a 5-term dot
    assert_close(sc.tip_rate(x), phi(1, 30.0, 30.0), ulps=8)


@pytest.mark.parametrize('N', [1, 5, 20])
def test_mass_matrix_rank_one_equals_direct(N):
    sc = Spacecraft(NOMINAL.with_(num_modes=N))
    rng = np.random.default_rng(N)
    for _ in range(3):
        p = rng.normal(size=N) * 0.1
        M = sc.mass_matrix(p)
        direct = mass_matrix_direct(sc, p)
        # Only M_00 = (J + 2 J1) + p'Mpp p is computed (the direct sum adds N^2 terms one by one: worst case
        # N^2 / 2 ulps of their sum |terms|); every other entry is a copy, exact.
        assert np.array_equal(M.ravel()[1:], direct.ravel()[1:])
        assert_close(M[0, 0], direct[0, 0], ulps=N * N + 2 * N + 2,
                     scale=M[0, 0] + np.abs(p) @ np.abs(sc.Mpp) @ np.abs(p))
        D = M - sc.mass_matrix(np.zeros(N))
        assert np.count_nonzero(D) == 1                  # M(p) - M(0): only D_00, the rest exactly 0
        # (M0_00 + s) - M0_00 is exact (Sterbenz), so D_00 is s to the rounding of M_00 alone
        assert_close(D[0, 0], p @ sc.Mpp @ p, ulps=1, scale=M[0, 0])
        np.linalg.cholesky(M)


def test_HB_nominal():
    """HB = [M(0)^-1]_11 = 1 / (J + 2 J1 - m' Mpp^-1 m) (Schur complement), about 1/1005 for N = 5."""
    sc = Spacecraft(NOMINAL)
    schur = NOMINAL.J + 2 * NOMINAL.J1 - sc.m_psip @ np.linalg.solve(sc.Mpp, sc.m_psip)
    A, B, H = sc.linear_model(100.0)
    # inv(M(0))_00 against the Schur complement: w0 = 1 / (z'M(0)z) with z = w / w0, whose condition under
    # relative changes of M(0)'s entries is |w|'|M(0)||w| / w0 (211 for N = 5); times round-off
    w = sc.w
    cond = np.abs(w) @ np.abs(sc.M0) @ np.abs(w) / w[0]
    assert_close(H @ B, 1.0 / schur, ulps=16, cond=cond)
    assert_close(sc.M0_inv[0, 0], 1.0 / schur, ulps=16, cond=cond)
    assert 1.0 / (H @ B) == pytest.approx(1005.0, rel=1e-3)


# --- an independent Lagrangian ------------------------------------------------------------------------------
class Lagrangian:
    """L(q, q_dot) and the Rayleigh function of the two-appendage spacecraft, complex-step safe."""

    def __init__(self, sp: SpacecraftParams, nodes: int = 160):
        self.sp = sp
        xg, wg = np.polynomial.legendre.leggauss(nodes)
        self.x = 0.5 * sp.Lb * (xg + 1)
        self.wq = 0.5 * sp.Lb * wg
        i = np.arange(1, sp.num_modes + 1, dtype=float)
        self.Phi = np.array([phi(k, self.x, sp.Lb) for k in i])          # N x nodes
        self.DD = np.array([ddphi(k, self.x, sp.Lb) for k in i])
        self.l = self.x + sp.r
        self.I_beam = 2 * sp.rho * np.sum(self.wq * self.l ** 2)         # what rho alone would give

    def _int(self, f):
        return np.sum(self.wq * f)

    def L(self, q, qd):
        sp, N = self.sp, self.sp.num_modes
        psi, p = q[0], q[1:]
        th_d = sp.Omega + qd[0]
        w = p @ self.Phi
        wd = qd[1:] @ self.Phi
        T = 0.5 * sp.J * th_d ** 2
        V = 0.0
        for sign in (1.0, -1.0):             # appendage at body (l, w) and at (-l, -w)
            bx, by = sign * self.l, sign * w
            vx, vy = -th_d * by, th_d * bx + sign * wd          # omega x rho + rho_dot_rel
            T = T + 0.5 * sp.rho * self._int(vx ** 2 + vy ** 2)
            radial = bx * np.cos(psi) - by * np.sin(psi)       # rho . e_r, e_r = local vertical
            V = V - 0.5 * sp.Omega ** 2 * sp.rho * self._int(3 * radial ** 2 - bx ** 2 - by ** 2)
        # J1 is a given rigid inertia, not rho's: swap the rigid part of the beam for 2 J1.
        for I_r, sgn in ((self.I_beam, -1.0), (2 * sp.J1, 1.0)):
            T = T + sgn * 0.5 * I_r * th_d ** 2
            V = V + sgn * (-0.5 * sp.Omega ** 2 * (3 * I_r * np.cos(psi) ** 2 - I_r))
        V = V + sp.EI * self._int((p @ self.DD) ** 2)          # 2 appendages x 1/2 int EI w''^2
        assert N == len(p)
        return T - V

    def R(self, qd):
        return self.sp.CI * self._int((qd[1:] @ self.DD) ** 2)

    @staticmethod
    def grad(f, z, h=1e-30):
        z = np.asarray(z, dtype=complex)
        out = np.empty(len(z))
        for j in range(len(z)):
            dz = z.copy()
            dz[j] += 1j * h
            out[j] = f(dz).imag / h
        return out

    def momentum(self, q, qd):
        return self.grad(lambda z: self.L(q.astype(complex), z), qd)

    def equations(self, x, u):
        """(M, F) with M q_ddot = F from Euler-Lagrange: M = d pi / d q_dot, F = Q + dL/dq - (d pi/dq) q_dot
        - dR/dq_dot. pi is affine in q_dot and quadratic in q along q_dot, so the differences are exact."""
        n = self.sp.num_modes + 1
        q, qd = x[:n], x[n:]
        pi0 = self.momentum(q, qd)
        M = np.column_stack([self.momentum(q, qd + e) - pi0 for e in np.eye(n)])
        eps = 0.5
        dpi = (self.momentum(q + eps * qd, qd) - self.momentum(q - eps * qd, qd)) / (2 * eps)
        dLdq = self.grad(lambda z: self.L(z, qd.astype(complex)), q)
        Q = np.zeros(n)
        Q[0] = u
        F = Q + dLdq - dpi - self.grad(self.R, qd)
        return M, F

    def jacobi(self, x):
        n = self.sp.num_modes + 1
        q, qd = x[:n], x[n:]
        return float(qd @ self.momentum(q, qd) - self.L(q.astype(complex), qd.astype(complex)).real)


def random_state(N, rng, scale=1.0):
    x = np.empty(2 * N + 2)
    x[0] = rng.uniform(-1.5, 1.5)
    x[1:N + 1] = scale * rng.normal(size=N) * 0.1 / np.arange(1, N + 1) ** 2
    x[N + 1] = scale * rng.normal() * 0.05
    x[N + 2:] = scale * rng.normal(size=N) * 0.1 / np.arange(1, N + 1)
    return x


# The Lagrangian's M and F are differences of momenta (M's columns pi(q, q_dot + e_j) - pi(q, q_dot), F's
# d pi / dq along q_dot over 2 eps = 1 s), each a 160-node quadrature: their round-off is at the momenta's
# size (worst-case summation, 80 ulps each) and the rules' accuracy LEGGAUSS_TOL.
LAG_ULPS = 160


def momentum_scales(lag, x):
    """(scale of M, scale of F): the largest |momentum| each is a difference of (per unit q_dot, per s)."""
    n = lag.sp.num_modes + 1
    q, qd = x[:n], x[n:]
    return (max(np.abs(lag.momentum(q, qd + e)).max() for e in np.eye(n)),
            max(np.abs(lag.momentum(q + h * qd, qd)).max() for h in (-0.5, 0.5)))


@pytest.mark.parametrize('N,Omega', [(1, 0.05), (3, 0.05), (5, 0.05), (5, None), (5, 0.0)])
def test_equations_of_motion_match_lagrangian(N, Omega):
    sp = NOMINAL.with_(num_modes=N) if Omega is None else NOMINAL.with_(num_modes=N, Omega=Omega)
    sc, lag = Spacecraft(sp), Lagrangian(sp)
    rng = np.random.default_rng(10 * N + 1)
    for _ in range(3):
        x = random_state(N, rng)
        u = rng.normal() * 20
        M, F = lag.equations(x, u)
        p = x[1:N + 1]
        s_M, s_F = momentum_scales(lag, x)
        assert_close(sc.mass_matrix(p), M, ulps=LAG_ULPS, method_tol=LEGGAUSS_TOL, scale=s_M)
        assert_close(sc.forces(x, u), F, ulps=LAG_ULPS, method_tol=LEGGAUSS_TOL, scale=max(s_F, np.abs(F).max()))
        qdd = np.linalg.solve(M, F)
        rhs = sc.rhs(x, u)
        np.testing.assert_array_equal(rhs[:N + 1], x[N + 1:])
        # first-order perturbation: the solve turns relative errors of M and F (the Lagrangian's accuracy,
        # LAG_ULPS and LEGGAUSS_TOL) into Skeel's condition times as much in q_ddot, at its largest entry
        assert_close(rhs[N + 1:], qdd, ulps=LAG_ULPS + LEGGAUSS_TOL / EPS, cond=skeel_cond(M, qdd))


@pytest.mark.parametrize('N', [1, 5])
def test_gravity_gradient_terms_at_nominal_orbit(N):
    """The Omega-dependent part of eq. (2) alone (about 1e-3 N m), compared at its own scale."""
    sp = NOMINAL.with_(num_modes=N)
    sp0 = sp.with_(Omega=0.0)
    rng = np.random.default_rng(7)
    for _ in range(3):
        x = random_state(N, rng)
        d_code = Spacecraft(sp).forces(x, 0.0) - Spacecraft(sp0).forces(x, 0.0)
        d_lag = Lagrangian(sp).equations(x, 0.0)[1] - Lagrangian(sp0).equations(x, 0.0)[1]
        assert np.abs(d_lag).max() > 1e-5
        # d_lag's round-off is that of the two F, at their momenta's scale, not d's (~1e-3 of F)
        s_F = max(max(momentum_scales(lg, x)[1], np.abs(lg.equations(x, 0.0)[1]).max())
                  for lg in (Lagrangian(sp), Lagrangian(sp0)))
        assert_close(d_code, d_lag, ulps=2 * LAG_ULPS, method_tol=2 * LEGGAUSS_TOL, scale=s_F)


@pytest.mark.parametrize('N,Omega', [(1, 0.05), (5, 0.05), (5, None), (5, 0.0)])
def test_energy_is_the_jacobi_integral(N, Omega):
    """energy(x) = q_dot . dL/dq_dot - L up to one constant (Jacobi's integral of the orbiting frame)."""
    sp = NOMINAL.with_(num_modes=N) if Omega is None else NOMINAL.with_(num_modes=N, Omega=Omega)
    sc, lag = Spacecraft(sp), Lagrangian(sp)
    rng = np.random.default_rng(3)
    states = [random_state(N, rng) for _ in range(5)]
    diffs = [sc.energy(x) - lag.jacobi(x) for x in states]
    n = N + 1
    # the size of the integral's terms: sum |terms| of the kinetic and strain forms, frame and gravity ~ Om^2 M_00
    scale = max(0.5 * np.abs(x[n:]) @ np.abs(sc.mass_matrix(x[1:n])) @ np.abs(x[n:])
                + 0.5 * np.abs(x[1:n]) @ np.abs(sc.Kpp) @ np.abs(x[1:n]) + sp.Omega ** 2 * sc.mass_matrix(x[1:n])[0, 0]
                for x in states)
    assert_close(diffs, np.full(5, diffs[0]), ulps=LAG_ULPS, method_tol=LEGGAUSS_TOL, scale=scale)
    if Omega == 0.0:
        assert_close(diffs[0], 0.0, ulps=LAG_ULPS, method_tol=LEGGAUSS_TOL, scale=scale)   # no constant
        x = random_state(N, rng)
        ke = 0.5 * x[n:] @ sc.mass_matrix(x[1:n]) @ x[n:] + 0.5 * x[1:n] @ sc.Kpp @ x[1:n]
        assert_close(sc.energy(x), ke, ulps=8,
                     scale=0.5 * np.abs(x[n:]) @ np.abs(sc.mass_matrix(x[1:n])) @ np.abs(x[n:])
                     + 0.5 * np.abs(x[1:n]) @ np.abs(sc.Kpp) @ np.abs(x[1:n]))


@pytest.mark.parametrize('Omega', [0.0, None, 0.05])
def test_origin_is_equilibrium(Omega):
    sp = NOMINAL if Omega is None else NOMINAL.with_(Omega=Omega)
    sc = Spacecraft(sp)
    assert np.all(sc.rhs(np.zeros(12), 0.0) == 0.0)
    assert np.any(sc.rhs(np.zeros(12), 1.0) != 0.0)


def test_rhs_odd_without_orbit_rate():
    """With Omega = 0, rhs(-x, -u) = -rhs(x, u); Coriolis-like Omega p'Mpp p_dot breaks it otherwise."""
    rng = np.random.default_rng(5)
    sc = Spacecraft(NOMINAL.with_(Omega=0.0))
    for _ in range(5):
        x, u = random_state(5, rng), rng.normal() * 10
        assert_close(sc.rhs(-x, -u), -sc.rhs(x, u), ulps=2)    # rounding is sign-symmetric: exact in practice
    sc = Spacecraft(NOMINAL.with_(Omega=0.05))
    x, u = random_state(5, rng), 1.0
    assert np.abs(sc.rhs(-x, -u) + sc.rhs(x, u)).max() > 1e-6


@pytest.mark.parametrize('N', [1, 5, 20])
def test_linear_model_is_the_jacobian_at_rest(N):
    """With Omega = 0, h(x) is quadratic and higher: A and B are exactly the Jacobian of rhs at x = 0."""
    sc = Spacecraft(NOMINAL.with_(num_modes=N, Omega=0.0))
    A, B, H = sc.linear_model(7.0)
    n = 2 * N + 2
    h = 1e-7
    J = np.column_stack([(sc.rhs(h * e, 0.0) - sc.rhs(-h * e, 0.0)) / (2 * h) for e in np.eye(n)])
    # Each rhs solves M(0) q_ddot = F (Cholesky), A and B come from inv(M(0)): round-off times Skeel's
    # condition of that solve, at each column's largest acceleration. Along p_j the difference also holds the
    # cubic remainder (p'Mpp p) w (w'F) / h <= h^2 Mpp_jj max|w| of the column. The first N + 1 rows are exact.
    acc = A[N + 1:]
    remainder = h * h * np.r_[0.0, np.diag(sc.Mpp), np.zeros(N + 1)] * np.abs(sc.w).max()
    assert_close(J, A, ulps=16, cond=skeel_cond(sc.M0, acc), method_tol=remainder, scale=np.abs(acc).max(axis=0))
    assert_close((sc.rhs(np.zeros(n), 1.0) - sc.rhs(np.zeros(n), -1.0)) / 2, B, ulps=16,
                 cond=skeel_cond(sc.M0, sc.w))
    expected_H = np.zeros(n)
    expected_H[0], expected_H[N + 1] = 7.0, 1.0
    np.testing.assert_array_equal(H, expected_H)


# --- hyper minimum phase (the design's premise) ----------------------------------------------------------------
def transmission_zeros(A, B, H):
    """Finite generalized eigenvalues of the Rosenbrock pencil [[A, B], [H, 0]] - s [[I, 0], [0, 0]]."""
    n = len(A)
    R = np.block([[A, B[:, None]], [H[None, :], np.zeros((1, 1))]])
    E = scipy.linalg.block_diag(np.eye(n), 0.0)
    # Balance the pencil: the zeros span 1e-2 .. 1e5 rad/s for N = 20.
    s = np.ones(n + 1)
    s[:n] = 1.0 / np.maximum(np.abs(A).max(axis=1), 1.0) ** 0.5
    Dl, Dr = np.diag(s), np.diag(1 / s)
    alpha, beta = scipy.linalg.eig(Dl @ R @ Dr, Dl @ E @ Dr, right=False, homogeneous_eigvals=True)
    finite = np.abs(beta) > 1e-9 * np.abs(alpha)
    return alpha[finite] / beta[finite]


@pytest.mark.parametrize('lam', [100.0, 1.0])
@pytest.mark.parametrize('N', list(range(1, 21)))
def test_hyper_minimum_phase(N, lam):
    """Zeros of L(s) = H (sI - A)^-1 B: s = -lam and the clamped-hub modes det(Mpp s^2 + Cpp s + Kpp) = 0
    (the psi row's cofactor), all in the open left half plane; HB > 0."""
    sc = Spacecraft(NOMINAL.with_(num_modes=N))
    A, B, H = sc.linear_model(lam)
    assert H @ B > 0
    z = transmission_zeros(A, B, H)
    assert len(z) == 2 * N + 1                       # relative degree one
    assert np.all(z.real < 0)
    # Independent closed form of the zeros. Cpp = c Kpp, so each clamped mode w^2 gives s^2 + c w^2 s + w^2.
    w2 = scipy.linalg.eigh(sc.Kpp, sc.Mpp, eigvals_only=True)
    c = NOMINAL.CI / NOMINAL.EI
    expected = [-lam]
    for w in w2:
        expected += list(np.roots([1.0, c * w, w]))
    expected = np.array(expected, dtype=complex)
    assert np.all(expected.real < 0)
    for e in expected:
        nearest = np.min(np.abs(z - e))
        assert nearest <= 1e-6 * max(abs(e), 1.0), (e, nearest)

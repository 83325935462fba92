"""An independent check of the structure model: exact frequency equation and a Hermite finite-element beam.

The assumed-mode model (flexsat_ros.model.spacecraft, eq. 2-3 with the admissible functions 46) is
compared with two models built here from the continuum alone, without its modal integrals:

- the exact frequency equation of a rigid hub of inertia J_h with two Euler-Bernoulli beams clamped at
  radius r, bending antisymmetrically (pure numpy/scipy);
- a finite-element model of the same system, Hermite cubic beam elements, its open-loop response to
  case A1's torque history integrated with an exact zero-order hold.

How J and J1 enter: eq. (2) has J + 2 J1 where the continuum has J_h + 2 int rho (r + x)^2 dx, the hub's
inertia plus the beams' own rigid inertia (1986 kg m^2 each for the paper's rho, r, Lb). The paper's
values are used as given (J = 3972, J1 = 500), so the continuum equivalent has J_h = J + 2 J1 - 3972
= 1000 kg m^2 (docs/model.md). The models here take J + 2 J1 as the total rigid inertia, like eq. (2).
"""
import math

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize

from flexsat_ros import params
from flexsat_ros.model.loop import simulate
from flexsat_ros.model.plant import PlantModel
from flexsat_ros.model.config import plant_config, spacecraft_params
from flexsat_ros.model.spacecraft import Spacecraft, SpacecraftParams, deflection_shape, shape_at_Lb, tip_shape

from nominal import NOMINAL  # noqa: E402
from tolerance import assert_close  # noqa: E402
CANTILEVER_BETA_L = (1.8751, 4.6941, 7.8548)


def beam_rigid_inertia(sp: SpacecraftParams) -> float:
    """int_0^Lb rho (r + x)^2 dx over one beam [kg m^2]."""
    return sp.rho * ((sp.r + sp.Lb) ** 3 - sp.r ** 3) / 3.0


def equivalent_hub_inertia(sp: SpacecraftParams) -> float:
    """J_h of the continuum whose total rigid inertia is eq. (2)'s J + 2 J1."""
    return sp.J + 2.0 * sp.J1 - 2.0 * beam_rigid_inertia(sp)


# --- exact frequency equation --------------------------------------------------------------------------
def frequency_matrix(beta: float, sp: SpacecraftParams, J_h: float) -> np.ndarray:
    """Y(x) = A cosh bx + B sinh bx + C cos bx + D sin bx, the absolute transverse displacement
    (r + x) theta + w(x). Rows: Y(0) = r Y'(0) (clamped at radius r, theta = Y'(0)); the hub,
    -J_h w^2 theta = 2 EI (Y''(0) - r Y'''(0)), divided by EI b^2 J_h (so J_h = inf clamps the hub);
    the free end Y''(Lb) = Y'''(Lb) = 0, divided by b^2 cosh(b Lb), b^3 cosh(b Lb)."""
    b, L, r = beta, sp.Lb, sp.r
    ch, sh, c, s = 1.0, math.tanh(b * L), math.cos(b * L) / math.cosh(b * L), math.sin(b * L) / math.cosh(b * L)
    hub = 0.0 if math.isinf(J_h) else 2.0 / J_h
    return np.array([
        [1.0, -r * b, 1.0, -r * b],
        [hub, b ** 3 / sp.rho - hub * r * b, -hub, b ** 3 / sp.rho + hub * r * b],
        [ch, sh, -c, -s],
        [sh, ch, s, -c],
    ])


def exact_frequencies(sp: SpacecraftParams, J_h: float, count: int = 3) -> np.ndarray:
    """The first ``count`` nonzero natural frequencies [rad/s], w = b^2 sqrt(EI / rho)."""
    def det(bL):
        return np.linalg.det(frequency_matrix(bL / sp.Lb, sp, J_h))
    grid = np.linspace(0.05, 4.0 * count + 4.0, 4000)
    vals = [det(x) for x in grid]
    roots = [scipy.optimize.brentq(det, grid[i], grid[i + 1], xtol=1e-14)
             for i in range(len(grid) - 1) if vals[i] * vals[i + 1] < 0][:count]
    assert len(roots) == count
    return (np.array(roots) / sp.Lb) ** 2 * math.sqrt(sp.EI / sp.rho)


# --- Hermite cubic finite elements ---------------------------------------------------------------------
def hermite(xi, h):
    """Cubic Hermite shape functions on an element of length h (dofs w, w' at both ends)."""
    xi = np.asarray(xi, dtype=float)
    return np.array([1 - 3 * xi ** 2 + 2 * xi ** 3, h * (xi - 2 * xi ** 2 + xi ** 3),
                     3 * xi ** 2 - 2 * xi ** 3, h * (xi ** 3 - xi ** 2)])


def finite_elements(sp: SpacecraftParams, ne: int):
    """(M, K, evaluate): q = [theta, w_1, w'_1, ..., w_ne, w'_ne] (node 0 clamped at the hub), two beams
    bending antisymmetrically; evaluate(q_rows, x) gives w at x metres along the beam."""
    h = sp.Lb / ne
    Me = sp.rho * h / 420.0 * np.array([[156, 22 * h, 54, -13 * h], [22 * h, 4 * h * h, 13 * h, -3 * h * h],
                                        [54, 13 * h, 156, -22 * h], [-13 * h, -3 * h * h, -22 * h, 4 * h * h]])
    Ke = sp.EI / h ** 3 * np.array([[12, 6 * h, -12, 6 * h], [6 * h, 4 * h * h, -6 * h, 2 * h * h],
                                    [-12, -6 * h, 12, -6 * h], [6 * h, 2 * h * h, -6 * h, 4 * h * h]])
    xg, wg = np.polynomial.legendre.leggauss(3)      # exact for the cubic times linear coupling
    xi, wq = 0.5 * (xg + 1.0), 0.5 * wg
    n = 2 * (ne + 1)
    Mw, Kw, coupling = np.zeros((n, n)), np.zeros((n, n)), np.zeros(n)
    for e in range(ne):
        dofs = slice(2 * e, 2 * e + 4)
        Mw[dofs, dofs] += Me
        Kw[dofs, dofs] += Ke
        coupling[dofs] += sp.rho * h * (hermite(xi, h) * wq) @ (sp.r + (e + xi) * h)
    M = np.zeros((n - 1, n - 1))
    M[0, 0] = sp.J + 2.0 * sp.J1
    M[0, 1:] = M[1:, 0] = 2.0 * coupling[2:]
    M[1:, 1:] = 2.0 * Mw[2:, 2:]
    K = np.zeros_like(M)
    K[1:, 1:] = 2.0 * Kw[2:, 2:]

    def evaluate(q, x):
        e = min(int(x // h), ne - 1)
        w = np.hstack([np.zeros((len(q), 2)), q[:, 1:]])
        return w[:, 2 * e:2 * e + 4] @ hermite((x - e * h) / h, h)
    return M, K, evaluate


def natural_frequencies(M, K, count=3) -> np.ndarray:
    """Nonzero undamped frequencies of M q'' + K q = 0 (the rigid mode of a free hub dropped)."""
    lam = np.sort(scipy.linalg.eigh(K, M, eigvals_only=True))
    return np.sqrt(lam[lam > 1e-9 * lam[-1]][:count])


def zoh_response(M, K, C, u, T):
    """q(t_k), k = 0..K, of M q'' + C q' + K q = e0 u from rest, u held over each period (exact)."""
    n = M.shape[0]
    Minv = np.linalg.inv(M)
    Z = np.zeros((2 * n + 1, 2 * n + 1))
    Z[:n, n:2 * n] = np.eye(n)
    Z[n:2 * n, :n] = -Minv @ K
    Z[n:2 * n, n:2 * n] = -Minv @ C
    Z[n:2 * n, -1] = Minv[:, 0]
    E = scipy.linalg.expm(Z * T)
    Ad, Bd = E[:2 * n, :2 * n], E[:2 * n, -1]
    x = np.zeros(2 * n)
    q = np.empty((len(u) + 1, n))
    q[0] = 0.0
    for k, uk in enumerate(u):
        x = Ad @ x + Bd * uk
        q[k + 1] = x[:n]
    return q


# --- the checks ----------------------------------------------------------------------------------------
def test_frequency_equation_with_clamped_hub_gives_the_cantilever_roots():
    w = exact_frequencies(NOMINAL, math.inf)
    beta_L = np.sqrt(w * math.sqrt(NOMINAL.rho / NOMINAL.EI)) * NOMINAL.Lb
    np.testing.assert_allclose(beta_L, CANTILEVER_BETA_L, atol=1e-4)
    for bL in beta_L:                                   # cos bL cosh bL = -1
        assert math.cos(bL) * math.cosh(bL) == pytest.approx(-1.0, abs=1e-9)


def test_finite_elements_converge_to_the_cantilever():
    """Each beam alone (hub clamped): the element model's frequencies approach the cantilever's."""
    exact = exact_frequencies(NOMINAL, math.inf)
    errors = []
    for ne in (4, 8, 16):
        M, K, _ = finite_elements(NOMINAL, ne)
        w = natural_frequencies(M[1:, 1:], K[1:, 1:])
        assert np.all(w >= exact * (1 - 1e-10))        # Rayleigh-Ritz: from above
        errors.append(np.max(w / exact - 1))
    assert errors[-1] < 1e-4                           # 4e-5 on the third mode at 16 elements
    assert errors[0] > 10 * errors[1] and errors[1] > 10 * errors[2]   # h^4: 16 per halving


def test_rigid_inertias_as_the_paper_gives_them():
    """J1 = 500 is not the beam's own rigid inertia (1986 kg m^2); J = 3972 happens to be twice it."""
    # rho (31^3 - 1^3) / 3 = 0.2 x 9930: a few roundings; J_h = (J + 2 J1) - 2 x 1986 at the scale of J + 2 J1
    assert_close(beam_rigid_inertia(NOMINAL), 1986.0, ulps=4)
    assert_close(NOMINAL.J, 2 * beam_rigid_inertia(NOMINAL), ulps=4)
    assert_close(equivalent_hub_inertia(NOMINAL), 2 * NOMINAL.J1, ulps=4, scale=NOMINAL.J + 2 * NOMINAL.J1)
    sc = Spacecraft(NOMINAL)
    assert sc.M0[0, 0] == NOMINAL.J + 2 * NOMINAL.J1     # eq. (2) uses the given values, nothing derived


@pytest.mark.parametrize('J1', [500.0, 2000.0])
def test_assumed_modes_converge_to_the_exact_hub_beam_frequencies(J1):
    """Hub free, beams clamped to it: eig(K, M(0)) of the assumed-mode model tends, from above and
    monotonically in N, to the exact roots of the frequency equation with J_h = J + 2 J1 - 2 * 1986."""
    sp = NOMINAL.with_(J1=J1)
    exact = exact_frequencies(sp, equivalent_hub_inertia(sp))
    prev = None
    for N, rel in ((3, 2e-2), (5, 5e-3), (10, 1e-3), (20, 1e-4)):     # error ~ N^-3
        sc = Spacecraft(sp.with_(num_modes=N))
        w = natural_frequencies(sc.M0, sc.K)
        np.testing.assert_allclose(w, exact, rtol=rel)
        assert np.all(w >= exact * (1 - 1e-10))
        if prev is not None:
            assert np.all(w <= prev * (1 + 1e-10))
        prev = w
    M, K, _ = finite_elements(sp, 16)
    np.testing.assert_allclose(natural_frequencies(M, K), exact, rtol=1e-4)


def test_deflection_shapes():
    """deflection_shape is phi_i(x): zero at the clamp, tip_shape at x = Lb, shape_at_Lb at x = Lb - r."""
    # phi_i(Lb) two ways: a = (i pi / Lb) Lb rounds 3 times, a^2 doubles that; no entry is near zero
    assert_close(deflection_shape(12, NOMINAL.Lb, NOMINAL.Lb), tip_shape(12), ulps=8, scale='each')
    np.testing.assert_array_equal(deflection_shape(12, 0.0, NOMINAL.Lb), np.zeros(12))
    sp = NOMINAL.with_(num_modes=3, r=2.5)
    x = sp.Lb - sp.r
    a = np.arange(1, 4) * math.pi * x / sp.Lb
    assert_close(shape_at_Lb(sp), 1 - np.cos(a) + 0.5 * (-1.0) ** np.arange(2, 5) * a ** 2, ulps=8, scale='each')


@pytest.fixture(scope='module')
def a1_torque():
    values = params.defaults()
    return values, simulate(values).u


def test_open_loop_response_to_a1_torque_matches_finite_elements(a1_torque):
    """A1's torque history applied open loop. The linear assumed-mode model (N = 5, the paper's) and the
    element model (16 elements) agree to 0.05 % of the peak over the whole 200 s, at the tip and at
    l = Lb (seen: 0.014 %, 0.020 %). The full nonlinear plant (eq. 2 at the nominal orbit, the project's
    integrator) has its peaks within 0.3 % (seen: +0.16 %) and its histories within 1.5 % of the peak
    (seen: 1.1 %, a slight phase drift from the psi_dot^2 and p'Mpp p terms the linear models lack). So
    neither the admissible functions nor the integrator account for the 5 % between the tip and the
    paper's peak."""
    values, u = a1_torque
    sp = spacecraft_params(values)
    T = 1.0 / values['rate_hz']
    M, K, evaluate = finite_elements(sp, 16)
    q_fe = zoh_response(M, K, (sp.CI / sp.EI) * K, u, T)
    fe = {'tip': evaluate(q_fe, sp.Lb), 'Lb': evaluate(q_fe, sp.Lb - sp.r)}

    sc = Spacecraft(sp)
    q_amm = zoh_response(sc.M0, sc.K, sc.C, u, T)
    plant = PlantModel(plant_config(values))
    p = [plant.X[1:sc.N + 1]]
    for uk in u:
        plant.update(plant.t_ns, uk)
        p.append(plant.X[1:sc.N + 1])
    p = np.array(p)
    at_Lb = deflection_shape(sc.N, sp.Lb - sp.r, sp.Lb)
    linear = {'tip': q_amm[:, 1:] @ sc.tip, 'Lb': q_amm[:, 1:] @ at_Lb}
    nonlinear = {'tip': p @ sc.tip, 'Lb': p @ at_Lb}
    for where in ('tip', 'Lb'):
        peak = np.max(np.abs(fe[where]))
        assert np.max(np.abs(linear[where] - fe[where])) < 5e-4 * peak, where
        assert np.max(np.abs(nonlinear[where] - fe[where])) < 1.5e-2 * peak, where
        assert np.max(np.abs(nonlinear[where])) == pytest.approx(peak, rel=3e-3), where
    assert np.max(np.abs(fe['tip'])) == pytest.approx(1.613, abs=1e-3)
    assert np.max(np.abs(fe['Lb'])) == pytest.approx(1.539, abs=1e-3)

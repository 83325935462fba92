"""The plant as the plant node owns it: spacecraft, integrator, actuator, torque delay, disturbance, state.

One period is the kernel ``period`` (compiled, model/jit.py): actuator limit, delay queue, the
integrator's advance and the validity check, in that order. ``PlantModel.update`` calls it for the plant
node and model/loop.py calls it for every run of a batch, so a ROS run and ``flexsat sim`` take the same
code.

``torque_delay`` D = (m + f) T (m whole periods, 0 <= f < 1, on the integer-ns grid): the torque
answering t_j takes effect at t_j + D. Period k then holds u_(k-m-1) over [t_k, t_k + f T) and u_(k-m)
over [t_k + f T, t_(k+1)), integrated as two exact sub-intervals (torque 0 before the first one takes
effect). The queue holds the commands not yet in force, oldest first (m + 1 of them with a fractional f,
m without).
"""
from __future__ import annotations

import itertools
import math

import numpy as np

from . import NonFiniteError, ValidityError
from .config import PlantConfig
from .integrate import (BAD_INPUT, MESSAGES, OK, DisturbanceNoise, PlantIntegrator, advance,
                        initial_state, work_size)
from .jit import kernel
from .spacecraft import Spacecraft

TIP = 4             # ``period`` outcome beyond integrate's: the tip left the model's validity


@kernel
def actuate(u, limit):
    """The torque the actuator applies for a commanded u (limit 0: none)."""
    if limit > 0.0 and abs(u) > limit:
        return math.copysign(limit, u)
    return u


@kernel
def tip_deflection(tip, X):
    out = 0.0
    for i in range(tip.shape[0]):
        out += tip[i] * X[1 + i]
    return out


@kernel
def period(WT, VT, substeps, split, Mpp, L, c, tip, tip_bound, act_limit, X, queue, u, w, buf, mid, out, info):
    """One period from X into out with the commanded u (queue updated only when OK): WT, VT, substeps of
    the whole period, or with ``split`` of its two parts [f T, (1 - f) T] (WT[1], WT[2]...). Returns OK or
    why not; info = [tip deflection, actuator torque of u, torque in force at the period's start].
    buf: integrate.work_size(N) entries of work space, mid: a state's."""
    ua = actuate(u, act_limit)
    Q = queue.shape[0]
    in_force = queue[0] if Q else ua
    second = queue[1] if Q > 1 else ua
    if split:
        status = advance(WT[1], VT[1], substeps[1], Mpp, L, c, X, in_force, w, buf, mid)
        if status == OK:
            status = advance(WT[2], VT[2], substeps[2], Mpp, L, c, mid, second, w, buf, out)
    else:
        status = advance(WT[0], VT[0], substeps[0], Mpp, L, c, X, in_force, w, buf, out)
    if status != OK:
        return status
    d = tip_deflection(tip, out)
    info[0], info[1], info[2] = d, ua, in_force
    if abs(d) > tip_bound:
        return TIP
    for i in range(Q - 1):
        queue[i] = queue[i + 1]
    if Q:
        queue[Q - 1] = ua
    return OK


def error(status: int, t_end_ns: int, tip: float, tip_bound: float, u: float = math.nan) -> ValueError:
    """The exception for a ``period`` outcome other than OK, ending at t_end_ns."""
    if status == TIP:
        return ValidityError(f'diverged: |tip deflection| {abs(tip):.4g} m > {tip_bound:g} m (validity bound) at '
                             f't = {t_end_ns * 1e-9:.3f} s')
    if status == BAD_INPUT:
        return NonFiniteError(f'non-finite input to the plant: u={u!r}')
    return NonFiniteError(MESSAGES[status])


class PlantModel:
    """An update that would make the state non-finite or leave the model's validity raises (NonFiniteError,
    ValidityError) and leaves the state as it was, so the caller may still apply another torque.
    ``u_in_force`` is the torque acting at the start of the period last stepped. Made, it has its kernels
    compiled or loaded (a first period from rest), so a node's first sample does not wait for them."""

    def __init__(self, cfg: PlantConfig):
        self.cfg = cfg
        self.sc = Spacecraft(cfg.spacecraft)
        self.N = self.sc.N
        self.T_ns = cfg.T_ns
        self.integrator = PlantIntegrator(self.sc, self.T_ns * 1e-9, cfg.tau_d)
        self.disturbance_enabled = cfg.disturbance_enabled
        self.actuator_torque_limit = cfg.actuator_torque_limit
        self.tip_bound = cfg.validity_tip_ratio * cfg.spacecraft.Lb
        self._binned: dict[tuple[int, int], PlantIntegrator] = {}
        self.delay_periods, self.delay_fraction_ns = divmod(int(round(cfg.torque_delay * 1e9)), self.T_ns)
        parts = [self.integrator]
        if self.delay_fraction_ns:
            parts += [PlantIntegrator(self.sc, h * 1e-9, cfg.tau_d)
                      for h in (self.delay_fraction_ns, self.T_ns - self.delay_fraction_ns)]
        # The period kernel's matrices: [whole period, first part, second part] (the parts: zeros if unused)
        self.WT = np.stack([p.WT for p in parts] + [np.zeros_like(parts[0].WT)] * (3 - len(parts)))
        self.VT = np.stack([p.VT for p in parts] + [np.zeros_like(parts[0].VT)] * (3 - len(parts)))
        self.substeps = np.array([p.substeps for p in parts] + [0] * (3 - len(parts)))
        self._buf, self._mid = np.empty(work_size(self.N)), np.empty(2 * self.N + 3)
        self._info = np.zeros(3)
        self.reset()
        self.update(0, 0.0)
        tip_deflection(self.sc.tip, self.X)
        self.reset()

    @property
    def torque_delay(self) -> float:
        return (self.delay_periods * self.T_ns + self.delay_fraction_ns) * 1e-9

    def reset(self) -> None:
        """At rest at t = 0, the disturbance noise from its seed again."""
        c = self.cfg
        self.X = initial_state(self.sc)
        self.k = 0
        self.u_in_force = 0.0
        self.queue = np.zeros(self.delay_periods + (self.delay_fraction_ns > 0))
        self.noise = DisturbanceNoise(c.disturbance_seed, c.disturbance_amplitude, c.tau_d, self.T_ns * 1e-9)

    @property
    def t_ns(self) -> int:
        return self.k * self.T_ns

    def measurement(self) -> tuple[float, float]:
        """(psi, psi_dot): all a bus measures."""
        return self.X.item(0), self.X.item(self.N + 1)

    def actuate(self, u: float) -> tuple[float, bool]:
        """The torque the actuator applies for a commanded u, and whether it saturated."""
        u_a = actuate(u, self.actuator_torque_limit)
        return u_a, abs(u_a) < abs(u)

    def update(self, t_ns: int, u: float) -> float:
        """Take u (through the actuator) as the answer to the current sample t_ns and advance one period,
        u held from t_ns (+ torque_delay); returns the actuator's torque for u."""
        self._check_time(t_ns)
        out, info = np.empty_like(self.X), self._info
        status = period(self.WT, self.VT, self.substeps, self.delay_fraction_ns > 0, *self.integrator.terms,
                        self.sc.tip, self.tip_bound, self.actuator_torque_limit, self.X, self.queue, u,
                        self._w(), self._buf, self._mid, out, info)
        if status != OK:
            raise error(status, t_ns + self.T_ns, info[0], self.tip_bound, u)
        self.X, self.u_in_force = out, info.item(2)
        self.k += 1
        return info.item(1)

    def binned(self, parts: int, n: int) -> PlantIntegrator:
        """The integrator over ``parts`` n-ths of a period (built once; the whole period's is the model's)."""
        if parts == n:
            return self.integrator
        if (parts, n) not in self._binned:
            self._binned[parts, n] = PlantIntegrator(
                self.sc, self.T_ns * 1e-9 * parts / n, self.cfg.tau_d,
                substeps=max(1, math.ceil(self.integrator.substeps * parts / n)))
        return self._binned[parts, n]

    def update_binned(self, t_ns: int, u_bins: list[float]) -> None:
        """Advance one period split into len(u_bins) equal sub-intervals, each with its own torque; each
        run of equal torques is integrated as one interval (a period without change as update() does)."""
        self._check_time(t_ns)
        n, w, X = len(u_bins), self._w(), self.X
        for u, run in itertools.groupby(u_bins):
            X = self.binned(len(list(run)), n).advance(X, actuate(u, self.actuator_torque_limit), w)
        d = tip_deflection(self.sc.tip, X)
        if abs(d) > self.tip_bound:
            raise error(TIP, t_ns + self.T_ns, d, self.tip_bound)
        self.X = X
        self.k += 1

    def _w(self) -> float:
        return self.noise.at(self.k) if self.disturbance_enabled else 0.0

    def _check_time(self, t_ns: int) -> None:
        if t_ns != self.t_ns:
            raise ValueError(f'plant is at t = {self.t_ns} ns, asked to update from {t_ns} ns')


def bin_arrivals(u_held: float, arrivals: list[tuple[float, float]], n_bins: int) -> list[float]:
    """Torques of n_bins equal sub-intervals of a period: each arrival (fraction of the period, u) takes
    effect from the first bin boundary after it; before the first one u_held is in force."""
    u_bins = [u_held] * n_bins
    for fraction, u in arrivals:
        first = max(math.ceil(fraction * n_bins), 0)
        u_bins[first:] = [u] * (n_bins - first)
    return u_bins


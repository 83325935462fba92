"""Typed configurations of the model, made from the parameter table's flat values at the edge.

The model objects take these dataclasses, never the flat dict; this module is the one place that maps
the table's names (flexsat_ros.params) onto the paper's symbols. No defaults here: they are the table's.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from .adaptive import Gains

if TYPE_CHECKING:
    from .spacecraft import SpacecraftParams


@dataclass(frozen=True)
class PlantConfig:
    spacecraft: SpacecraftParams
    rate_hz: float                  # sample and hold rate 1/T
    tau_d: float                    # disturbance filter time constant [s]
    disturbance_amplitude: float    # twice the stationary standard deviation of d [N m]
    disturbance_seed: int
    disturbance_enabled: bool
    actuator_torque_limit: float    # [N m], 0: none
    validity_tip_ratio: float       # the model is trusted while |tip deflection| <= this x Lb
    torque_delay: float             # [s] from a sample to its torque taking effect

    @property
    def T_ns(self) -> int:
        return period_ns(self.rate_hz)


@dataclass(frozen=True)
class LawConfig:
    gains: Gains
    ky_hat_initial: float           # [N m s]
    U_hat_initial: tuple            # [N m]


@dataclass(frozen=True)
class GeneratorConfig:
    zeta_c: float
    omega_c: float                  # [rad/s]
    target: float                   # psi* [rad]


@dataclass(frozen=True)
class LoopConfig:
    plant: PlantConfig
    law: LawConfig
    generator: GeneratorConfig
    duration: float                 # [s]

    @property
    def num_samples(self) -> int:
        return num_samples(self.plant.T_ns, self.duration)


def num_samples(T_ns: int, duration: float) -> int:
    """Controls computed in a run: t_k = k T for k < K, the run ends at t_K >= duration."""
    return int(-(-int(round(duration * 1e9)) // T_ns))


def period_ns(rate_hz: float) -> int:
    """The sample period in integer nanoseconds: the one time grid every part shares."""
    return int(round(1e9 / rate_hz))


def spacecraft_params(values: dict) -> SpacecraftParams:
    # Imported here: the law's and the generator's configs (the controller, the reference) need no plant
    # model, and the plant model's module brings scipy (a third of a node's start-up).
    from .spacecraft import SpacecraftParams, orbit_rate
    return SpacecraftParams(num_modes=int(values['num_modes']), J=values['hub_inertia'],
                            J1=values['appendage_inertia'], rho=values['mass_per_length'],
                            EI=values['bending_stiffness'], CI=values['damping_coefficient'],
                            Lb=values['appendage_length'], r=values['hub_radius'],
                            Omega=orbit_rate(values['orbit_altitude']))


def plant_config(values: dict) -> PlantConfig:
    return PlantConfig(spacecraft_params(values), values['rate_hz'], values['disturbance_time_constant'],
                       values['disturbance_amplitude'], values['disturbance_seed'],
                       values['disturbance_enabled'], values['actuator_torque_limit'],
                       values['validity_tip_ratio'], values['torque_delay'])


def gains(values: dict) -> Gains:
    return Gains(lam=values['lam'], gamma=values['gamma'], Gamma=tuple(values['Gamma']),
                 sigma=values['sigma'], rate_convention=values['rate_convention'],
                 torque_limit=values['torque_limit'], adaptation_enabled=values['adaptation_enabled'])


def law_config(values: dict) -> LawConfig:
    return LawConfig(gains(values), values['ky_hat_initial'], tuple(values['U_hat_initial']))


def generator_config(values: dict) -> GeneratorConfig:
    return GeneratorConfig(values['zeta_c'], values['omega_c'], values['target_pitch'])


def loop_config(values: dict) -> LoopConfig:
    return LoopConfig(plant_config(values), law_config(values), generator_config(values),
                      values['duration'])

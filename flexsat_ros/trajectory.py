"""A run as plain arrays on its sample grid: what the offline loop and a recorded bag both give."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .model.config import spacecraft_params
from .model.spacecraft import shape_at_Lb


@dataclass
class Trajectory:
    t: np.ndarray         # sample times [s] of the plant state, K + 1
    psi: np.ndarray       # pitch [rad], K + 1
    v: np.ndarray         # reference (v1, v2, v3), K + 1 rows
    tip: np.ndarray       # tip deflection [m], K + 1
    modes: np.ndarray     # p_i [m], K + 1 rows
    t_u: np.ndarray       # sample times of the controls [s], K
    u: np.ndarray         # torque [N m], K
    e: np.ndarray         # tracking error [rad/s], K
    ky_hat: np.ndarray    # K
    U_hat: np.ndarray     # K x 3
    delta_Lb: np.ndarray  # deflection at l = Lb (x = Lb - r) [m], K + 1: the paper's reading of eq. (1)


def deflection_at_Lb(modes: np.ndarray, values: dict) -> np.ndarray:
    """delta(l = Lb) on each row of p, for the beam of the run's parameters. Summed mode by mode in order,
    so the value does not depend on the array's memory layout (a campaign row equals its rerun bit for bit)."""
    shape = shape_at_Lb(spacecraft_params(values))
    out = modes[:, 0] * shape[0]
    for i in range(1, len(shape)):
        out = out + modes[:, i] * shape[i]
    return out

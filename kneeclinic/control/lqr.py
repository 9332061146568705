"""Preview LQR on the lifted model: the paper's named alternative to KMPC, without a solver.

Finite-horizon LQ tracking with the reference and EMG previews, applied in receding
horizon: the same cost as the KMPC (``mpc.TrackingCost``) minimised without the
|u| <= 1 constraint, whose optimum is U = -H^-1 f. Its first element is a fixed linear
law in the lifted state, the reference preview, the EMG preview and the last duty,

    u = kz . z0 + kr . R + kw . vec(W) + ku u_prev,

precomputed once, so a tick costs a few dot products; the duty is then clipped to
[-1, 1]. Over a long horizon the state gain tends to the infinite-horizon Riccati gain
(tested). Tracking through a steady-state target (z*, u*) instead was tried first and
fails on trained models: their A has an eigenvalue within 0.002 of 1 (the actuator holds
pressure, an integrator), so (A - I) is nearly singular and u* is meaningless.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from kneeclinic.control.condensed import LiftedLinearModel
from kneeclinic.control.mpc import MpcWeights, TrackingCost

Array = NDArray[np.float64]


class PreviewLqr:
    """Receding-horizon LQ tracking: the unconstrained optimum's first duty, clipped."""

    def __init__(self, model: LiftedLinearModel, weights: MpcWeights) -> None:
        if weights.r <= 0 and weights.rate <= 0:
            raise ValueError("the preview LQR needs r > 0 or rate > 0 to be well posed")
        self.model = model
        self.weights = weights
        cost = TrackingCost.build(model, weights)
        first_row = -np.linalg.solve(cost.H, np.eye(weights.horizon)[:, 0])  # -(H^-1)[0, :], H symmetric
        self.kz = first_row @ cost.Fz
        self.kw = first_row @ cost.Fw
        self.kr = first_row @ cost.Fr
        self.ku = float(first_row @ cost.Fu)

    @property
    def horizon(self) -> int:
        return self.weights.horizon

    def unclipped_duty(self, z0: Array, reference: Array, disturbances: Array, previous_duty: float) -> float:
        return float(self.kz @ z0 + self.kw @ np.ravel(disturbances) + self.kr @ reference + self.ku * previous_duty)

    def duty(self, z0: Array, reference: Array, disturbances: Array, previous_duty: float) -> float:
        return float(np.clip(self.unclipped_duty(z0, reference, disturbances, previous_duty), -1.0, 1.0))

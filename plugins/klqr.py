"""Koopman LQR: the paper's named alternative to KMPC, on the same personalized model.

u = u* - K (z - z*), where K solves the Riccati equation of the lifted model and
(z*, u*) holds the angle at the next reference sample under the current (delayed)
EMG input; see ``kneeclinic/control/lqr.py``. Unconstrained, then clipped to [-1, 1].
"""

from __future__ import annotations

from typing import Any

import numpy as np

from kneeclinic import hookimpl
from kneeclinic.api import Controller, ControllerContext, Observation, Options, PluginError
from kneeclinic.control.condensed import LiftedLinearModel
from kneeclinic.control.history import ControllerHistory
from kneeclinic.control.lqr import LiftedLqr, LqrWeights
from kneeclinic.koopman.dataset import ANGLE_SCALE_DEG


class KoopmanLqrController(Controller):
    """Tracking LQR on the lifted state."""

    def __init__(self, model: Any, weights: LqrWeights) -> None:
        self.lqr = LiftedLqr(LiftedLinearModel.of(model), weights)
        self.history = ControllerHistory(model)

    def reset(self) -> None:
        self.history.reset()

    def compute(self, observation: Observation) -> float:
        self.history.update(observation.angle_deg, observation.previous_duty, observation.emg)
        z = self.history.lifted_state()
        disturbance = self.history.emg_preview(1)[0]
        return self.lqr.duty(z, float(observation.reference_deg[1]) / ANGLE_SCALE_DEG, disturbance)

    def describe(self) -> dict[str, Any]:
        w = self.lqr.weights
        return {"q": w.q, "r": w.r, "regularisation": w.regularisation, "gain_norm": float(np.linalg.norm(self.lqr.K))}


def make_klqr(options: Options, context: ControllerContext) -> KoopmanLqrController:
    """Tracking LQR on the participant's Koopman model."""
    weights = LqrWeights(q=options.float("q", 1.0), r=options.float("r", 0.25),
                         regularisation=options.float("regularisation", 1e-6))
    model = context.require_model("klqr")
    try:
        return KoopmanLqrController(model, weights)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise PluginError(f"klqr: cannot design the LQR for this model: {exc}") from None


@hookimpl
def register_controllers(register):  # type: ignore[no-untyped-def]
    register("klqr", make_klqr, "Tracking LQR on the participant's Koopman model (--model FILE)")

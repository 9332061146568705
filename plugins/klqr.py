"""Koopman preview LQR: the paper's named alternative to KMPC, on the same personalized model.

The KMPC's tracking cost minimised without the duty bound, in receding horizon: a fixed
linear law in the lifted state, the reference and EMG previews and the last duty,
clipped to [-1, 1] (``kneeclinic/control/lqr.py``). No solver, a few microseconds a
tick. Weights default to the KMPC's measured ``default`` preset; all are options.
"""

from __future__ import annotations

from typing import Any

from kneeclinic import hookimpl
from kneeclinic.api import Controller, ControllerContext, Observation, Options, PluginError
from kneeclinic.control.condensed import LiftedLinearModel
from kneeclinic.control.history import ControllerHistory
from kneeclinic.control.lqr import PreviewLqr
from kneeclinic.control.mpc import MpcWeights
from kneeclinic.control.options import tracking_weights
from kneeclinic.koopman.dataset import ANGLE_SCALE_DEG

DEFAULTS: dict[str, float] = {"horizon": 50, "q": 1.0, "r": 0.01, "rate": 0.0, "terminal_weight": 1.0}


class KoopmanLqrController(Controller):
    """Receding-horizon LQ tracking on the lifted state."""

    def __init__(self, model: Any, weights: MpcWeights) -> None:
        self.lqr = PreviewLqr(LiftedLinearModel.of(model), weights)
        self.history = ControllerHistory(model)

    def reset(self) -> None:
        self.history.reset()

    def compute(self, observation: Observation) -> float:
        N = self.lqr.horizon
        self.history.update(observation.angle_deg, observation.previous_duty, observation.emg)
        reference = observation.reference_deg[1 : N + 1] / ANGLE_SCALE_DEG
        return self.lqr.duty(self.history.lifted_state(), reference, self.history.emg_preview(N), observation.previous_duty)

    def describe(self) -> dict[str, Any]:
        w = self.lqr.weights
        return {"horizon": w.horizon, "q": w.q, "r": w.r, "rate": w.rate, "terminal_weight": w.terminal_weight}


def make_klqr(options: Options, context: ControllerContext) -> KoopmanLqrController:
    """Preview LQR on the participant's Koopman model."""
    weights = tracking_weights(options, context, "klqr", DEFAULTS)
    model = context.require_model("klqr")
    try:
        return KoopmanLqrController(model, weights)
    except ValueError as exc:
        raise PluginError(f"klqr: {exc}") from None


@hookimpl
def register_controllers(register):  # type: ignore[no-untyped-def]
    register("klqr", make_klqr, "Preview LQR on the participant's Koopman model (--model FILE)")

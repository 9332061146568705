"""Open-loop N_b-step prediction errors and example trajectories, for any lifted linear model.

A model predicts each window from its first encoder input alone, with the measured
inputs over the window (duty, delayed EMG), and never sees a measured angle again:
the error at step k is how far the angle k ticks ahead is off. This is the paper's
Fig. 4 (error against prediction step) and what ``val_rmse_deg_by_step`` holds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from kneeclinic.koopman.dataset import Windows
from kneeclinic.koopman.inference import linear_model_angles_deg


class LiftedLinearModel(Protocol):
    A: NDArray[np.float64]
    B: NDArray[np.float64]

    def lift_batch(self, states: NDArray[np.float64]) -> NDArray[np.float64]: ...


def predicted_angles_deg(model: LiftedLinearModel, windows: Windows) -> NDArray[np.float64]:
    """Predicted angles (M, N_b) in degrees for steps 1..N_b of every window."""
    return linear_model_angles_deg(model.lift_batch, model.A, model.B, windows.features[:, 0], windows.inputs)


def rmse_by_step(model: LiftedLinearModel, windows: Windows) -> NDArray[np.float64]:
    """RMSE in degrees at each prediction step 1..N_b over all windows; NaN when there are none."""
    if windows.count == 0:
        return np.full(windows.inputs.shape[1], np.nan)
    error = predicted_angles_deg(model, windows) - windows.angles_deg[:, 1:]
    return np.sqrt(np.mean(error**2, axis=0))


@dataclass(frozen=True)
class ExampleTrajectory:
    """One window: measured and predicted angle over the horizon (the paper's Fig. 5)."""

    session: int
    start_tick: int
    measured_deg: NDArray[np.float64]
    """Angles at steps 0..N_b (step 0 is what the model lifted)."""
    predicted_deg: NDArray[np.float64]
    """Predictions for steps 1..N_b."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "session": self.session,
            "start_tick": self.start_tick,
            "measured_deg": [float(v) for v in self.measured_deg],
            "predicted_deg": [float(v) for v in self.predicted_deg],
        }


def example_trajectories(model: LiftedLinearModel, windows: Windows, *, count: int = 4, seed: int = 0) -> list[ExampleTrajectory]:
    """``count`` windows drawn evenly through the set (seeded jitter), measured vs predicted."""
    if windows.count == 0:
        return []
    rng = np.random.default_rng(seed)
    edges = np.linspace(0, windows.count, count + 1).astype(int)
    picks = [int(rng.integers(lo, max(hi, lo + 1))) for lo, hi in zip(edges[:-1], edges[1:]) if lo < windows.count]
    chosen = windows.subset(np.isin(np.arange(windows.count), picks))
    predicted = predicted_angles_deg(model, chosen)
    return [
        ExampleTrajectory(int(chosen.session[i]), int(chosen.start[i]), chosen.angles_deg[i], predicted[i])
        for i in range(chosen.count)
    ]


__all__ = ["ExampleTrajectory", "LiftedLinearModel", "example_trajectories", "predicted_angles_deg", "rmse_by_step"]

"""The EDMD-with-control baseline: a fixed dictionary and one least-squares fit (numpy).

The dictionary lifts the same encoder input s the deep model sees:

    psi(s) = [x, the rest of s, (x - c)^2, (x - c)^3, Gaussian bumps of x at n_rbf centres]

with x the scaled angle (first entry, so C = [1 0 ... 0] as for the deep model) and c
the training mean. A and B come from ridge-regularised least squares on one-step pairs,
psi(s_{k+1}) ~ A psi(s_k) + B u_k, over the training sessions (Korda and Mezic 2018).
Fitting takes milliseconds, which also makes it the tool for choosing a personal EMG
delay (:func:`kneeclinic.koopman.pipeline.choose_delay`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class EdmdcModel:
    """A fitted EDMDc model; ``lift_batch``, ``A``, ``B`` as for the deep model."""

    centre: float
    rbf_centres: NDArray[np.float64]
    rbf_width: float
    A: NDArray[np.float64]
    B: NDArray[np.float64]

    def lift_batch(self, states: NDArray[np.float64]) -> NDArray[np.float64]:
        """psi(s) for encoder inputs (..., n_enc) -> (..., d)."""
        s = np.asarray(states, dtype=np.float64)
        x = s[..., :1]
        dx = x - self.centre
        bumps = np.exp(-(((x - self.rbf_centres) / self.rbf_width) ** 2))
        return np.concatenate([s, dx**2, dx**3, bumps], axis=-1)

    @property
    def lifted_dim(self) -> int:
        return int(self.A.shape[0])


def fit_edmdc(
    states: NDArray[np.float64],
    inputs: NDArray[np.float64],
    next_states: NDArray[np.float64],
    *,
    n_rbf: int = 20,
    ridge: float = 1e-6,
) -> EdmdcModel:
    """Least squares [A B] = argmin ||Psi' - A Psi - B U||^2 + ridge ||[A B]||^2 (scaled to the data)."""
    if states.shape[0] < 2:
        raise ValueError("EDMDc needs at least two transitions")
    x = states[:, 0]
    lo, hi = float(np.min(x)), float(np.max(x))
    span = max(hi - lo, 1e-6)
    centres = np.linspace(lo, hi, n_rbf)
    width = 1.5 * span / max(n_rbf - 1, 1)
    probe = EdmdcModel(float(np.mean(x)), centres, width, np.zeros((1, 1)), np.zeros((1, 1)))
    psi = probe.lift_batch(states)
    psi_next = probe.lift_batch(next_states)
    regressors = np.concatenate([psi, inputs], axis=1)
    gram = regressors.T @ regressors
    gram += ridge * np.trace(gram) / gram.shape[0] * np.eye(gram.shape[0])
    solution = np.linalg.solve(gram, regressors.T @ psi_next)  # (d + m, d)
    d = psi.shape[1]
    a = solution[:d].T.copy()
    b = solution[d:].T.copy()
    return EdmdcModel(probe.centre, centres, width, a, b)


__all__ = ["EdmdcModel", "fit_edmdc"]

"""LQR on the lifted model, with reference tracking through a steady-state target.

The paper names LQR as the alternative to KMPC. Here:
- the gain K comes from the discrete algebraic Riccati equation for the lifted model,
  with state weight q C'C (plus a small regularisation, since only the angle is
  penalised) and input weight r;
- to track a reference r with the EMG disturbance w held, the target (z*, u*) solves
  (A - I) z* + B1 u* + B2 w = 0 and C z* = r (least squares where singular), which is
  linear in (w, r) and so precomputed;
- u = u* - K (z - z*), clipped to [-1, 1].
Cheap at run time: two small matrix-vector products.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from kneeclinic.control.condensed import LiftedLinearModel

Array = NDArray[np.float64]


@dataclass(frozen=True)
class LqrWeights:
    q: float = 1.0
    r: float = 0.25
    regularisation: float = 1e-6


class LiftedLqr:
    """Tracking LQR on a lifted linear model."""

    def __init__(self, model: LiftedLinearModel, weights: LqrWeights = LqrWeights()) -> None:
        if not (weights.q > 0 and weights.r > 0 and weights.regularisation >= 0):
            raise ValueError("LQR weights must satisfy q > 0, r > 0, regularisation >= 0")
        self.model = model
        self.weights = weights
        A, B1, C = model.A, model.B1, model.C
        d = model.state_dim
        Q = weights.q * np.outer(C, C) + weights.regularisation * np.eye(d)
        B = B1[:, None]
        P = scipy.linalg.solve_discrete_are(A, B, Q, np.array([[weights.r]]))
        self.P = P
        self.K = np.linalg.solve(weights.r + B.T @ P @ B, B.T @ P @ A).ravel()
        # Steady-state target: M [z*; u*] = [-B2 w; r], M = [[A - I, B1], [C, 0]].
        M = np.zeros((d + 1, d + 1))
        M[:d, :d] = A - np.eye(d)
        M[:d, d] = B1
        M[d, :d] = C
        Minv = np.linalg.pinv(M)
        self._target_from_w = Minv[:, :d] @ (-model.B2)  # (d+1, m)
        self._target_from_r = Minv[:, d]  # (d+1,)

    def target(self, reference: float, disturbance: Array) -> tuple[Array, float]:
        """The lifted state and duty that hold the output at ``reference`` under ``disturbance``."""
        target = self._target_from_w @ disturbance + self._target_from_r * reference
        return target[:-1], float(target[-1])

    def duty(self, z: Array, reference: float, disturbance: Array) -> float:
        z_target, u_target = self.target(reference, disturbance)
        return float(np.clip(u_target - self.K @ (z - z_target), -1.0, 1.0))

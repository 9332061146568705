"""Condensing a lifted linear model over a horizon: outputs as an affine map of future duties.

For z_{t+1} = A z_t + B1 u_t + B2 w_t and y_t = C z_t, the outputs y_1..y_N are

    Y = Sx z_0 + Su U + Sw W,

with U = (u_0 .. u_{N-1}) the future duties and W = (w_0 .. w_{N-1}) the known EMG
preview stacked row by row. These matrices depend only on the model and the horizon,
so they are built once per model; each tick then only forms the QP's linear term.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


class ModelShapeError(ValueError):
    """The model's matrices do not fit together; the message names which."""


@dataclass(frozen=True)
class LiftedLinearModel:
    """z_{t+1} = A z_t + B1 u_t + B2 w_t, y_t = C z_t (u: duty, w: measured disturbances such as EMG)."""

    A: Array
    B1: Array
    B2: Array
    C: Array

    def __post_init__(self) -> None:
        d = self.A.shape[0]
        if self.A.shape != (d, d):
            raise ModelShapeError(f"A must be square, got {self.A.shape}")
        if self.B1.shape != (d,):
            raise ModelShapeError(f"B1 must have shape ({d},), got {self.B1.shape}")
        if self.B2.ndim != 2 or self.B2.shape[0] != d:
            raise ModelShapeError(f"B2 must have shape ({d}, m), got {self.B2.shape}")
        if self.C.shape != (d,):
            raise ModelShapeError(f"C must have shape ({d},), got {self.C.shape}")
        for name in ("A", "B1", "B2", "C"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ModelShapeError(f"{name} holds non-finite values")

    @classmethod
    def of(cls, model: Any) -> LiftedLinearModel:
        """The (A, B1, B2, C) of a trained Koopman model (``kneeclinic.koopman.inference.KoopmanModel``)."""
        return cls(A=model.A, B1=model.B1, B2=model.B2, C=model.C)

    @property
    def state_dim(self) -> int:
        return self.A.shape[0]

    @property
    def disturbance_dim(self) -> int:
        return self.B2.shape[1]

    def rollout(self, z0: Array, duties: Array, disturbances: Array) -> Array:
        """The outputs y_1..y_N by stepping the model (the reference that condensing must match)."""
        z = np.array(z0, dtype=float)
        outputs = np.empty(len(duties))
        for t, (u, w) in enumerate(zip(duties, disturbances)):
            z = self.A @ z + self.B1 * u + self.B2 @ w
            outputs[t] = self.C @ z
        return outputs


@dataclass(frozen=True)
class Condensed:
    """Y = Sx z0 + Su U + Sw vec(W), plus the final lifted state z_N = Tx z0 + Tu U + Tw vec(W)."""

    Sx: Array  # (N, d)
    Su: Array  # (N, N), lower triangular
    Sw: Array  # (N, N*m)
    Tx: Array  # (d, d)
    Tu: Array  # (d, N)
    Tw: Array  # (d, N*m)

    @property
    def horizon(self) -> int:
        return self.Su.shape[0]

    def predict(self, z0: Array, duties: Array, disturbances: Array) -> Array:
        return self.Sx @ z0 + self.Su @ duties + self.Sw @ np.ravel(disturbances)


def condense(model: LiftedLinearModel, horizon: int) -> Condensed:
    """Build the prediction matrices for ``horizon`` steps (O(N d^2), once per model)."""
    if horizon < 1:
        raise ValueError(f"horizon must be at least 1, got {horizon}")
    A, B1, B2, C = model.A, model.B1, model.B2, model.C
    d, m = model.state_dim, model.disturbance_dim
    N = horizon
    # powers[k] = A^k, k = 0..N
    powers = [np.eye(d)]
    for _ in range(N):
        powers.append(A @ powers[-1])
    CA = np.array([C @ P for P in powers])  # CA[k] = C A^k, shape (N+1, d)
    CAB1 = CA[:N] @ B1  # C A^k B1, k = 0..N-1
    CAB2 = CA[:N] @ B2  # (N, m)
    Sx = CA[1 : N + 1].copy()
    Su = np.zeros((N, N))
    Sw = np.zeros((N, N * m))
    for i in range(N):  # output y_{i+1}
        for j in range(i + 1):  # input at time j acts through A^{i-j}
            Su[i, j] = CAB1[i - j]
            Sw[i, j * m : (j + 1) * m] = CAB2[i - j]
    Tx = powers[N]
    Tu = np.column_stack([powers[N - 1 - j] @ B1 for j in range(N)])
    Tw = np.hstack([powers[N - 1 - j] @ B2 for j in range(N)])
    return Condensed(Sx=Sx, Su=Su, Sw=Sw, Tx=Tx, Tu=Tu, Tw=Tw)

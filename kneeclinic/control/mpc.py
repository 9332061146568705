"""Koopman MPC, condensed: a small QP in the N future duties, solved every tick.

    minimise  sum_t q_t (y_t - r_t)^2 + r u_{t-1}^2 + rho (u_{t-1} - u_{t-2})^2,  t = 1..N
    subject to  -1 <= u <= 1,  and optionally |u_t - u_{t-1}| <= du_max

over the lifted model's predictions Y = Sx z0 + Su U + Sw W (see condensed.py), with
q_t = q except the last step, q_N = q * terminal_weight. The Hessian and the
constraint matrix depend only on the model, horizon and weights: built once. Each
tick forms only the linear term from the lifted state, the reference preview and the
known EMG preview (a measured disturbance), and warm-starts the solver.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from kneeclinic.control.condensed import Condensed, LiftedLinearModel, condense
from kneeclinic.control.qp import BoxQpSolver, QpResult, make_solver

Array = NDArray[np.float64]


@dataclass(frozen=True)
class MpcWeights:
    """The cost's weights; the paper's are horizon 10, q = 1, r = 0.25, nothing else."""

    horizon: int = 10
    q: float = 1.0
    r: float = 0.25
    rate: float = 0.0
    terminal_weight: float = 1.0
    du_max: float | None = None

    def validate(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon must be at least 1, got {self.horizon}")
        if not (self.q > 0 and self.r >= 0 and self.rate >= 0 and self.terminal_weight >= 0):
            raise ValueError("weights must satisfy q > 0, r >= 0, rate >= 0, terminal_weight >= 0")
        if self.du_max is not None and not self.du_max > 0:
            raise ValueError(f"du_max must be positive, got {self.du_max}")


@dataclass(frozen=True)
class MpcSolution:
    duty: float
    duties: Array
    predicted_outputs: Array
    qp: QpResult


class CondensedMpc:
    """The KMPC's numerical core, independent of how the lifted state is obtained."""

    def __init__(self, model: LiftedLinearModel, weights: MpcWeights, *, solver: str = "osqp") -> None:
        weights.validate()
        self.model = model
        self.weights = weights
        N = weights.horizon
        self.condensed: Condensed = condense(model, N)
        Su = self.condensed.Su
        output_weights = np.full(N, weights.q)
        output_weights[-1] *= weights.terminal_weight
        self._Wy = output_weights
        # Differences: (D U)_t = u_t - u_{t-1} for t >= 1 and u_0 for t = 0 (u_{-1} enters the linear term).
        D = np.eye(N) - np.eye(N, k=-1)
        self._D = D
        H = 2.0 * (Su.T @ (output_weights[:, None] * Su) + weights.r * np.eye(N) + weights.rate * D.T @ D)
        self.H = 0.5 * (H + H.T)
        # Linear term f = Fz z0 + Fw vec(W) + Fr R + Fu u_prev, each factor fixed.
        SuW = Su.T * output_weights  # (N, N)
        self._Fz = 2.0 * SuW @ self.condensed.Sx
        self._Fw = 2.0 * SuW @ self.condensed.Sw
        self._Fr = -2.0 * SuW
        self._Fu = -2.0 * weights.rate * D.T[:, 0]
        self._G = D if weights.du_max is not None else None
        self.solver_name = solver
        self.solver: BoxQpSolver = make_solver(solver, self.H, self._G)
        self._lb = -np.ones(N)
        self._ub = np.ones(N)

    @property
    def horizon(self) -> int:
        return self.weights.horizon

    def linear_term(self, z0: Array, reference: Array, disturbances: Array, previous_duty: float) -> Array:
        """The QP's f for this tick (reference and disturbances in model units, N rows each)."""
        return self._Fz @ z0 + self._Fw @ np.ravel(disturbances) + self._Fr @ reference + self._Fu * previous_duty

    def cost(self, duties: Array, z0: Array, reference: Array, disturbances: Array, previous_duty: float) -> float:
        """The MPC objective for given duties (for tests and diagnostics)."""
        y = self.condensed.predict(z0, duties, disturbances)
        du = self._D @ duties
        du[0] -= previous_duty
        w = self.weights
        return float(np.sum(self._Wy * (y - reference) ** 2) + w.r * duties @ duties + w.rate * du @ du)

    def solve(self, z0: Array, reference: Array, disturbances: Array, previous_duty: float) -> MpcSolution:
        f = self.linear_term(z0, reference, disturbances, previous_duty)
        gl = gu = None
        if self._G is not None:
            assert self.weights.du_max is not None
            du = self.weights.du_max
            gl = np.full(self.horizon, -du)
            gu = np.full(self.horizon, du)
            gl[0] += previous_duty  # row 0 of D U is u_0 alone: bound it around u_{-1}
            gu[0] += previous_duty
        qp = self.solver.solve(f, self._lb, self._ub, gl, gu)
        duties = np.clip(qp.x, -1.0, 1.0)
        return MpcSolution(
            duty=float(duties[0]),
            duties=duties,
            predicted_outputs=self.condensed.predict(z0, duties, disturbances),
            qp=qp,
        )

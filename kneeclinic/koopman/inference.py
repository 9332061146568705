"""The Koopman model at run time, in numpy only (no torch): lift, A, B1, B2, C.

A KMPC (or anything in the control loop) uses a :class:`KoopmanModel`::

    s = model.encoder_input(angles_deg=[now, previous, ...], duties=[previous, ...])
    z = model.lift(s)                       # (d,), z[0] = angle / 20
    z_next = model.A @ z + model.B1 * duty + model.B2 @ emg_delayed
    angle_deg = ANGLE_SCALE_DEG * (model.C @ z_next)

The encoder's input preprocessing (angle differences, standardisation) is folded into
its first layer when the model is built, so one lift is a few small matrix-vector
products: microseconds (``benchmarks/koopman_report.py`` reports it). The stored
weights themselves stay exactly as trained, so a file round trip is bit for bit.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kneeclinic.koopman.dataset import ANGLE_SCALE_DEG, FeatureSpec

_ACT = {
    "tanh": np.tanh,
    "relu": lambda v: np.maximum(v, 0.0),
    "elu": lambda v: np.where(v > 0, v, np.expm1(np.minimum(v, 0.0))),
}


@dataclass(frozen=True, eq=False)
class KoopmanModel:
    """A trained lifted linear model: z = phi(s), z_{k+1} = A z_k + B u_k, x_k = C z_k.

    ``layers``: the encoder's (weight, bias) pairs as trained (float32); ``transform``,
    ``input_mean``, ``input_std``: the preprocessing p = (T s - mean) / std; ``A`` (d, d)
    and ``B`` (d, m) in external units: u = [duty, emg_extensor, emg_flexor] (EMG delayed
    by ``spec.delta`` ticks) or [duty]. ``info``: configuration, provenance, metrics.
    """

    spec: FeatureSpec
    activation: str
    layers: tuple[tuple[NDArray[np.float32], NDArray[np.float32]], ...]
    transform: NDArray[np.float64]
    input_mean: NDArray[np.float64]
    input_std: NDArray[np.float64]
    A: NDArray[np.float64]
    B: NDArray[np.float64]
    info: dict[str, Any] = field(default_factory=dict)
    _fast: tuple[tuple[NDArray[np.float64], NDArray[np.float64]], ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.activation not in _ACT:
            raise ValueError(f"unknown activation {self.activation!r}")
        d = self.A.shape[0]
        if self.A.shape != (d, d) or self.B.shape != (d, self.spec.n_inputs):
            raise ValueError(f"A {self.A.shape} and B {self.B.shape} do not fit d = {d}, m = {self.spec.n_inputs}")
        n = self.spec.n_encoder_inputs
        if self.transform.shape != (n, n) or self.input_mean.shape != (n,) or self.input_std.shape != (n,):
            raise ValueError(f"the preprocessing does not fit {n} encoder inputs")
        width = n
        for w, b in self.layers:
            if w.ndim != 2 or w.shape[1] != width or b.shape != (w.shape[0],):
                raise ValueError(f"encoder layer of shape {w.shape} / {b.shape} does not follow width {width}")
            width = w.shape[0]
        if width != d - 1:
            raise ValueError(f"the encoder outputs {width} coordinates, the lifted state needs d - 1 = {d - 1}")
        # Fold p = (T s - mean) / std into the first layer: W1 p + b1 = (W1 / std) T s + b1 - W1 mean / std.
        w1, b1 = (np.asarray(a, dtype=np.float64) for a in self.layers[0])
        scaled = w1 / self.input_std[None, :]
        first = (np.ascontiguousarray(scaled @ self.transform), b1 - scaled @ self.input_mean)
        rest = tuple((np.ascontiguousarray(np.asarray(w, np.float64)), np.asarray(b, np.float64)) for w, b in self.layers[1:])
        object.__setattr__(self, "_fast", (first, *rest))

    # ------------------------------------------------------------ structure

    @property
    def lifted_dim(self) -> int:
        return int(self.A.shape[0])

    @property
    def n_inputs(self) -> int:
        return int(self.B.shape[1])

    @property
    def emg(self) -> bool:
        return self.spec.emg

    @property
    def delta(self) -> int:
        """EMG delay in ticks: the model's EMG input at tick k is the feature measured at k - delta."""
        return self.spec.delta

    @property
    def B1(self) -> NDArray[np.float64]:
        """The duty column of B, shape (d,)."""
        return self.B[:, 0]

    @property
    def B2(self) -> NDArray[np.float64]:
        """The EMG columns of B, shape (d, 2); (d, 0) for a model without EMG."""
        return self.B[:, 1:]

    @property
    def C(self) -> NDArray[np.float64]:
        """[1 0 ... 0]: the scaled angle is the lifted state's first coordinate."""
        c = np.zeros(self.lifted_dim)
        c[0] = 1.0
        return c

    # ------------------------------------------------------------- lifting

    def encoder_input(self, angles_deg: ArrayLike, duties: ArrayLike = ()) -> NDArray[np.float64]:
        """The encoder input s from recent measurements, most recent first.

        ``angles_deg``: at least ``spec.angle_history`` angles (now, one tick ago, ...);
        ``duties``: at least ``spec.duty_history`` applied duties (one tick ago, two, ...).
        """
        a = np.asarray(angles_deg, dtype=np.float64).reshape(-1)
        u = np.asarray(duties, dtype=np.float64).reshape(-1)
        h, hd = self.spec.angle_history, self.spec.duty_history
        if a.size < h or u.size < hd:
            raise ValueError(f"the encoder needs {h} angles and {hd} past duties, got {a.size} and {u.size}")
        return np.concatenate([a[:h] / ANGLE_SCALE_DEG, u[:hd]])

    def lift(self, state: NDArray[np.float64]) -> NDArray[np.float64]:
        """phi(s) for one encoder input s (n_enc,) -> z (d,). The control loop's fast path."""
        (w, b), *rest = self._fast
        h = w @ state
        h += b
        act = _ACT[self.activation]
        for w, b in rest:
            h = act(h)
            h = w @ h
            h += b
        z = np.empty(h.shape[0] + 1)
        z[0] = state[0]
        z[1:] = h
        return z

    def lift_batch(self, states: NDArray[np.float64]) -> NDArray[np.float64]:
        """phi for a stack of encoder inputs (..., n_enc) -> (..., d)."""
        s = np.asarray(states, dtype=np.float64)
        (w, b), *rest = self._fast
        h = s @ w.T + b
        act = _ACT[self.activation]
        for w, b in rest:
            h = act(h) @ w.T + b
        return np.concatenate([s[..., :1], h], axis=-1)

    # ----------------------------------------------------------- predicting

    def rollout(self, z0: NDArray[np.float64], inputs: NDArray[np.float64]) -> NDArray[np.float64]:
        """Lifted states z_1..z_N from z0 (..., d) and inputs (..., N, m) -> (..., N, d)."""
        z = np.asarray(z0, dtype=np.float64)
        u = np.asarray(inputs, dtype=np.float64)
        out = np.empty(u.shape[:-1] + (self.lifted_dim,))
        for k in range(u.shape[-2]):
            z = z @ self.A.T + u[..., k, :] @ self.B.T
            out[..., k, :] = z
        return out

    def predict_angles_deg(self, state: NDArray[np.float64], inputs: NDArray[np.float64]) -> NDArray[np.float64]:
        """Open-loop angle prediction in degrees for the N steps the inputs (..., N, m) cover."""
        return self.rollout(self.lift_batch(state), inputs)[..., 0] * ANGLE_SCALE_DEG

    def describe(self) -> dict[str, Any]:
        """What a session file records about the model it ran with."""
        return {
            "identity": str(self.info.get("identity", "")),
            "participant": str(self.info.get("participant", "")),
            "preset": str(self.info.get("preset", "")),
            "emg": self.emg,
            "delta": self.delta,
            "lifted_dim": self.lifted_dim,
        }


def linear_model_angles_deg(
    lift_batch: Any, a: NDArray[np.float64], b: NDArray[np.float64], features: NDArray[np.float64], inputs: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Open-loop angle predictions (M, N) in degrees of any lifted linear model with C = e_1."""
    z = lift_batch(features)
    out = np.empty(inputs.shape[:-1])
    for k in range(inputs.shape[-2]):
        z = z @ a.T + inputs[..., k, :] @ b.T
        out[..., k] = z[..., 0]
    return out * ANGLE_SCALE_DEG


def stack_layers(pairs: Sequence[tuple[ArrayLike, ArrayLike]]) -> tuple[tuple[NDArray[np.float32], NDArray[np.float32]], ...]:
    return tuple((np.asarray(w, dtype=np.float32), np.asarray(b, dtype=np.float32)) for w, b in pairs)


__all__ = ["KoopmanModel", "linear_model_angles_deg", "stack_layers"]

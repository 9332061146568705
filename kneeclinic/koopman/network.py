"""The Deep Koopman network in torch: MLP encoder, linear A and B, C = [1 0 ... 0].

z = phi(s) = [x, mlp(p(s))]: the lifted state's first coordinate is the scaled angle x
itself (the current angle, first entry of the encoder input s), the other d - 1 come
from the MLP. ``p`` is a fixed preprocessing: the angle history becomes the current angle
and its successive differences (rising or falling), then every entry is standardised with
the training set's mean and spread. The inputs enter the linear dynamics standardised too
(``u / u_scale``); :func:`external_matrices` gives A and B for inputs in their own units.

Only the training code imports this module (torch is not needed at run time).
"""

from __future__ import annotations

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

_ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU}


def difference_transform(angle_history: int, duty_history: int) -> NDArray[np.float64]:
    """The fixed matrix T with p = T s: [x_k, x_k - x_{k-1}, ..., duties unchanged]."""
    n = angle_history + duty_history
    t = np.eye(n)
    for i in range(1, angle_history):
        t[i, i - 1] = 1.0
        t[i, i] = -1.0
    return t


class KoopmanNetwork(nn.Module):
    """phi, A and B; :meth:`rollout` predicts lifted states N steps ahead."""

    def __init__(
        self,
        *,
        n_encoder_inputs: int,
        n_inputs: int,
        lifted_dim: int,
        hidden: tuple[int, ...],
        activation: str,
        transform: NDArray[np.float64],
        input_mean: NDArray[np.float64],
        input_std: NDArray[np.float64],
        u_scale: NDArray[np.float64],
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = n_encoder_inputs
        for h in hidden:
            layers += [nn.Linear(width, h), _ACTIVATIONS[activation]()]
            width = h
        layers.append(nn.Linear(width, lifted_dim - 1))
        self.mlp = nn.Sequential(*layers)
        self.A = nn.Parameter(torch.eye(lifted_dim))
        self.B = nn.Parameter(0.01 * torch.randn(lifted_dim, n_inputs))
        self.register_buffer("transform", torch.as_tensor(transform, dtype=torch.float32))
        self.register_buffer("input_mean", torch.as_tensor(input_mean, dtype=torch.float32))
        self.register_buffer("input_std", torch.as_tensor(input_std, dtype=torch.float32))
        self.register_buffer("u_scale", torch.as_tensor(u_scale, dtype=torch.float32))
        self.activation = activation
        self.hidden = tuple(hidden)

    def lift(self, s: torch.Tensor) -> torch.Tensor:
        """phi(s) for encoder inputs s of shape (..., n_enc) -> (..., d)."""
        p = (s @ self.transform.T - self.input_mean) / self.input_std
        return torch.cat([s[..., :1], self.mlp(p)], dim=-1)

    def rollout(self, z0: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """z_{k+1} = A z_k + B u_k from z0 (B, d) with inputs u (B, N, m) -> z_1..z_N (B, N, d)."""
        u_int = u / self.u_scale
        z = z0
        out = []
        for k in range(u.shape[1]):
            z = z @ self.A.T + u_int[:, k] @ self.B.T
            out.append(z)
        return torch.stack(out, dim=1)

    def linear_layers(self) -> list[nn.Linear]:
        return [m for m in self.mlp if isinstance(m, nn.Linear)]


def external_matrices(net: KoopmanNetwork) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A and B for inputs in their own units (duty in [-1, 1], EMG features 0..1), float64."""
    a = net.A.detach().double().numpy().copy()
    b = net.B.detach().double().numpy() / net.u_scale.detach().double().numpy()[None, :]
    return a, b


__all__ = ["KoopmanNetwork", "difference_transform", "external_matrices"]

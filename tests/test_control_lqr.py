"""The lifted LQR: the Riccati gain, the steady-state target, and tracking without offset."""

from __future__ import annotations

import numpy as np
import pytest

from kneeclinic.control.condensed import LiftedLinearModel
from kneeclinic.control.lqr import LiftedLqr, LqrWeights


def first_order(a: float = 0.9, b: float = 0.2, e: float = 0.05) -> LiftedLinearModel:
    return LiftedLinearModel(A=np.array([[a]]), B1=np.array([b]), B2=np.array([[e]]), C=np.array([1.0]))


def test_scalar_gain_matches_the_riccati_equation_in_closed_form() -> None:
    a, b, q, r = 0.9, 0.2, 1.0, 0.25
    lqr = LiftedLqr(first_order(a, b), LqrWeights(q=q, r=r, regularisation=0.0))
    # scalar DARE: p = q + a^2 p - (a b p)^2 / (r + b^2 p)
    p = lqr.P[0, 0]
    assert p == pytest.approx(q + a * a * p - (a * b * p) ** 2 / (r + b * b * p), rel=1e-10)
    assert lqr.K[0] == pytest.approx(a * b * p / (r + b * b * p), rel=1e-10)


def test_tracks_a_constant_reference_under_a_constant_disturbance_without_offset() -> None:
    model = first_order()
    lqr = LiftedLqr(model)
    z, w = np.zeros(1), np.array([1.0])
    for _ in range(400):
        u = lqr.duty(z, 0.8, w)
        z = model.A @ z + model.B1 * u + model.B2 @ w
    assert z[0] == pytest.approx(0.8, abs=1e-6)


def test_lifted_model_with_extra_coordinates_tracks_and_respects_the_duty_bound() -> None:
    rng = np.random.default_rng(1)
    d = 5
    A = rng.standard_normal((d, d))
    A *= 0.9 / max(abs(np.linalg.eigvals(A)))
    model = LiftedLinearModel(A=A, B1=rng.standard_normal(d) * 0.5, B2=np.zeros((d, 2)), C=np.eye(d)[0])
    lqr = LiftedLqr(model, LqrWeights(q=1.0, r=0.1))
    z = np.zeros(d)
    duties = []
    for _ in range(600):
        u = lqr.duty(z, 0.3, np.zeros(2))
        duties.append(u)
        z = model.A @ z + model.B1 * u
    assert all(-1.0 <= u <= 1.0 for u in duties)
    assert model.C @ z == pytest.approx(0.3, abs=1e-4)

"""The collection PID's derivative: on the measurement (the default) or on the error (``derivative_weight``)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from kneeclinic.api import ControllerContext, Observation, OptionError
from kneeclinic.plugins import PluginRegistry


def _observation(tick: int, angle: float, reference: float) -> Observation:
    return Observation(tick=tick, time_s=0.02 * tick, angle_deg=angle, reference_deg=np.array([reference]),
                       emg=np.zeros(2), previous_duty=0.0)


def _pid(registry: PluginRegistry, **options: str):  # type: ignore[no-untyped-def]
    controller, _ = registry.make_controller("pid", {"ki": "0", **options}, ControllerContext())
    return controller


def test_on_the_error_the_derivative_does_not_brake_a_knee_that_follows_its_reference(registry: PluginRegistry) -> None:
    # the knee rises with its reference at 50 deg/s, exactly on it: no error, only motion
    on_measurement = _pid(registry, kd="0.02")
    on_error = _pid(registry, kd="0.02", derivative_weight="1")
    for tick in range(40):
        angle = 90.0 + float(tick)
        braking = on_measurement.compute(_observation(tick, angle, angle))
        following = on_error.compute(_observation(tick, angle, angle))
    assert braking == pytest.approx(-0.02 * 50.0, rel=1e-3)  # the filter has settled after 40 ticks
    assert following == 0.0  # angle - 1 * reference is 0.0 exactly
    assert on_error.describe()["derivative_weight"] == 1.0
    assert on_measurement.describe()["derivative_weight"] == 0.0


@given(
    angles=st.lists(st.floats(min_value=60.0, max_value=140.0), min_size=2, max_size=30),
    reference=st.floats(min_value=80.0, max_value=130.0),
    weight=st.floats(min_value=0.0, max_value=1.0),
)
def test_against_a_constant_reference_the_weight_changes_nothing(
    registry: PluginRegistry, angles: list[float], reference: float, weight: float
) -> None:
    # the weight only enters through the reference's rate, which is zero here; the
    # outputs differ by the rounding of (angle - weight * reference), far below 1e-9 duty
    plain = _pid(registry, kd="0.03", ki="0.4")
    weighted = _pid(registry, kd="0.03", ki="0.4", derivative_weight=str(weight))
    for tick, angle in enumerate(angles):
        a = plain.compute(_observation(tick, angle, reference))
        b = weighted.compute(_observation(tick, angle, reference))
        assert b == pytest.approx(a, abs=1e-9)


def test_a_weight_outside_0_to_1_is_refused_naming_the_option(registry: PluginRegistry) -> None:
    with pytest.raises(OptionError, match="derivative_weight must be between 0 and 1, got 1.5"):
        _pid(registry, derivative_weight="1.5")

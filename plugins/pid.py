"""The PID controller used for data collection (the paper's "conventional PID").

The error is in degrees (reference minus measured angle) and the output is the duty
command in [-1, 1]. Two details make it behave on a pneumatic actuator:
- the derivative acts on the measurement (no kick when the reference jumps) and is
  low-pass filtered with time constant ``derivative_filter_s``; ``derivative_weight``
  ``c`` in [0, 1] moves it onto ``c * reference - angle`` (a two-degree-of-freedom PID:
  the feedback, and so the loop's stability, is the same for every ``c``). At 1 the
  derivative acts on the error and helps the knee follow a moving reference instead of
  braking it; the tuning step's rule sets 1 (``docs/pid-tuning.md``), the defaults keep 0;
- anti-windup by back-calculation: while the output saturates, the integrator is
  pulled back by ``(saturated - unsaturated) / (ki * tracking_s)``, so it never
  winds up against the |u| <= 1 limit.

The default gains were tuned once on the simulated presets P1..P5 (see
``docs/pid-tuning.md``) and are the data-collection defaults.
"""

from __future__ import annotations

import math
from typing import Any

from kneeclinic import hookimpl
from kneeclinic.api import Controller, ControllerContext, Observation, OptionError, Options

DEFAULT_GAINS: dict[str, float] = {
    "kp": 0.08,  # duty per degree
    "ki": 0.4,  # duty per degree-second
    "kd": 0.01,  # duty per degree/second, on the measurement
    "derivative_filter_s": 0.03,
    "tracking_s": 0.5,
    "derivative_weight": 0.0,  # share of the reference in the derivative: 0 on the measurement, 1 on the error
}


class PidController(Controller):
    """PID on the knee angle with a filtered derivative and back-calculation anti-windup."""

    def __init__(
        self,
        kp: float,
        ki: float,
        kd: float,
        *,
        derivative_filter_s: float = 0.05,
        tracking_s: float = 0.5,
        derivative_weight: float = 0.0,
        dt_s: float = 0.02,
    ) -> None:
        if min(kp, ki, kd) < 0:
            raise OptionError("pid: gains kp, ki and kd must be non-negative")
        if derivative_filter_s <= 0 or tracking_s <= 0 or dt_s <= 0:
            raise OptionError("pid: derivative_filter_s, tracking_s and dt must be positive")
        if not 0.0 <= derivative_weight <= 1.0:
            raise OptionError(f"pid: derivative_weight must be between 0 and 1, got {derivative_weight:g}")
        self.derivative_weight = derivative_weight
        self.kp, self.ki, self.kd = kp, ki, kd
        self.derivative_filter_s = derivative_filter_s
        self.tracking_s = tracking_s
        self.dt_s = dt_s
        self._alpha = dt_s / (derivative_filter_s + dt_s)
        self.reset()

    def reset(self) -> None:
        self._integral = 0.0
        self._rate_deg_s = 0.0
        self._last_measured: float | None = None

    def compute(self, observation: Observation) -> float:
        angle = observation.angle_deg
        reference = float(observation.reference_deg[0])
        error = reference - angle
        measured = angle - self.derivative_weight * reference
        if self._last_measured is not None:
            raw_rate = (measured - self._last_measured) / self.dt_s
            self._rate_deg_s += self._alpha * (raw_rate - self._rate_deg_s)
        self._last_measured = measured

        unsaturated = self.kp * error + self._integral - self.kd * self._rate_deg_s
        duty = min(1.0, max(-1.0, unsaturated))
        # Integrate the error, minus the back-calculation term while saturated.
        self._integral += self.ki * error * self.dt_s + (duty - unsaturated) * self.dt_s / self.tracking_s
        return duty if math.isfinite(duty) else 0.0

    def describe(self) -> dict[str, Any]:
        return {
            "kp": self.kp,
            "ki": self.ki,
            "kd": self.kd,
            "derivative_filter_s": self.derivative_filter_s,
            "tracking_s": self.tracking_s,
            "derivative_weight": self.derivative_weight,
        }


def make_pid(options: Options, context: ControllerContext) -> PidController:
    """PID with anti-windup and a filtered derivative (the data-collection controller)."""
    return PidController(
        options.float("kp", DEFAULT_GAINS["kp"]),
        options.float("ki", DEFAULT_GAINS["ki"]),
        options.float("kd", DEFAULT_GAINS["kd"]),
        derivative_filter_s=options.float("derivative_filter_s", DEFAULT_GAINS["derivative_filter_s"]),
        tracking_s=options.float("tracking_s", DEFAULT_GAINS["tracking_s"]),
        derivative_weight=options.float("derivative_weight", DEFAULT_GAINS["derivative_weight"]),
        dt_s=context.dt_s,
    )


@hookimpl
def register_controllers(register):  # type: ignore[no-untyped-def]
    register("pid", make_pid, "PID with anti-windup and a filtered derivative (data collection)")

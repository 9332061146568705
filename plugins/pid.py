"""The PID controller used for data collection (the paper's "conventional PID").

The error is in degrees (reference minus measured angle) and the output is the duty
command in [-1, 1]. Two details make it behave on a pneumatic actuator:
- the derivative acts on the measurement (no kick when the reference jumps) and is
  low-pass filtered with time constant ``derivative_filter_s``;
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
        dt_s: float = 0.02,
    ) -> None:
        if min(kp, ki, kd) < 0:
            raise OptionError("pid: gains kp, ki and kd must be non-negative")
        if derivative_filter_s <= 0 or tracking_s <= 0 or dt_s <= 0:
            raise OptionError("pid: derivative_filter_s, tracking_s and dt must be positive")
        self.kp, self.ki, self.kd = kp, ki, kd
        self.derivative_filter_s = derivative_filter_s
        self.tracking_s = tracking_s
        self.dt_s = dt_s
        self._alpha = dt_s / (derivative_filter_s + dt_s)
        self.reset()

    def reset(self) -> None:
        self._integral = 0.0
        self._rate_deg_s = 0.0
        self._last_angle_deg: float | None = None

    def compute(self, observation: Observation) -> float:
        angle = observation.angle_deg
        error = float(observation.reference_deg[0]) - angle
        if self._last_angle_deg is not None:
            raw_rate = (angle - self._last_angle_deg) / self.dt_s
            self._rate_deg_s += self._alpha * (raw_rate - self._rate_deg_s)
        self._last_angle_deg = angle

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
        }


def make_pid(options: Options, context: ControllerContext) -> PidController:
    """PID with anti-windup and a filtered derivative (the data-collection controller)."""
    return PidController(
        options.float("kp", DEFAULT_GAINS["kp"]),
        options.float("ki", DEFAULT_GAINS["ki"]),
        options.float("kd", DEFAULT_GAINS["kd"]),
        derivative_filter_s=options.float("derivative_filter_s", DEFAULT_GAINS["derivative_filter_s"]),
        tracking_s=options.float("tracking_s", DEFAULT_GAINS["tracking_s"]),
        dt_s=context.dt_s,
    )


@hookimpl
def register_controllers(register):  # type: ignore[no-untyped-def]
    register("pid", make_pid, "PID with anti-windup and a filtered derivative (data collection)")

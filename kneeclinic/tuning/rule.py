"""The relay test's estimate into collection-PID gains: the rule, and its clamps.

The rule was chosen from measurements (``docs/pid-tuning.md``: eight plants, twelve
candidate rules, textbook ones included)::

    kp = KP_PER_KU * Ku
    ki = kp / (TI_PER_LAG * L)
    kd = kp * TD_PER_LAG * L
    derivative_weight = 1.0   (the derivative acts on the error, not on the measurement)

with ``Ku`` the relay's ultimate gain (duty per degree) and ``L`` the loop's effective
delay (time from a relay switch to the knee's turning point). Integral and derivative
times scale with the delay, not with the ultimate period: the period of a heavy,
slow-swinging leg (P1's 2 s) says little about how much lead the pump needs, and rules
on the period (Ziegler-Nichols, Tyreus-Luyben, or the same ratios on ``Tu``) either
tracked at twice the default's error or tripped on the stronger actuator.

The derivative lead the pump needs damps the loop, and on the measurement alone it also
brakes the knee against every move of the reference: at the collection sine's 19 deg/s
the tuned ``kd`` opposed the motion with up to 0.36 duty on P1, which tracked 18-37 %
worse than the default gains. With the derivative on the error (``derivative_weight`` 1,
a two-degree-of-freedom PID: the same feedback, so the same stability margins) the lead
helps the knee follow the reference instead (``docs/pid-tuning.md``). Off the reference's
path more lead costs little tracking, so the rule takes Td = 1.0 L rather than the 0.8 L
chosen with the derivative on the measurement: at 0.8 L the strong and fast pumps of the
benchmark still swung and tripped on some participants, at 1.0 L none did.

Every gain is then clamped to :data:`CLAMPS` (a factor of about 2.5 around the default
gains either way, with a floor and ceiling that a clinic never needs to pass); a
clamped gain is reported in :attr:`TunedGains.clamped`.
"""

from __future__ import annotations

from dataclasses import dataclass

from kneeclinic.tuning.analysis import RelayEstimate

KP_PER_KU = 1.0
TI_PER_LAG = 0.6
TD_PER_LAG = 1.0
DERIVATIVE_WEIGHT = 1.0
RULE_NAME = "relay: kp = 1.0 Ku, Ti = 0.6 L, Td = 1.0 L, derivative on the error"
CLAMPS: dict[str, tuple[float, float]] = {"kp": (0.03, 0.2), "ki": (0.15, 1.0), "kd": (0.004, 0.04)}
"""Bounds per gain (kp duty/deg, ki duty/(deg s), kd duty/(deg/s))."""


@dataclass(frozen=True)
class TunedGains:
    """Collection-PID gains from a relay test, and which of them the clamps changed."""

    kp: float
    ki: float
    kd: float
    derivative_weight: float = DERIVATIVE_WEIGHT
    """The share of the reference in the derivative term (the PID's ``derivative_weight``)."""
    rule: str = RULE_NAME
    clamped: tuple[str, ...] = ()

    def options(self) -> dict[str, float]:
        """The PID plugin's options (``kp``, ``ki``, ``kd``, ``derivative_weight``)."""
        return {"kp": self.kp, "ki": self.ki, "kd": self.kd, "derivative_weight": self.derivative_weight}


def derivative_in_words(weight: float) -> str:
    """What the PID's derivative acts on, for a screen: the knee angle, the error, or a blend."""
    if weight == 0.0:
        return "on the knee angle"
    if weight == 1.0:
        return "on the error"
    return f"on the knee angle less {weight:g} of the reference"


def gains_from_estimate(estimate: RelayEstimate) -> TunedGains:
    """Apply the rule and the clamps to one consistent estimate."""
    lag = estimate.lag_s
    kp = KP_PER_KU * estimate.ultimate_gain
    raw = {"kp": kp, "ki": kp / (TI_PER_LAG * lag), "kd": kp * TD_PER_LAG * lag}
    clamped: list[str] = []
    out: dict[str, float] = {}
    for name, value in raw.items():
        low, high = CLAMPS[name]
        bounded = min(high, max(low, value))
        if bounded != value:
            clamped.append(name)
        out[name] = round(bounded, 5)
    return TunedGains(kp=out["kp"], ki=out["ki"], kd=out["kd"], clamped=tuple(clamped))

"""The shank + foot as one rigid segment hinged at the knee, with gravity and passive joint moments.

Internal coordinate: ``q`` in radians, 0 when the shank hangs vertically (knee
90 deg) and positive toward extension, so knee angle = 90 deg + q. Gravity pulls
the shank toward q = 0 with moment ``-G sin q``; the passive knee adds a linear
spring about its rest angle, viscous damping, and exponential end-range moments
that stop the joint near full extension and in deep flexion.

Segment properties come from Winter's anthropometric tables (see
:mod:`.parameters`). The part of the actuator carried by the shank adds mass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .parameters import ParticipantParameters

GRAVITY_M_S2 = 9.81
DEG = math.pi / 180.0


def knee_deg_to_q(knee_deg: float) -> float:
    """Knee angle in degrees -> internal coordinate q (rad from hanging vertical, extension positive)."""
    return (knee_deg - 90.0) * DEG


def q_to_knee_deg(q: float) -> float:
    """Internal coordinate q -> knee angle in degrees."""
    return 90.0 + q / DEG


@dataclass(frozen=True)
class LegConstants:
    """The leg's mechanical constants, derived once from the participant's parameters."""

    shank_mass_kg: float
    shank_length_m: float
    inertia_kgm2: float
    """Moment of inertia of shank + foot + carried actuator mass about the knee."""
    gravity_moment_nm: float
    """m g r of everything the shank carries: the gravity moment is -gravity_moment * sin(q)."""
    stiffness_nm_per_rad: float
    rest_q: float
    damping_nms_per_rad: float
    extension_limit_q: float
    flexion_limit_q: float
    end_range_torque_nm: float
    end_range_scale_rad: float

    @classmethod
    def from_parameters(cls, p: ParticipantParameters) -> LegConstants:
        mass = p.shank_mass_fraction * p.body_mass_kg
        length = p.shank_length_fraction * p.height_m
        gyration = p.shank_gyration_fraction * length
        com = p.shank_com_fraction * length
        inertia = mass * gyration**2 + p.actuator_shank_mass_kg * p.actuator_shank_com_m**2
        moment = GRAVITY_M_S2 * (mass * com + p.actuator_shank_mass_kg * p.actuator_shank_com_m)
        return cls(
            shank_mass_kg=mass,
            shank_length_m=length,
            inertia_kgm2=inertia,
            gravity_moment_nm=moment,
            stiffness_nm_per_rad=p.knee_stiffness_nm_per_rad,
            rest_q=knee_deg_to_q(p.knee_rest_angle_deg),
            damping_nms_per_rad=p.knee_damping_nms_per_rad,
            extension_limit_q=knee_deg_to_q(p.extension_limit_deg),
            flexion_limit_q=knee_deg_to_q(p.flexion_limit_deg),
            end_range_torque_nm=p.end_range_torque_nm,
            end_range_scale_rad=p.end_range_scale_deg * DEG,
        )

    def small_swing_period_s(self) -> float:
        """Period of small undamped swings about the hanging position (a sanity figure)."""
        return 2.0 * math.pi * math.sqrt(self.inertia_kgm2 / (self.gravity_moment_nm + self.stiffness_nm_per_rad))


class Leg:
    """State (angle, velocity) of the shank and the moments acting on it.

    ``passive_torque`` is gravity plus the passive knee; the plant adds actuator,
    muscle and restraint moments and calls :meth:`advance` with the total, using
    semi-implicit (symplectic) Euler: velocity first, then angle with the new
    velocity, which keeps an undamped pendulum's energy bounded.
    """

    __slots__ = ("c", "q", "w", "_inv_inertia", "_g", "_k", "_rest", "_b", "_qe", "_qf", "_t0", "_inv_scale", "_near_e", "_near_f")

    def __init__(self, constants: LegConstants) -> None:
        self.c = constants
        self.q = 0.0
        self.w = 0.0
        self._inv_inertia = 1.0 / constants.inertia_kgm2
        self._g = constants.gravity_moment_nm
        self._k = constants.stiffness_nm_per_rad
        self._rest = constants.rest_q
        self._b = constants.damping_nms_per_rad
        self._qe = constants.extension_limit_q
        self._qf = constants.flexion_limit_q
        self._t0 = constants.end_range_torque_nm
        self._inv_scale = 1.0 / constants.end_range_scale_rad
        # beyond 12 scale lengths from a limit the end-range moment is < 1e-5 of its value there
        self._near_e = self._qe - 12.0 * constants.end_range_scale_rad
        self._near_f = self._qf + 12.0 * constants.end_range_scale_rad

    def passive_torque(self, q: float, w: float) -> float:
        """Gravity + passive knee moment (N m, extension positive) at angle q and velocity w."""
        torque = -self._g * math.sin(q) - self._k * (q - self._rest) - self._b * w
        if q > self._near_e:
            torque -= self._t0 * math.exp((q - self._qe) * self._inv_scale)
        elif q < self._near_f:
            torque += self._t0 * math.exp((self._qf - q) * self._inv_scale)
        return torque

    def static_torque(self, q: float) -> float:
        """Gravity + passive elastic moment at rest (no velocity)."""
        return self.passive_torque(q, 0.0)

    def advance(self, external_torque: float, dt: float) -> None:
        """One semi-implicit Euler step under the passive moments plus ``external_torque``."""
        q, w = self.q, self.w
        # passive_torque(q, w), inlined: this runs at the internal rate
        torque = external_torque - self._g * math.sin(q) - self._k * (q - self._rest) - self._b * w
        if q > self._near_e:
            torque -= self._t0 * math.exp((q - self._qe) * self._inv_scale)
        elif q < self._near_f:
            torque += self._t0 * math.exp((self._qf - q) * self._inv_scale)
        w += torque * self._inv_inertia * dt
        self.w = w
        self.q = q + w * dt

"""The origami pneumatic actuator, its pump and valve, and the soft strap that couples it to the shank.

Air (isothermal, counted in atmospheric litres ``m``) fills a chamber whose volume
``V`` grows as the actuator opens. The torque-pressure coefficient
``c = dV/dtheta`` (virtual work: torque = pressure x dV/dtheta; 1 N m/kPa = 1 L/rad)
falls exponentially with the actuator angle (180 - knee angle) from 17/30 N m/kPa
at 20 deg, as in the paper's figure. Because ``c`` is the volume's derivative,
moving the leg pumps air: a sealed actuator is an air spring and a vented one
pushes air through the vent orifice, which damps fast swings.

Pump and valve: the duty's sign sets the directional valve (inflate or
evacuate), its magnitude the motor speed, which lags with separate spin-up and
spin-down time constants and stalls below a deadband. Flow falls linearly with
the pressure the pump works against and reaches zero at +80 kPa (inflating) or
-80 kPa (evacuating); a relief valve caps the pressure. A stopped diaphragm pump
holds pressure one way only: its reed valves let air through forwards, so in the
inflate circuit a vacuum fills back and in the evacuate circuit a positive
pressure bleeds out. The vent is an orifice
(flow ~ sqrt(|p|)), so venting is much faster than filling; a sealed chamber
leaks slowly back through the stopped pump.

The actuator's moving end is nearly massless: its folding damping, the
unpressurised frame's bending stiffness and a Dahl dry friction (hysteresis,
growing with pressure) act on it, and a progressive strap (plus soft tissue)
transmits its torque to the shank. Stiff linear terms are integrated
implicitly, so the strap can be stiff without a tiny time step.
"""

from __future__ import annotations

import math

from .leg import DEG
from .parameters import ParticipantParameters

P_ATM_KPA = 101.325
_VENT_SOFTENING_KPA = 1.0
"""Below about this |p| the orifice law sqrt(|p|) is replaced by a linear one (finite slope at 0)."""


class Actuator:
    """Pressure, pump, valve, actuator-side angle and strap; advanced in substeps by the plant.

    Angles use the leg's coordinate (q = knee angle - 90 deg, in rad): the actuator's
    own angle is ``90 deg - qa``. Call :meth:`command` once per control tick and
    :meth:`advance` every substep.
    """

    __slots__ = (
        "m_air", "qa", "z", "motor", "direction", "vent", "motor_target", "pressure_kpa", "strap_torque_nm",
        "_c20", "_k", "_qa20", "_qa_cap", "_c_cap", "_v_cap", "_vdead", "_vscale", "_fill", "_vac", "_pmax",
        "_vmax", "_bypass", "_crack", "_db", "_gamma", "_up", "_down", "_cv", "_gleak", "_relief", "_ba", "_ko", "_qo",
        "_ba1", "_f0", "_f1", "_sigma", "_ks", "_inv_stiffen", "_dt", "_alpha_up", "_alpha_down",
    )

    def __init__(self, p: ParticipantParameters, dt: float) -> None:
        self._c20 = p.coeff_at_20deg_nm_per_kpa
        self._k = -math.log(p.coeff_ratio_100_to_20) / (80.0 * DEG)  # 1/rad
        self._qa20 = 70.0 * DEG  # actuator angle 20 deg = knee 160 deg
        self._qa_cap = (90.0 - p.coeff_cap_angle_deg) * DEG
        self._vdead = p.dead_volume_l
        self._vscale = self._c20 / self._k if self._k > 0 else 0.0
        self._c_cap = self._coeff_uncapped(self._qa_cap)
        self._v_cap = self._volume_uncapped(self._qa_cap)
        self._fill = p.pump_fill_flow_lps
        self._vac = p.pump_vacuum_flow_lps
        self._pmax = p.pump_max_pressure_kpa
        self._vmax = p.pump_max_vacuum_kpa
        self._bypass = p.pump_bypass_conductance
        self._crack = p.pump_bypass_crack_kpa
        self._db = p.pump_deadband
        self._gamma = p.pump_flow_exponent
        self._up = p.pump_spinup_s
        self._down = p.pump_spindown_s
        self._cv = p.vent_conductance
        self._gleak = p.leak_conductance
        self._relief = p.relief_pressure_kpa
        self._ba = p.actuator_damping_nms_per_rad
        self._ba1 = p.actuator_damping_per_kpa
        self._ko = p.origami_stiffness_nm_per_rad
        self._qo = (90.0 - p.origami_neutral_deg) * DEG
        self._f0 = p.origami_friction_nm
        self._f1 = p.origami_friction_per_kpa
        self._sigma = p.origami_friction_stiffness_nm_per_rad
        self._ks = p.strap_stiffness_nm_per_rad
        self._inv_stiffen = 1.0 / (p.strap_stiffening_deg * DEG)
        self._dt = dt
        self._alpha_up = 1.0 - math.exp(-dt / self._up)
        self._alpha_down = 1.0 - math.exp(-dt / self._down)
        self.reset(0.0)

    # ------------------------------------------------------------------ geometry
    def _coeff_uncapped(self, qa: float) -> float:
        return self._c20 * math.exp(self._k * (qa - self._qa20)) if self._k > 0 else self._c20

    def _volume_uncapped(self, qa: float) -> float:
        if self._k > 0:
            return self._vdead + self._vscale * math.exp(self._k * (qa - self._qa20))
        return self._vdead + self._c20 * (qa + math.pi / 2)

    def coefficient(self, qa: float) -> float:
        """Torque-pressure coefficient c (N m/kPa) at actuator-side angle qa."""
        return self._c_cap if qa >= self._qa_cap else self._coeff_uncapped(qa)

    def volume(self, qa: float) -> float:
        """Chamber volume (L) at actuator-side angle qa."""
        if qa >= self._qa_cap:
            return self._v_cap + self._c_cap * (qa - self._qa_cap)
        return self._volume_uncapped(qa)

    def coefficient_at_actuator_angle(self, actuator_deg: float) -> float:
        """c (N m/kPa) at an actuator angle in degrees (180 - knee angle)."""
        return self.coefficient((90.0 - actuator_deg) * DEG)

    # ------------------------------------------------------------------ state
    def reset(self, q: float) -> None:
        """Vented, at rest, pump stopped, with the knee at q (strap relaxed where the frame allows)."""
        ks, ko = self._ks, self._ko
        self.qa = (ks * q + ko * self._qo) / (ks + ko)
        self.m_air = self.volume(self.qa)  # gauge pressure 0
        self.pressure_kpa = 0.0
        self.z = 0.0
        self.motor = 0.0
        self.motor_target = 0.0
        self.direction = 1.0
        self.vent = True
        self.strap_torque_nm = ks * (self.qa - q)

    def static_strap_torque(self, q: float) -> float:
        """Strap torque on the knee when the vented actuator is at rest with the knee at q (series springs)."""
        ks, ko = self._ks, self._ko
        return ks * ko * (self._qo - q) / (ks + ko)

    def command(self, duty: float, vent: bool) -> None:
        """Apply one tick's duty in [-1, 1] and vent flag: valve direction and pump motor target."""
        self.vent = vent
        magnitude = abs(duty)
        if vent or magnitude <= self._db:
            self.motor_target = 0.0
        else:
            self.motor_target = ((magnitude - self._db) / (1.0 - self._db)) ** self._gamma
        if not vent and duty != 0.0:
            self.direction = 1.0 if duty > 0.0 else -1.0

    # ------------------------------------------------------------------ dynamics
    def advance(self, q: float) -> float:
        """One substep with the knee at q; returns the strap torque on the knee (N m, extension positive)."""
        dt = self._dt
        # pump motor
        target = self.motor_target
        motor = self.motor
        motor += (target - motor) * (self._alpha_up if target > motor else self._alpha_down)
        self.motor = motor

        # air: pump flow explicit, vent / leak conductance implicit
        qa = self.qa
        k = self._k
        if qa >= self._qa_cap:
            c = self._c_cap
            dc = 0.0
            vol = self._v_cap + c * (qa - self._qa_cap)
        else:
            e = math.exp(k * (qa - self._qa20))
            c = self._c20 * e
            dc = k * c
            vol = self._vdead + self._vscale * e
        p = self.m_air * P_ATM_KPA / vol - P_ATM_KPA
        flow = 0.0
        if motor > 1e-6:
            if self.direction > 0.0:
                factor = 1.0 - p / self._pmax
                flow = self._fill * motor * (0.0 if factor < 0.0 else (1.5 if factor > 1.5 else factor))
            else:
                factor = 1.0 + p / self._vmax
                flow = -self._vac * motor * (0.0 if factor < 0.0 else (1.5 if factor > 1.5 else factor))
        if self.vent:
            g = self._cv / math.sqrt((p if p > 0.0 else -p) + _VENT_SOFTENING_KPA)
        else:
            g = self._gleak
            # the pump's reed valves open when the chamber pressure pushes air forward through it
            if self.direction > 0.0:
                if p < -self._crack:
                    flow += self._bypass * (-p - self._crack)
            elif p > self._crack:
                flow -= self._bypass * (p - self._crack)
        m = (self.m_air + dt * (flow + g * P_ATM_KPA)) / (1.0 + dt * g * P_ATM_KPA / vol)
        p = m * P_ATM_KPA / vol - P_ATM_KPA
        if p > self._relief:
            p = self._relief
            m = (p + P_ATM_KPA) * vol / P_ATM_KPA
        elif p < -self._relief:
            p = -self._relief
            m = (p + P_ATM_KPA) * vol / P_ATM_KPA
        self.m_air = m
        self.pressure_kpa = p

        # actuator side: b qa' = c(qa) p - ko (qa - qo) - z - ks_eff (qa - q), linear part implicit
        deflection = qa - q
        ks = self._ks * (1.0 + (deflection if deflection > 0.0 else -deflection) * self._inv_stiffen)
        abs_p = p if p > 0.0 else -p
        damping = self._ba + self._ba1 * abs_p
        lin = damping / dt - dc * p
        floor = 0.5 * damping / dt
        if lin < floor:
            lin = floor
        qa_new = (lin * qa + c * p + self._ko * self._qo - self.z + ks * q) / (lin + self._ko + ks)
        # Dahl friction (rate independent hysteresis), exact exponential update over this step
        fc = self._f0 + self._f1 * abs_p
        step = qa_new - qa
        if fc <= 0.0:
            self.z = 0.0
        elif step != 0.0:
            s = fc if step > 0.0 else -fc
            self.z = s + (self.z - s) * math.exp(-self._sigma * (step if step > 0.0 else -step) / fc)
        self.qa = qa_new
        torque = ks * (qa_new - q)
        self.strap_torque_nm = torque
        return torque

    def actuator_torque_nm(self) -> float:
        """Pneumatic torque c(qa) x p at the actuator (before friction and strap)."""
        return self.coefficient(self.qa) * self.pressure_kpa

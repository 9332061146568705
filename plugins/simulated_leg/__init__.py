"""The simulated participant: a seated human knee coupled to the soft pneumatic actuator.

Modules, one job each: :mod:`.parameters` (every parameter, unit, default, source),
:mod:`.presets` (P1..P5, D0, random:SEED, TOML files), :mod:`.leg` (shank, gravity,
passive knee), :mod:`.actuator` (pump, valve, air, origami actuator, strap),
:mod:`.muscles` (activation, delay, force), :mod:`.behaviour` (what the participant
does), :mod:`.emg_synthesis` and :mod:`.imu` (sensors), :mod:`.plant` (the Plant),
:mod:`.plugin` (registration). See docs/simulated-participant.md.
"""

from .parameters import ParticipantParameters
from .plant import SimulatedLeg
from .presets import PRESETS, resolve_participant

__all__ = ["PRESETS", "ParticipantParameters", "SimulatedLeg", "resolve_participant"]

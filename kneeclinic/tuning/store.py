"""Tuned PID gains kept with the participant, per device, and the gains a session runs with.

``<data>/participants/<pid>/pid_gains.json`` sits beside ``calibration.json`` and holds,
per device (:func:`device_key`), the gains the clinician accepted, with the test that gave
them. A later session of that participant ID with the collection PID
(:data:`PID_CONTROLLER`) on that device uses them for every gain not given as an option
(:func:`resolve_pid_gains`); the session file records each gain's source.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from kneeclinic.api import Plant
from kneeclinic.jsonio import read_json_object, write_json_atomic
from kneeclinic.store.ids import DataLayout

PID_CONTROLLER = "pid"
"""The collection controller's plugin name; its gains are the options ``kp``, ``ki``, ``kd`` (and ``derivative_weight``)."""
GAIN_KEYS: tuple[str, ...] = ("kp", "ki", "kd")
OPTIONAL_GAIN_KEYS: tuple[str, ...] = ("derivative_weight",)
"""Stored with gains tuned since the rule set them; a file without them keeps the PID's default (0)."""
GAINS_FILE = "pid_gains.json"


class TunedGainsError(ValueError):
    """A stored gains file is malformed; the message names the file and the field."""


@dataclass(frozen=True)
class StoredGains:
    """Gains accepted for one participant on one device."""

    device: str
    gains: dict[str, float]
    tuned_at: str
    rule: str = ""
    test_file: str = ""
    estimate: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"gains": dict(self.gains), "tuned_at": self.tuned_at, "rule": self.rule,
                "test_file": self.test_file, "estimate": dict(self.estimate)}


def device_key(plant_name: str, plant: Plant) -> str:
    """Which device the gains belong to: the plant's name and the ``device_id`` it describes (if any).

    A plant that can tell one actuator from another puts ``device_id`` in
    :meth:`~kneeclinic.api.Plant.describe` (the serial plant: the firmware's INFO; the
    simulated leg: a digest of its actuator's parameters).
    """
    try:
        described = plant.describe()
    except Exception:
        described = {}
    device_id = str(described.get("device_id", "")).strip()
    return f"{plant_name}:{device_id}" if device_id else plant_name


def gains_path(layout: DataLayout, pid: str) -> Path:
    return layout.participant_dir(pid) / GAINS_FILE


def _read(path: Path) -> dict[str, Any]:
    if not path.exists():
        return {}
    data = read_json_object(path, TunedGainsError)
    devices = data.get("devices", {})
    if not isinstance(devices, dict):
        raise TunedGainsError(f"{path}: field 'devices' must be an object")
    return devices


def _is_number(value: Any) -> bool:
    """A finite JSON number (``true``/``false`` are not numbers here)."""
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)


def _check_gains(raw: Any, where: str) -> dict[str, float]:
    if not isinstance(raw, Mapping):
        raise TunedGainsError(f"{where}: field 'gains' must be an object with kp, ki, kd")
    gains: dict[str, float] = {}
    for key in GAIN_KEYS:
        value = raw.get(key)
        if not (_is_number(value) and value >= 0):
            raise TunedGainsError(f"{where}: field 'gains.{key}' must be a non-negative number, got {value!r}")
        gains[key] = float(value)
    for key in (k for k in OPTIONAL_GAIN_KEYS if k in raw):
        value = raw[key]
        if not (_is_number(value) and 0.0 <= value <= 1.0):
            raise TunedGainsError(f"{where}: field 'gains.{key}' must be a number from 0 to 1, got {value!r}")
        gains[key] = float(value)
    return gains


def load_tuned(layout: DataLayout, pid: str, device: str) -> StoredGains | None:
    """The accepted gains of ``pid`` on ``device``, or None when it was never tuned there."""
    path = gains_path(layout, pid)
    entry = _read(path).get(device)
    if entry is None:
        return None
    where = f"{path}: devices.{device}"
    if not isinstance(entry, dict):
        raise TunedGainsError(f"{where} must be an object")
    estimate = entry.get("estimate", {})
    return StoredGains(
        device=device,
        gains=_check_gains(entry.get("gains"), where),
        tuned_at=str(entry.get("tuned_at", "")),
        rule=str(entry.get("rule", "")),
        test_file=str(entry.get("test_file", "")),
        estimate={str(k): float(v) for k, v in estimate.items()} if isinstance(estimate, dict) else {},
    )


def save_tuned(layout: DataLayout, pid: str, stored: StoredGains) -> Path:
    """Store (or replace) the gains of ``pid`` on ``stored.device``; other devices' entries stay."""
    path = gains_path(layout, pid)
    devices = _read(path)
    _check_gains(stored.gains, f"{path}: devices.{stored.device}")
    devices[stored.device] = stored.to_dict()
    write_json_atomic({"devices": devices}, path)
    return path


def resolve_pid_gains(
    stored: StoredGains | None, options: Mapping[str, Any], shared: Mapping[str, Any]
) -> tuple[dict[str, float], dict[str, Any]]:
    """The stored gains to add to the controller's options, and where each gain comes from.

    A gain given as an option (``--option kp=...`` or a study's controller options) wins;
    the others come from ``stored``, or the PID's own defaults when nothing was stored.
    """
    added: dict[str, float] = {}
    sources: dict[str, Any] = {}
    for key in GAIN_KEYS + OPTIONAL_GAIN_KEYS:
        if key in options or key in shared:
            sources[key] = "option"
        elif stored is not None and key in stored.gains:
            added[key] = stored.gains[key]
            sources[key] = "tuned"
        else:
            sources[key] = "default"
    if stored is not None and added:
        sources["tuned"] = {"device": stored.device, "tuned_at": stored.tuned_at, "rule": stored.rule,
                            "test_file": stored.test_file}
    return added, sources

"""The session file layout, shared by the writer and the reader.

One HDF5 file per session (format ``kneeclinic-session``, version 1)::

    /                  attrs: format, format_version, created_by, h5py_version, hdf5_version,
                              participant, mode, started_at
    /meta              metadata as attributes (sub-groups for nested mappings),
                       plus attribute ``json``: the whole metadata as one JSON object
    /control/<column>  50 Hz control stream, one row per tick (see CONTROL_COLUMNS)
    /emg/raw_uv        (n, 2) raw EMG at 2000 Hz, microvolts
    /emg/rms_uv        (n, 2) EMG RMS at 100 Hz, microvolts
    /imu/angle_deg     (n,) raw knee angle samples at 100 Hz, degrees
    /events/time_s, /events/kind, /events/message   safety and session events
    /summary/json      uint8 bytes: UTF-8 JSON summary, empty until the session is closed

Every time-series dataset is chunked, resizable along time (maxshape None) and
carries ``units``, ``rate_hz`` (where meaningful) and ``description`` attributes.
Float datasets are filled with NaN, so rows that were allocated but never written
(a crash in the middle of a flush) are recognisable.

Why ``/summary/json`` is a dataset and not attributes: the file is in SWMR mode
while the session runs, and SWMR forbids creating attributes or objects then. The
summary dataset is created empty before SWMR starts and grown at close, which SWMR
allows. Reopening the file read-write after close to add attributes is not an
option: a live SWMR reader (the TUI, ``kneeclinic inspect``) holds a lock that
makes it fail, and a crash during that non-SWMR write would leave the file
flagged as open and unreadable without ``h5clear``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import date, datetime
from pathlib import PurePath
from typing import Any

import numpy as np

from kneeclinic.api import CONTROL_PERIOD_S, EMG_CHANNELS, EMG_RATE_HZ, IMU_RATE_HZ

FORMAT_NAME = "kneeclinic-session"
FORMAT_VERSION = 1

CONTROL_RATE_HZ: float = 1.0 / CONTROL_PERIOD_S
EMG_RMS_RATE_HZ: float = 100.0
"""RMS over 20-sample windows of the 2000 Hz EMG (SPEC section 3)."""

EVENT_KIND_BYTES = 32
EVENT_MESSAGE_BYTES = 1024
"""Events are fixed-length UTF-8 byte strings: SWMR cannot grow variable-length data safely."""

NON_FAULT_EVENT_KINDS: frozenset[str] = frozenset({"rearmed"})
"""Event kinds that are not safety trips (they do not count in ``safety_events``)."""


@dataclass(frozen=True)
class ColumnSpec:
    """One dataset: its name, per-row shape, dtype, units, rate and meaning."""

    name: str
    units: str
    description: str
    dtype: str = "f8"
    tail: tuple[int, ...] = ()
    required: bool = True
    default: float = math.nan
    """Value of an optional column in a tick that does not give it."""

    @property
    def fill(self) -> float | int:
        """HDF5 fill value: NaN for floats, -1 for integer codes (never a valid value)."""
        return math.nan if np.dtype(self.dtype).kind == "f" else -1


CONTROL_COLUMNS: tuple[ColumnSpec, ...] = (
    ColumnSpec("time_s", "s", "Tick time since the session start."),
    ColumnSpec("angle_deg", "deg", "Calibrated knee angle the controller saw (90 = hanging, 180 = extended)."),
    ColumnSpec("reference_deg", "deg", "Reference knee angle for this tick."),
    ColumnSpec("duty_command", "1", "Duty the controller asked for, in [-1, 1] (positive inflates: extension)."),
    ColumnSpec("duty_applied", "1", "Duty the safety supervisor let through to the plant, in [-1, 1]."),
    ColumnSpec(
        "emg_features",
        "1",
        "Normalised EMG features over this tick, columns "
        + " and ".join(EMG_CHANNELS)
        + " (0 = rest floor, 1 = maximal voluntary contraction).",
        tail=(2,),
    ),
    ColumnSpec("safety_state", "1", "Safety state: 0 = armed/running, 1 = safe state (-1 = not written).", dtype="i1"),
    ColumnSpec("controller_ms", "ms", "Controller compute time for this tick.", required=False),
    ColumnSpec(
        "tick_ms", "ms", "Whole tick compute time (sensors, EMG, controller, safety, recording).", required=False
    ),
    ColumnSpec(
        "deadline_slip_ms",
        "ms",
        "How late the tick started against the real-time schedule; 0 in fast simulation.",
        required=False,
        default=0.0,
    ),
    ColumnSpec("pressure_kpa", "kPa", "Actuator pressure; NaN where the plant does not measure it.", required=False),
)

EMG_RAW = ColumnSpec(
    "raw_uv", "uV", "Raw EMG, columns " + " and ".join(EMG_CHANNELS) + ", as delivered by the plant.", tail=(2,)
)
EMG_RMS = ColumnSpec("rms_uv", "uV", "EMG RMS over 20-sample windows of the band-passed signal.", tail=(2,))
IMU_ANGLE = ColumnSpec("angle_deg", "deg", "Raw (uncalibrated) knee angle samples from the IMUs.")

CHUNK_ROWS = {"control": 512, "emg_raw": 8192, "emg_rms": 1024, "imu": 1024, "events": 64}
"""Rows per chunk: a few seconds each, so a flush rewrites little and a file stays compact."""

DATASET_FILTERS: dict[str, Any] = {"fletcher32": True}
"""HDF5 filters on every time-series dataset (see the module docstring)."""

DEFAULT_RATES_HZ: dict[str, float] = {
    "control": CONTROL_RATE_HZ,
    "emg_raw": float(EMG_RATE_HZ),
    "emg_rms": EMG_RMS_RATE_HZ,
    "imu": float(IMU_RATE_HZ),
}


# ----------------------------------------------------------------------- metadata


def to_jsonable(value: Any, *, where: str = "metadata") -> Any:
    """Turn metadata into plain JSON types: mappings, lists, str, int, float, bool, None.

    datetimes and dates become ISO 8601 strings, paths strings, numpy scalars and
    arrays Python numbers and lists; anything else becomes ``str(value)`` so that an
    odd value in a plugin's ``describe()`` never prevents a session from starting.
    Mapping keys become strings.
    """
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, float)):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (datetime, date)):
        return value.isoformat()
    if isinstance(value, PurePath):
        return str(value)
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v, where=f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        items = sorted(value, key=repr) if isinstance(value, (set, frozenset)) else value
        return [to_jsonable(v, where=f"{where}[]") for v in items]
    return str(value)


def dumps_json(value: Any) -> str:
    """JSON text as stored in a file (NaN and infinities kept, as Python's json reads them back)."""
    return json.dumps(value, ensure_ascii=False, allow_nan=True, separators=(",", ":"))


def attribute_value(value: Any) -> Any | None:
    """The HDF5 attribute form of a JSON-able scalar or list, or None to leave it out.

    None becomes absent (the JSON copy keeps it as null). Homogeneous lists of
    numbers or strings become arrays; other lists are stored as JSON text.
    """
    if value is None:
        return None
    if isinstance(value, (bool, int, float, str)):
        if isinstance(value, int) and not isinstance(value, bool) and not (-(2**63) <= value < 2**63):
            return str(value)
        return value
    if isinstance(value, list):
        if value and all(isinstance(v, bool) for v in value):
            return np.array(value, dtype=bool)
        if value and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            try:
                return np.array(value, dtype=np.float64 if any(isinstance(v, float) for v in value) else np.int64)
            except OverflowError:
                return dumps_json(value)
        if value and all(isinstance(v, str) for v in value):
            return np.array(value, dtype=object)
        return dumps_json(value)
    return dumps_json(value)

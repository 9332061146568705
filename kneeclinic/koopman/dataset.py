"""Training data for a Koopman model: session files -> windows of N_b steps.

The state is the knee angle scaled by 1/20 (the paper's scaling, "to prevent gradient
explosion"); the inputs are the duty the plant actually received (``duty_applied``, in
[-1, 1]) and, for an EMG model, the two normalised EMG features delayed by ``delta``
ticks: ``u_k = [duty_k, s_{k-delta}]`` (the EMG leads muscle torque by about 200 ms).

A window starting at tick ``t`` holds the encoder inputs at ticks ``t .. t+N_b`` (N_b + 1
of them) and the inputs at ticks ``t .. t+N_b-1``: the model lifts the first encoder
input and rolls the linear dynamics N_b steps forward. Every tick a window touches
(including the history the encoder reads and the delayed EMG sample) must be armed
(``safety_state == 0``) and finite; ticks in the safe state are never part of a window.

The training/validation split is by whole session, never by overlapping windows.
"""

from __future__ import annotations

import hashlib
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from kneeclinic.store.reader import SessionFile, SessionFileError

ANGLE_SCALE_DEG: float = 20.0
"""Scaled state = angle in degrees / 20 (the paper's scaling)."""

REQUIRED_COLUMNS: tuple[str, ...] = ("angle_deg", "duty_applied", "emg_features", "safety_state")


class DatasetError(ValueError):
    """Session files cannot make a training set: missing, corrupt, wrong participant, too short.

    The message names the file (where one is at fault) and what is wrong.
    """


@dataclass(frozen=True)
class FeatureSpec:
    """What a window holds: horizon, EMG use and delay, and the encoder's input history.

    ``angle_history`` = number of angle samples the encoder sees (1 = the current angle
    only, the paper); ``duty_history`` = number of past duties it sees (0 in the paper).
    """

    horizon: int = 16
    delta: int = 10
    emg: bool = True
    angle_history: int = 1
    duty_history: int = 0

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon {self.horizon} must be at least 1")
        if self.delta < 0:
            raise ValueError(f"EMG delay {self.delta} must not be negative")
        if self.angle_history < 1:
            raise ValueError(f"angle_history {self.angle_history} must be at least 1")
        if self.duty_history < 0:
            raise ValueError(f"duty_history {self.duty_history} must not be negative")

    @property
    def n_inputs(self) -> int:
        """m: the duty, plus two EMG features for an EMG model."""
        return 3 if self.emg else 1

    @property
    def n_encoder_inputs(self) -> int:
        """Length of the encoder input vector: angle history, then duty history."""
        return self.angle_history + self.duty_history

    @property
    def lookback(self) -> int:
        """How many ticks before a window's first tick the window reads."""
        return max(self.angle_history - 1, self.duty_history, self.delta if self.emg else 0)


@dataclass(frozen=True)
class SessionData:
    """One collection session's columns, in model units, and where they came from."""

    path: Path
    participant: str
    mode: str
    sha256: str
    x: NDArray[np.float64]
    """Scaled angle (degrees / 20), per tick."""
    duty: NDArray[np.float64]
    emg: NDArray[np.float64]
    """(n, 2) normalised EMG features (extensor, flexor), not yet delayed."""
    usable: NDArray[np.bool_]
    """Armed (safety_state == 0) and every value finite."""

    @property
    def n_ticks(self) -> int:
        return int(self.x.shape[0])


@dataclass(frozen=True)
class Windows:
    """A stack of M windows: encoder inputs (M, N_b+1, n_enc), inputs (M, N_b, m)."""

    features: NDArray[np.float64]
    inputs: NDArray[np.float64]
    session: NDArray[np.int64]
    """Index of the session each window comes from (into the list it was built from)."""
    start: NDArray[np.int64]
    """Tick of each window's first encoder input."""

    @property
    def count(self) -> int:
        return int(self.features.shape[0])

    @property
    def angles_deg(self) -> NDArray[np.float64]:
        """Measured angle in degrees at ticks t .. t+N_b, shape (M, N_b+1)."""
        return self.features[:, :, 0] * ANGLE_SCALE_DEG

    def subset(self, keep: NDArray[np.bool_]) -> Windows:
        return Windows(self.features[keep], self.inputs[keep], self.session[keep], self.start[keep])


def file_sha256(path: Path) -> str:
    """SHA-256 of a file's bytes: the training-data provenance a model file records."""
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def load_session(path: str | os.PathLike[str], *, participant: str | None = None, spec: FeatureSpec | None = None) -> SessionData:
    """Read one collection session; raises :class:`DatasetError` naming the file on any problem.

    ``participant``: the ID the clinician says this data belongs to; a file of another
    participant is refused. ``spec``: when given, a file too short to give a single
    window under it is refused.
    """
    path = Path(path)
    try:
        with SessionFile.open(path) as session:
            meta = session.metadata
            control = session.control
    except SessionFileError as exc:
        raise DatasetError(str(exc)) from None
    missing = [name for name in REQUIRED_COLUMNS if name not in control]
    if missing:
        raise DatasetError(f"{path}: the control stream lacks {', '.join(missing)}")
    owner = str(meta.get("participant", ""))
    if participant is not None and owner != participant:
        raise DatasetError(f"{path}: this session belongs to participant '{owner}', not '{participant}'")
    emg = np.asarray(control["emg_features"], dtype=np.float64)
    if emg.ndim != 2 or emg.shape[1] != 2:
        raise DatasetError(f"{path}: emg_features has shape {emg.shape}, expected (n, 2)")
    angle = np.asarray(control["angle_deg"], dtype=np.float64)
    duty = np.asarray(control["duty_applied"], dtype=np.float64)
    armed = np.asarray(control["safety_state"]) == 0
    usable = armed & np.isfinite(angle) & np.isfinite(duty) & np.all(np.isfinite(emg), axis=1)
    data = SessionData(
        path=path,
        participant=owner,
        mode=str(meta.get("mode", "")),
        sha256=file_sha256(path),
        x=angle / ANGLE_SCALE_DEG,
        duty=duty,
        emg=emg,
        usable=usable,
    )
    if spec is not None and _window_starts(data, spec).size == 0:
        need = spec.lookback + spec.horizon + 1
        raise DatasetError(
            f"{path}: too short for training: {int(usable.sum())} usable (armed, finite) ticks of {data.n_ticks}, "
            f"and no run of {need} consecutive usable ticks (lookback {spec.lookback} + horizon {spec.horizon} + 1)"
        )
    return data


def load_sessions(
    paths: Sequence[str | os.PathLike[str]], *, participant: str | None = None, spec: FeatureSpec | None = None
) -> list[SessionData]:
    """Read several sessions of one participant (the first file's, unless ``participant`` is given)."""
    if not paths:
        raise DatasetError("no session files given")
    sessions: list[SessionData] = []
    seen: dict[str, Path] = {}
    for raw in paths:
        data = load_session(raw, participant=participant, spec=spec)
        if participant is None:
            participant = data.participant
        if data.sha256 in seen:
            raise DatasetError(f"{data.path}: the same session as {seen[data.sha256]} (given twice)")
        seen[data.sha256] = data.path
        sessions.append(data)
    return sessions


def _window_starts(data: SessionData, spec: FeatureSpec, stride: int = 1) -> NDArray[np.int64]:
    """Ticks t where a window (with its lookback) lies entirely on usable ticks."""
    span = spec.lookback + spec.horizon + 1
    n = data.n_ticks
    if n < span:
        return np.zeros(0, dtype=np.int64)
    bad = np.concatenate([[0], np.cumsum(~data.usable)])
    lo = np.arange(0, n - span + 1)
    ok = bad[lo + span] - bad[lo] == 0
    starts = lo[ok] + spec.lookback
    return starts[::stride].astype(np.int64) if stride > 1 else starts.astype(np.int64)


def encoder_features(data: SessionData, spec: FeatureSpec, ticks: NDArray[np.int64]) -> NDArray[np.float64]:
    """Encoder inputs at the given ticks: [x_k, x_{k-1}, ..., duty_{k-1}, duty_{k-2}, ...]."""
    columns = [data.x[ticks - lag] for lag in range(spec.angle_history)]
    columns += [data.duty[ticks - lag] for lag in range(1, spec.duty_history + 1)]
    return np.stack(columns, axis=-1)


def model_inputs(data: SessionData, spec: FeatureSpec, ticks: NDArray[np.int64]) -> NDArray[np.float64]:
    """Inputs at the given ticks: [duty_k] or [duty_k, emg_{k-delta} (2)]."""
    duty = data.duty[ticks][..., None]
    if not spec.emg:
        return duty
    return np.concatenate([duty, data.emg[ticks - spec.delta]], axis=-1)


def make_windows(sessions: Sequence[SessionData], spec: FeatureSpec, *, stride: int = 1, indices: Sequence[int] | None = None) -> Windows:
    """Every window (every ``stride``-th start) of the chosen sessions, stacked."""
    chosen = range(len(sessions)) if indices is None else indices
    feats: list[NDArray[np.float64]] = []
    inputs: list[NDArray[np.float64]] = []
    owner: list[NDArray[np.int64]] = []
    starts: list[NDArray[np.int64]] = []
    steps = np.arange(spec.horizon + 1)
    for i in chosen:
        data = sessions[i]
        t = _window_starts(data, spec, stride)
        if t.size == 0:
            continue
        ticks = t[:, None] + steps[None, :]
        feats.append(encoder_features(data, spec, ticks))
        inputs.append(model_inputs(data, spec, ticks[:, :-1]))
        owner.append(np.full(t.size, i, dtype=np.int64))
        starts.append(t)
    if not feats:
        return Windows(
            np.zeros((0, spec.horizon + 1, spec.n_encoder_inputs)),
            np.zeros((0, spec.horizon, spec.n_inputs)),
            np.zeros(0, dtype=np.int64),
            np.zeros(0, dtype=np.int64),
        )
    return Windows(np.concatenate(feats), np.concatenate(inputs), np.concatenate(owner), np.concatenate(starts))


def transition_pairs(sessions: Sequence[SessionData], spec: FeatureSpec, indices: Sequence[int]) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """One-step pairs (features_k, u_k, features_{k+1}) on usable ticks: what EDMDc fits."""
    one_step = FeatureSpec(horizon=1, delta=spec.delta, emg=spec.emg, angle_history=spec.angle_history, duty_history=spec.duty_history)
    w = make_windows(sessions, one_step, indices=indices)
    return w.features[:, 0], w.inputs[:, 0], w.features[:, 1]


def split_sessions(sessions: Sequence[SessionData], *, seed: int = 0, val_fraction: float = 0.2) -> tuple[list[int], list[int]]:
    """Training and validation session indices, split by whole session, stratified by mode.

    Each mode with at least two sessions gives ``round(val_fraction * n)`` (at least one)
    of them to validation, drawn with a seeded generator; if that leaves validation
    empty (for example one passive and one active session), the last session validates.
    """
    if len(sessions) < 2:
        raise DatasetError(
            f"need at least 2 session files to validate on a held-out session, got {len(sessions)}"
        )
    rng = np.random.default_rng(seed)
    val: list[int] = []
    for mode in sorted({s.mode for s in sessions}):
        members = [i for i, s in enumerate(sessions) if s.mode == mode]
        if len(members) < 2:
            continue
        k = max(1, int(math.floor(val_fraction * len(members) + 0.5)))
        val.extend(int(i) for i in rng.choice(members, size=k, replace=False))
    if not val:
        val = [len(sessions) - 1]
    val = sorted(val)
    train = [i for i in range(len(sessions)) if i not in val]
    return train, val


__all__ = [
    "ANGLE_SCALE_DEG",
    "DatasetError",
    "FeatureSpec",
    "SessionData",
    "Windows",
    "encoder_features",
    "file_sha256",
    "load_session",
    "load_sessions",
    "make_windows",
    "model_inputs",
    "split_sessions",
    "transition_pairs",
]

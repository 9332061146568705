"""Participant IDs and where a participant's data lives under the data folder.

Participant IDs are pseudonymous and become folder names, so they are checked
against a strict whitelist (``[A-Za-z0-9_-]{1,32}``, ASCII only) *before* any path
is built from them: no separator, no ``.``/``..``, no unicode look-alikes, no
newline, nothing that could name a place outside the data folder.

Layout (everything for one participant sits in one folder)::

    <data_dir>/participants/<pid>/calibration.json
    <data_dir>/participants/<pid>/sessions/20261212T193000Z_passive_pid.h5
    <data_dir>/participants/<pid>/models/

Participants live under ``participants/`` rather than directly in the data folder so
that an ID can never collide with the data folder's own entries (``plugins/``).
"""

from __future__ import annotations

import re
from datetime import datetime, timezone
from pathlib import Path

__all__ = [
    "PARTICIPANT_ID_PATTERN",
    "InvalidParticipantId",
    "validate_participant_id",
    "DataLayout",
    "slug",
]

PARTICIPANT_ID_PATTERN: str = r"[A-Za-z0-9_-]{1,32}"
"""The accepted participant IDs (SPEC section 5): 1 to 32 ASCII letters, digits, '_' or '-'."""

_PARTICIPANT_ID_RE = re.compile(PARTICIPANT_ID_PATTERN, re.ASCII)
_SLUG_BAD_RE = re.compile(r"[^A-Za-z0-9_-]+", re.ASCII)
_SLUG_MAX = 40


class InvalidParticipantId(ValueError):
    """A participant ID is not a pseudonymous ``[A-Za-z0-9_-]{1,32}`` string; the message quotes it."""


def validate_participant_id(pid: object) -> str:
    """Return ``pid`` unchanged if it is an acceptable participant ID, else raise.

    ``re.fullmatch`` with an explicit ASCII class is used on purpose: ``\\d`` would
    accept non-ASCII digits, and ``$`` would accept a trailing newline.
    """
    if not isinstance(pid, str):
        raise InvalidParticipantId(
            f"participant ID must be a string of 1-32 characters from A-Z a-z 0-9 _ -, got {type(pid).__name__} {pid!r}"
        )
    if _PARTICIPANT_ID_RE.fullmatch(pid) is None:
        if not pid:
            reason = "it is empty"
        elif len(pid) > 32:
            reason = f"it has {len(pid)} characters (at most 32)"
        else:
            bad = sorted({c for c in pid if not (c.isascii() and (c.isalnum() or c in "_-"))})
            reason = "it contains " + ", ".join(repr(c) for c in bad)
        raise InvalidParticipantId(
            f"invalid participant ID {pid!r}: {reason}; use 1-32 characters from A-Z a-z 0-9 _ - "
            "(pseudonymous IDs only)"
        )
    return pid


def slug(text: str, *, what: str = "name") -> str:
    """Make a plugin or mode name safe for a file name: runs of other characters become '-'.

    Raises ValueError when nothing usable is left (an empty or all-symbol name).
    """
    cleaned = _SLUG_BAD_RE.sub("-", str(text)).strip("-")[:_SLUG_MAX]
    if not cleaned:
        raise ValueError(f"cannot build a file name from {what} {text!r}")
    return cleaned


def _utc_stamp(started: datetime) -> str:
    if started.tzinfo is None or started.utcoffset() is None:
        raise ValueError(f"session start time must carry a time zone, got naive {started.isoformat()}")
    return started.astimezone(timezone.utc).strftime("%Y%m%dT%H%M%SZ")


class DataLayout:
    """Where participants' calibrations, sessions and models go under one data folder.

    Every method validates the participant ID first, so a bad ID raises
    :class:`InvalidParticipantId` before any path exists. Nothing here creates
    folders; writers create what they need (``SessionWriter.create`` makes the
    session folder).
    """

    PARTICIPANTS = "participants"
    SESSIONS = "sessions"
    MODELS = "models"
    CALIBRATION = "calibration.json"
    SESSION_SUFFIX = ".h5"

    def __init__(self, data_dir: str | Path) -> None:
        self.data_dir = Path(data_dir).expanduser()

    def __repr__(self) -> str:
        return f"DataLayout({str(self.data_dir)!r})"

    @property
    def participants_dir(self) -> Path:
        """The folder holding one sub-folder per participant."""
        return self.data_dir / self.PARTICIPANTS

    def participant_dir(self, pid: str) -> Path:
        """``<data_dir>/participants/<pid>``."""
        return self.participants_dir / validate_participant_id(pid)

    def sessions_dir(self, pid: str) -> Path:
        """``<data_dir>/participants/<pid>/sessions``: one HDF5 file per session."""
        return self.participant_dir(pid) / self.SESSIONS

    def models_dir(self, pid: str) -> Path:
        """``<data_dir>/participants/<pid>/models``: trained Koopman models."""
        return self.participant_dir(pid) / self.MODELS

    def calibration_path(self, pid: str) -> Path:
        """``<data_dir>/participants/<pid>/calibration.json``: the participant's latest calibration."""
        return self.participant_dir(pid) / self.CALIBRATION

    def participants(self) -> list[str]:
        """The IDs that have a folder here (sorted); folders with invalid names are ignored."""
        if not self.participants_dir.is_dir():
            return []
        return sorted(
            p.name for p in self.participants_dir.iterdir() if p.is_dir() and _PARTICIPANT_ID_RE.fullmatch(p.name)
        )

    def session_files(self, pid: str) -> list[Path]:
        """The participant's session files, oldest first (names start with the UTC start time)."""
        folder = self.sessions_dir(pid)
        if not folder.is_dir():
            return []
        return sorted(p for p in folder.iterdir() if p.suffix == self.SESSION_SUFFIX and p.is_file())

    def session_name(self, mode: str, controller: str, started: datetime, attempt: int = 1) -> str:
        """The file name for a session: ``<UTC start>_<mode>_<controller>[-N].h5``."""
        stem = f"{_utc_stamp(started)}_{slug(mode, what='mode')}_{slug(controller, what='controller')}"
        if attempt > 1:
            stem += f"-{attempt}"
        return stem + self.SESSION_SUFFIX

    def new_session_path(
        self, pid: str, mode: str, controller: str, started: datetime, *, directory: Path | None = None
    ) -> Path:
        """A session file path that does not exist yet, for example ``20261212T193000Z_passive_pid.h5``.

        When that name is taken (two sessions started within one second) a suffix
        ``-2``, ``-3``, ... is added. The check is advisory: another process could
        take the name before it is created, which is why ``SessionWriter.create``
        creates exclusively and :func:`kneeclinic.store.open_new_session` retries.
        ``directory`` replaces the participant's sessions folder (``run --out DIR``).
        """
        folder = self.sessions_dir(pid) if directory is None else Path(directory)
        attempt = 1
        while True:
            path = folder / self.session_name(mode, controller, started, attempt)
            if not path.exists():
                return path
            attempt += 1

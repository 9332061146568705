"""The HDF5 session store: participant folders, crash-safe session writing, reading back.

- :mod:`kneeclinic.store.ids`: participant ID validation and the data folder layout;
- :mod:`kneeclinic.store.session_file`: :class:`SessionWriter`, one file per session,
  written while the session runs (HDF5 SWMR, flushed at least once a second);
- :mod:`kneeclinic.store.reader`: :class:`SessionFile`, :func:`summarise` and
  :func:`format_inspection` (``kneeclinic inspect FILE``);
- :mod:`kneeclinic.store.schema`: the file layout both sides share.
"""

from kneeclinic.store.ids import (
    PARTICIPANT_ID_PATTERN,
    DataLayout,
    InvalidParticipantId,
    validate_participant_id,
)
from kneeclinic.store.reader import Event, SessionFile, SessionFileError, format_inspection, summarise
from kneeclinic.store.schema import FORMAT_NAME, FORMAT_VERSION
from kneeclinic.store.session_file import SessionWriteError, SessionWriter, open_new_session

__all__ = [
    "PARTICIPANT_ID_PATTERN",
    "DataLayout",
    "InvalidParticipantId",
    "validate_participant_id",
    "SessionWriter",
    "SessionWriteError",
    "open_new_session",
    "SessionFile",
    "SessionFileError",
    "Event",
    "summarise",
    "format_inspection",
    "FORMAT_NAME",
    "FORMAT_VERSION",
]

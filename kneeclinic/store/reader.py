"""Reading session files: finished, still being written, or left behind by a crash.

Files are opened with HDF5 SWMR reading (``swmr=True``), which is what makes a file
readable while its writer appends to it and after its writer was killed (such a
file stays flagged "open for write", which a plain open refuses). Every problem a
file can have (missing, not HDF5, truncated, not a session file, a damaged
dataset) raises :class:`SessionFileError` naming the file and what is wrong.

The control columns can differ in length by one block in a file whose writer died
in the middle of a flush; the reader cuts them to their common length and drops
trailing rows that were allocated but never written (NaN time).
"""

from __future__ import annotations

import ctypes
import json
import math
import os
import time
from collections.abc import Iterator, Mapping
from functools import cached_property
from pathlib import Path
from types import TracebackType
from typing import Any, NamedTuple

import h5py
import numpy as np
from numpy.typing import NDArray

from kneeclinic.store.schema import (
    CONTROL_COLUMNS,
    CONTROL_RATE_HZ,
    FORMAT_NAME,
    FORMAT_VERSION,
    NON_FAULT_EVENT_KINDS,
)

__all__ = ["SessionFile", "SessionFileError", "Event", "summarise", "summarise_session", "format_inspection"]


class SessionFileError(ValueError):
    """A session file is missing, corrupt, truncated, not HDF5 or not a session file.

    The message names the file and what is wrong; ``path`` holds the file.
    """

    def __init__(self, path: str | os.PathLike[str], problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class Event(NamedTuple):
    """One recorded event: session time, short kind, message."""

    time_s: float
    kind: str
    message: str


HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"

SWMR_METADATA_READ_ATTEMPTS = 16
"""How often a SWMR reader re-reads metadata whose checksum fails before giving up.

A live reader needs a few retries (the writer may be rewriting that metadata at
that moment), but HDF5's default (100, with exponentially growing sleeps) makes a
damaged file hang the reader for hours; 16 attempts wait at most about 65 ms.
"""


def _superblock_eof(head: bytes) -> int | None:
    """The end-of-file address a version 2/3 superblock records, or None when unknown.

    Used to detect a truncated file that HDF5's SWMR reading does not check (it
    reads zeros past the real end instead).
    """
    if len(head) < 12 or not head.startswith(HDF5_SIGNATURE) or head[8] not in (2, 3):
        return None
    size = head[9]
    if size not in (2, 4, 8) or len(head) < 12 + 3 * size:
        return None
    base = int.from_bytes(head[12 : 12 + size], "little")
    eof = int.from_bytes(head[12 + 2 * size : 12 + 3 * size], "little")
    return base + eof


def _flagged_open_for_write(head: bytes) -> bool:
    """Whether a version 2/3 superblock says a writer has the file open (or had, and crashed)."""
    return len(head) >= 12 and head.startswith(HDF5_SIGNATURE) and head[8] in (2, 3) and head[11] != 0


def _check_not_truncated(path: Path) -> None:
    """Raise SessionFileError when the file is shorter than its superblock says.

    A live writer can make the two disagree for an instant while it flushes, so a
    shortfall is confirmed over a few tenths of a second before it is reported.
    """
    for attempt in range(4):
        with path.open("rb") as handle:
            head = handle.read(64)
            size = os.fstat(handle.fileno()).st_size
        eof = _superblock_eof(head)
        if eof is None or size >= eof:
            return
        if attempt < 3:
            time.sleep(0.1)
    raise SessionFileError(path, f"the HDF5 file is truncated: it has {size} bytes, its superblock says {eof}")


def _set_read_attempts(fapl: Any, attempts: int) -> bool:
    """Limit SWMR metadata read attempts through the HDF5 C API (h5py does not expose it)."""
    try:
        lib = ctypes.CDLL(h5py.h5f.__file__)  # dlsym also searches the libhdf5 it links to
        func = lib.H5Pset_metadata_read_attempts
        func.argtypes = [ctypes.c_int64, ctypes.c_uint]
        func.restype = ctypes.c_int
        return bool(func(fapl.id, attempts) >= 0)
    except (OSError, AttributeError):
        return False


def _open_swmr(path: Path, *, locking: bool = True) -> h5py.File:
    """Open for SWMR reading with bounded metadata retries (plain h5py ``swmr=True`` as fallback)."""
    fapl = h5py.h5p.create(h5py.h5p.FILE_ACCESS)
    fapl.set_fclose_degree(h5py.h5f.CLOSE_STRONG)
    if not locking:
        fapl.set_file_locking(False, True)
    if not _set_read_attempts(fapl, SWMR_METADATA_READ_ATTEMPTS):
        return h5py.File(path, "r", swmr=True, locking=locking)
    fid = h5py.h5f.open(os.fsencode(path), h5py.h5f.ACC_RDONLY | h5py.h5f.ACC_SWMR_READ, fapl=fapl)
    return h5py.File(fid)


def _open_h5(path: Path) -> h5py.File:
    """Open an HDF5 file for reading, whatever state its writer left it in.

    A cleanly closed file opens normally (HDF5 itself then checks for truncation).
    A file that a SWMR writer still has open, or that was left by a crashed
    writer, is flagged "open for write" and refuses a normal open: it is opened
    for SWMR reading, after checking its length against its superblock. Network
    file systems without locks get one more try with locking off.
    """
    try:
        with path.open("rb") as handle:
            head = handle.read(len(HDF5_SIGNATURE))
    except OSError as exc:
        raise SessionFileError(path, f"cannot read the file: {exc.strerror or exc}") from None
    if head != HDF5_SIGNATURE:
        h5py_sees_hdf5 = False
        try:
            h5py_sees_hdf5 = h5py.is_hdf5(path)  # an HDF5 file behind a user block
        except Exception:
            pass
        if not h5py_sees_hdf5:
            what = "an empty file" if not head else "no HDF5 signature: another format, or damaged at the start"
            raise SessionFileError(path, f"not an HDF5 file ({what})")
    try:
        return h5py.File(path, "r")
    except Exception as exc:  # h5py raises OSError, RuntimeError or ValueError by HDF5 error class
        text = str(exc)
    if "truncated" in text:
        with path.open("rb") as handle:
            flagged = _flagged_open_for_write(handle.read(64))
        if not flagged:
            raise SessionFileError(path, f"the HDF5 file is truncated ({text})")
        # A live writer may be between writing the superblock and extending the
        # file: look again before calling it truncated.
    elif "signature" in text or "superblock" in text:
        raise SessionFileError(path, f"not a readable HDF5 file (damaged superblock: {text})")
    _check_not_truncated(path)
    errors = [text]
    for locking in (True, False):
        try:
            return _open_swmr(path, locking=locking)
        except Exception as exc:
            errors.append(str(exc))
            if "lock" not in str(exc):
                break
    raise SessionFileError(path, f"cannot open as HDF5: {errors[-1]}")


def _text(value: Any) -> str:
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.ndarray) and value.shape == ():
        return _text(value.item())
    return str(value)


class SessionFile:
    """A session file opened for reading; use as a context manager or call :meth:`close`.

    The metadata and structure are checked when it is opened; the arrays are read
    on first access and then cached, so a file being written is seen as it was at
    that moment (open it again to see more).
    """

    def __init__(self, path: Path, h5: h5py.File) -> None:
        """Internal: use :meth:`open`."""
        self.path = path
        self._h5 = h5
        self._check()

    @classmethod
    def open(cls, path: str | os.PathLike[str]) -> SessionFile:
        """Open ``path``; raises :class:`SessionFileError` if it is not a readable session file."""
        path = Path(path)
        if not path.exists():
            raise SessionFileError(path, "no such file")
        if path.is_dir():
            raise SessionFileError(path, "is a folder, not a session file")
        h5 = _open_h5(path)
        try:
            return cls(path, h5)
        except BaseException:
            h5.close()
            raise

    def close(self) -> None:
        """Release the HDF5 file (cached arrays stay usable); closing twice is harmless."""
        try:
            self._h5.close()
        except Exception:
            pass

    def __enter__(self) -> SessionFile:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<SessionFile {str(self.path)!r}>"

    # --------------------------------------------------------------- checking

    def _fail(self, problem: str) -> SessionFileError:
        return SessionFileError(self.path, problem)

    def _check(self) -> None:
        try:
            attrs = self._h5.attrs
            fmt = _text(attrs["format"]) if "format" in attrs else None
            if fmt != FORMAT_NAME:
                raise self._fail(
                    "not a kneeclinic session file (the root attribute 'format' is "
                    + ("missing" if fmt is None else f"{fmt!r}")
                    + f", expected {FORMAT_NAME!r})"
                )
            version = int(attrs.get("format_version", -1))
            if version < 1 or version > FORMAT_VERSION:
                raise self._fail(
                    f"session file format version {version} is not supported "
                    f"(this kneeclinic reads 1..{FORMAT_VERSION})"
                )
            for group in ("meta", "control", "emg", "imu", "events", "summary"):
                if group not in self._h5 or not isinstance(self._h5[group], h5py.Group):
                    raise self._fail(f"damaged session file: group '/{group}' is missing")
            for spec in CONTROL_COLUMNS:
                if spec.required and spec.name not in self._h5["control"]:
                    raise self._fail(f"damaged session file: dataset '/control/{spec.name}' is missing")
        except SessionFileError:
            raise
        except Exception as exc:
            raise self._fail(f"damaged session file: {exc}") from None

    def _read(self, name: str) -> NDArray[Any]:
        """One dataset, refreshed to its current length, wrapped in SessionFileError on damage."""
        if not self._h5.id.valid:
            raise self._fail("the session file was closed before this part was read; open it again")
        try:
            ds = self._h5[name]
            if not isinstance(ds, h5py.Dataset):
                raise self._fail(f"damaged session file: '/{name}' is not a dataset")
            try:
                ds.refresh()
            except Exception:
                pass  # not in SWMR mode: the size is already current
            return np.asarray(ds[()])
        except SessionFileError:
            raise
        except KeyError:
            raise self._fail(f"damaged session file: dataset '/{name}' is missing") from None
        except Exception as exc:
            raise self._fail(f"damaged session file: cannot read '/{name}': {exc}") from None

    # ------------------------------------------------------------------- data

    @cached_property
    def metadata(self) -> dict[str, Any]:
        """The metadata the session was started with (from the root ``metadata_json`` attribute)."""
        attrs = self._h5.attrs
        if "metadata_json" in attrs:
            try:
                value = json.loads(_text(attrs["metadata_json"]))
            except (json.JSONDecodeError, OSError) as exc:
                raise self._fail(f"damaged session file: metadata JSON is invalid ({exc})") from None
            if not isinstance(value, dict):
                raise self._fail("damaged session file: metadata JSON is not an object")
            return value
        return _group_to_dict(self._h5["meta"])

    @cached_property
    def control(self) -> dict[str, NDArray[Any]]:
        """The 50 Hz control stream: column name -> array, all of the same length."""
        group = self._h5["control"]
        columns = {name: self._read(f"control/{name}") for name in group}
        if not columns:
            return {}
        n = min(a.shape[0] for a in columns.values())
        time_s = columns.get("time_s")
        if time_s is not None:
            while n > 0 and not math.isfinite(float(time_s[n - 1])):
                n -= 1  # allocated by a flush cut short, never written
        return {name: a[:n] for name, a in columns.items()}

    @cached_property
    def emg_raw(self) -> NDArray[np.float64]:
        """Raw EMG, shape (n, 2), microvolts, at ``rate_hz('emg/raw_uv')`` (2000 Hz)."""
        return self._read("emg/raw_uv")

    @cached_property
    def emg_rms(self) -> NDArray[np.float64]:
        """EMG RMS, shape (k, 2), microvolts, at 100 Hz."""
        return self._read("emg/rms_uv")

    @cached_property
    def imu(self) -> NDArray[np.float64]:
        """Raw IMU knee angle samples, shape (m,), degrees, at 100 Hz."""
        return self._read("imu/angle_deg")

    @cached_property
    def events(self) -> list[Event]:
        """The recorded events, in order."""
        t = self._read("events/time_s")
        kinds = self._read("events/kind")
        messages = self._read("events/message")
        n = min(len(t), len(kinds), len(messages))
        return [Event(float(t[i]), _text(kinds[i]), _text(messages[i])) for i in range(n)]

    @cached_property
    def summary(self) -> dict[str, Any] | None:
        """The summary written at close, or None if the session did not end cleanly (a crash)."""
        data = self._read("summary/json")
        if data.size == 0:
            return None
        if not data.any():
            return None  # sized but not yet written: the writer is closing this very moment
        try:
            value = json.loads(bytes(data.astype(np.uint8)).decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise self._fail(f"damaged session file: the summary is not valid JSON ({exc})") from None
        if not isinstance(value, dict):
            raise self._fail("damaged session file: the summary is not a JSON object")
        return value

    @property
    def completed(self) -> bool:
        """True only when the session was closed with a summary saying it completed."""
        return bool(self.summary is not None and self.summary.get("completed") is True)

    @property
    def n_ticks(self) -> int:
        """Rows in the control stream."""
        return int(self.control["time_s"].shape[0]) if "time_s" in self.control else 0

    def attrs(self, name: str) -> dict[str, Any]:
        """The attributes of a dataset or group (``'control/angle_deg'``, ``'/'``), as plain values."""
        try:
            obj = self._h5[name]
        except KeyError:
            raise self._fail(f"no object '/{name.lstrip('/')}' in the file") from None
        return {key: _plain(value) for key, value in obj.attrs.items()}

    def rate_hz(self, name: str) -> float | None:
        """The ``rate_hz`` attribute of a dataset, or None."""
        value = self.attrs(name).get("rate_hz")
        return None if value is None else float(value)

    def datasets(self) -> Iterator[tuple[str, h5py.Dataset]]:
        """Every dataset in the file with its path (for inspection), in file order."""
        found: list[tuple[str, h5py.Dataset]] = []

        def visit(name: str, obj: Any) -> None:
            if isinstance(obj, h5py.Dataset):
                found.append((name, obj))

        self._h5.visititems(visit)
        for name, ds in found:
            try:
                ds.refresh()
            except Exception:
                pass
        yield from found


def _plain(value: Any) -> Any:
    """An attribute value as a plain Python value."""
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return [_plain(v) for v in value.tolist()] if value.dtype.kind in "OS" else value.tolist()
    return value


def _group_to_dict(group: h5py.Group) -> dict[str, Any]:
    """Metadata rebuilt from ``/meta`` attributes (used only when the JSON copy is absent)."""
    out: dict[str, Any] = {key: _plain(value) for key, value in group.attrs.items()}
    for key, obj in group.items():
        if isinstance(obj, h5py.Group):
            out[key] = _group_to_dict(obj)
    return out


# -------------------------------------------------------------------- summaries


def _name_of(value: Any) -> str | None:
    """A metadata entry's name: the entry itself when a string, else its ``name`` (or ``label``) field."""
    if value is None:
        return None
    if isinstance(value, Mapping):
        name = value.get("name", value.get("label"))
        return None if name is None else str(name)
    return str(value)


def _rmse_from_control(control: Mapping[str, NDArray[Any]]) -> float:
    """RMSE of angle against reference over armed ticks (safety_state 0) with finite values."""
    if "angle_deg" not in control or "reference_deg" not in control:
        return math.nan
    error = control["angle_deg"] - control["reference_deg"]
    keep = np.isfinite(error)
    if "safety_state" in control:
        keep &= control["safety_state"] == 0
    return float(np.sqrt(np.mean(error[keep] ** 2))) if keep.any() else math.nan


def _duration_from_control(control: Mapping[str, NDArray[Any]], rate_hz: float) -> float:
    time_s = control.get("time_s")
    if time_s is None or time_s.size == 0:
        return 0.0
    return float(time_s[-1] - time_s[0]) + 1.0 / rate_hz


def _finite_or_none(value: Any) -> float | None:
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def summarise(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The key facts of one session file, from its summary or, after a crash, from its data.

    Keys: file, participant, mode, controller, model, protocol, plant, started_at,
    duration_s, rmse_deg, n_ticks, events, safety_events, completed, and
    tick_ms_p50 / tick_ms_p99 (the controller's compute time). ``rmse_deg`` and
    ``duration_s`` come from the summary when the session completed, else they are
    computed from the control stream (RMSE over armed ticks); likewise the tick
    percentiles. A figure that cannot be computed (or is NaN) is None.
    """
    with SessionFile.open(path) as session:
        return summarise_session(session)


def summarise_session(session: SessionFile) -> dict[str, Any]:
    """:func:`summarise` for a file already open (to read more of it without opening it twice)."""
    meta = session.metadata
    control = session.control
    events = session.events
    summary = session.summary or {}
    rate = session.rate_hz("control") or CONTROL_RATE_HZ
    controller_ms = control.get("controller_ms", np.empty(0))
    finite_ms = controller_ms[np.isfinite(controller_ms)] if controller_ms.size else controller_ms
    model = meta.get("model")
    result: dict[str, Any] = {
        "file": str(session.path),
        "participant": meta.get("participant"),
        "mode": meta.get("mode"),
        "controller": _name_of(meta.get("controller")),
        "model": _name_of(model) if model is not None else None,
        "protocol": _name_of(meta.get("protocol")),
        "plant": _name_of(meta.get("plant")),
        "started_at": meta.get("started_at"),
        "duration_s": _finite_or_none(summary.get("duration_s"))
        if "duration_s" in summary
        else _duration_from_control(control, rate),
        "rmse_deg": _finite_or_none(summary["rmse_deg"])
        if "rmse_deg" in summary
        else _finite_or_none(_rmse_from_control(control)),
        "n_ticks": session.n_ticks,
        "events": len(events),
        "safety_events": sum(1 for e in events if e.kind not in NON_FAULT_EVENT_KINDS),
        "completed": session.completed,
    }
    for key, q in (("tick_ms_p50", 50), ("tick_ms_p99", 99)):
        if key in summary:
            result[key] = _finite_or_none(summary[key])
        else:
            result[key] = float(np.percentile(finite_ms, q)) if finite_ms.size else None
    return result


def _fmt_value(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, (dict, list)):
        return json.dumps(value, ensure_ascii=False)
    return str(value)


def _fmt_mapping(mapping: Mapping[str, Any], indent: str) -> list[str]:
    lines: list[str] = []
    for key, value in mapping.items():
        if isinstance(value, Mapping) and value:
            lines.append(f"{indent}{key}:")
            lines.extend(_fmt_mapping(value, indent + "  "))
        else:
            lines.append(f"{indent}{key}: {_fmt_value(value)}")
    return lines


def format_inspection(path: str | os.PathLike[str], *, max_events: int = 20) -> str:
    """Human-readable description of a session file, for ``kneeclinic inspect FILE``.

    Shows the status (completed, or incomplete with the likely cause), the key
    figures, the metadata, every dataset with its shape, units and rate, the
    summary and the first ``max_events`` events. Raises SessionFileError.
    """
    with SessionFile.open(path) as session:
        facts = summarise_session(session)
        lines = [f"Session file {session.path}"]
        root = session.attrs("/")
        lines.append(
            f"  format {root.get('format')} v{root.get('format_version')}, written by {root.get('created_by')} "
            f"(h5py {root.get('h5py_version')}, HDF5 {root.get('hdf5_version')})"
        )
        if facts["completed"]:
            status = "completed"
        elif session.summary is not None:
            status = "closed early (summary says not completed)"
        else:
            status = "INCOMPLETE: no summary (still being written, or the session crashed)"
        lines.append(f"  status: {status}")
        lines.append("")
        lines.append("Key figures")
        for key in ("participant", "mode", "controller", "model", "protocol", "plant", "started_at",
                    "duration_s", "rmse_deg", "n_ticks", "events", "safety_events", "tick_ms_p50", "tick_ms_p99"):
            value = facts[key]
            if key == "rmse_deg" and value is not None and "rmse_deg" not in (session.summary or {}):
                lines.append(f"  {key}: {_fmt_value(value)} (computed from the data)")
            else:
                lines.append(f"  {key}: {'-' if value is None else _fmt_value(value)}")
        lines.append("")
        lines.append("Metadata")
        lines.extend(_fmt_mapping(session.metadata, "  ") or ["  (none)"])
        lines.append("")
        lines.append("Datasets")
        for name, ds in session.datasets():
            attrs = ds.attrs
            units = _text(attrs["units"]) if "units" in attrs else ""
            rate = f" @ {float(attrs['rate_hz']):g} Hz" if "rate_hz" in attrs else ""
            unit_text = f" [{units}]" if units else ""
            lines.append(f"  /{name:<26} {str(ds.shape):<14} {ds.dtype}{unit_text}{rate}")
        lines.append("")
        lines.append("Summary")
        if session.summary is None:
            lines.append("  (none)")
        else:
            lines.extend(_fmt_mapping(session.summary, "  "))
        lines.append("")
        events = session.events
        lines.append(f"Events ({len(events)})")
        for event in events[:max_events]:
            lines.append(f"  {event.time_s:9.2f} s  {event.kind:<20} {event.message}")
        if len(events) > max_events:
            lines.append(f"  ... and {len(events) - max_events} more")
        if not events:
            lines.append("  (none)")
        return "\n".join(lines) + "\n"

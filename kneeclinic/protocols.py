"""Protocol files: named reference trajectories, stored as TOML (SPEC section 8).

A protocol file names a protocol kind (a plugin) and gives its parameters::

    [protocol]
    name = "sine-0.20hz-90-120"         # optional; when given, must equal the file's stem
    kind = "sine"
    description = "The paper's data-collection and evaluation trajectory."

    [parameters]
    frequency_hz = 0.20
    min_deg = 90.0
    max_deg = 120.0

A protocol is referred to by name (the file's stem, looked up in the given search
folders, then among the built-ins shipped in the ``kneeclinic_protocols`` package, the
repository's ``protocols/`` folder) or by path (anything containing a path separator or
ending in ``.toml``). Every error is a :class:`kneeclinic.api.ProtocolError` whose
message starts with the file and names the field, so the CLI can print it as it is.
"""

from __future__ import annotations

import copy
import importlib.resources
import os
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kneeclinic.api import PluginError, ProtocolError, Reference
from kneeclinic.plugins import PluginRegistry, UnknownPluginError

__all__ = [
    "BUILTIN_PACKAGE",
    "ProtocolInfo",
    "builtin_protocols_dir",
    "is_protocol_path",
    "list_protocols",
    "find_protocol",
    "load_protocol",
    "load_protocol_file",
]

BUILTIN_PACKAGE = "kneeclinic_protocols"
SUFFIX = ".toml"
_TOP_LEVEL_KEYS = ("protocol", "parameters")
_PROTOCOL_KEYS = ("name", "kind", "description")


@dataclass(frozen=True)
class ProtocolInfo:
    """One protocol file as listed (its header only; parameters are checked on load).

    ``error`` is set, and ``kind``/``description`` may be empty, when the file cannot be
    read or its ``[protocol]`` table is malformed: listing never fails on one bad file.
    """

    name: str
    kind: str
    description: str
    path: Path
    error: str | None = None


def builtin_protocols_dir() -> Path:
    """The folder of the protocols shipped with kneeclinic (the installed ``kneeclinic_protocols``)."""
    return Path(str(importlib.resources.files(BUILTIN_PACKAGE)))


def is_protocol_path(name_or_path: str) -> bool:
    """True when the string is meant as a file path rather than a protocol name."""
    return "/" in name_or_path or os.sep in name_or_path or name_or_path.endswith(SUFFIX)


def _folders(search_dirs: Sequence[Path | str], include_builtin: bool) -> list[Path]:
    folders = [Path(d).expanduser() for d in search_dirs]
    if include_builtin:
        folders.append(builtin_protocols_dir())
    return folders


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise ProtocolError(f"{path}: no such protocol file") from None
    except IsADirectoryError:
        raise ProtocolError(f"{path}: is a folder, not a protocol file") from None
    except OSError as exc:
        raise ProtocolError(f"{path}: cannot read the file: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProtocolError(f"{path}: TOML syntax error: {exc}") from None


def _header(data: Mapping[str, Any], path: Path) -> tuple[str, str, str, Mapping[str, Any]]:
    """Validate the file's structure; returns (name, kind, description, parameters)."""
    unknown = sorted(set(data) - set(_TOP_LEVEL_KEYS))
    if unknown:
        raise ProtocolError(
            f"{path}: unknown top-level key(s) {', '.join(repr(k) for k in unknown)} "
            f"(a protocol file holds only [protocol] and [parameters])"
        )
    if "protocol" not in data:
        raise ProtocolError(f"{path}: missing the [protocol] table (with kind = \"...\")")
    protocol = data["protocol"]
    if not isinstance(protocol, Mapping):
        raise ProtocolError(f"{path}: protocol: must be a table, got {type(protocol).__name__}")
    unknown = sorted(set(protocol) - set(_PROTOCOL_KEYS))
    if unknown:
        raise ProtocolError(
            f"{path}: protocol.{unknown[0]}: unknown key in [protocol] (known: {', '.join(_PROTOCOL_KEYS)})"
        )
    for key in _PROTOCOL_KEYS:
        if key in protocol and not isinstance(protocol[key], str):
            raise ProtocolError(f"{path}: protocol.{key}: must be a string, got {protocol[key]!r}")
    if "kind" not in protocol or not protocol["kind"]:
        raise ProtocolError(f"{path}: protocol.kind: required but missing")
    name = protocol.get("name", path.stem)
    if name != path.stem:
        raise ProtocolError(
            f"{path}: protocol.name: {name!r} does not match the file name {path.name!r}; "
            f"a protocol is known by its file name, so rename the file to {name}{SUFFIX} or fix the name"
        )
    parameters = data.get("parameters", {})
    if not isinstance(parameters, Mapping):
        raise ProtocolError(f"{path}: parameters: must be a table, got {type(parameters).__name__}")
    return name, protocol["kind"], protocol.get("description", ""), parameters


def list_protocols(search_dirs: Sequence[Path | str] = (), *, include_builtin: bool = True) -> list[ProtocolInfo]:
    """Every protocol reachable by name, sorted by name.

    The search folders come first, then the built-ins; a name found earlier hides the same
    name later, exactly as :func:`load_protocol` resolves it. Missing folders are skipped.
    """
    found: dict[str, ProtocolInfo] = {}
    for folder in _folders(search_dirs, include_builtin):
        if not folder.is_dir():
            continue
        for path in sorted(folder.glob(f"*{SUFFIX}")):
            if path.stem in found:
                continue
            try:
                name, kind, description, _ = _header(_read_toml(path), path)
                found[path.stem] = ProtocolInfo(name=name, kind=kind, description=description, path=path)
            except ProtocolError as exc:
                found[path.stem] = ProtocolInfo(name=path.stem, kind="", description="", path=path, error=str(exc))
    return [found[name] for name in sorted(found)]


def find_protocol(name: str, search_dirs: Sequence[Path | str] = (), *, include_builtin: bool = True) -> Path:
    """The file of the protocol called ``name``; ProtocolError listing the available names if none."""
    if not name or is_protocol_path(name):
        raise ProtocolError(f"{name!r} is not a protocol name (a name has no '/' and no {SUFFIX} suffix)")
    for folder in _folders(search_dirs, include_builtin):
        candidate = folder / f"{name}{SUFFIX}"
        if candidate.is_file():
            return candidate
    available = ", ".join(info.name for info in list_protocols(search_dirs, include_builtin=include_builtin)) or "none"
    searched = ", ".join(str(f) for f in _folders(search_dirs, include_builtin))
    raise ProtocolError(f"unknown protocol {name!r} (available: {available}; searched {searched})")


def load_protocol_file(path: Path | str, registry: PluginRegistry) -> Reference:
    """Read, validate and build the protocol in ``path``."""
    path = Path(path).expanduser()
    name, kind, _description, parameters = _header(_read_toml(path), path)
    try:
        registration = registry.get("protocol-kind", kind)
    except UnknownPluginError as exc:
        raise ProtocolError(f"{path}: protocol.kind: {exc}") from None
    try:
        reference = registry.make_reference(kind, parameters)
    except ProtocolError as exc:
        raise ProtocolError(f"{path}: {exc}") from exc
    except Exception as exc:  # a broken plugin is reported with its source, never fatal
        what = "returned the wrong type" if type(exc) is PluginError else f"failed with {type(exc).__name__}"
        raise ProtocolError(
            f"{path}: protocol.kind: the protocol kind {kind!r} ({registration.source}) {what}: {exc}"
        ) from exc
    reference.name = name
    reference.kind = kind
    reference.params = copy.deepcopy(dict(parameters))
    return reference


def load_protocol(
    name_or_path: str,
    registry: PluginRegistry,
    search_dirs: Sequence[Path | str] = (),
) -> Reference:
    """The Reference of a protocol given by name (search folders, then built-ins) or by path.

    The result has ``.name`` (the file's stem), ``.kind`` and ``.params`` (a copy of the
    ``[parameters]`` table) set, for recording in session files.
    """
    if is_protocol_path(name_or_path):
        return load_protocol_file(Path(name_or_path), registry)
    return load_protocol_file(find_protocol(name_or_path, search_dirs), registry)

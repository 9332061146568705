"""Participant IDs are validated before any path is built, and paths never leave the data folder."""

from __future__ import annotations

import string
from datetime import datetime, timedelta, timezone
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kneeclinic.store import DataLayout, InvalidParticipantId, validate_participant_id
from kneeclinic.store.ids import slug

ALLOWED = string.ascii_letters + string.digits + "_-"
STARTED = datetime(2026, 12, 12, 19, 30, 0, tzinfo=timezone.utc)
DETERMINISTIC = settings(derandomize=True, database=None, max_examples=300,
                         suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.mark.parametrize("pid", ["P1", "D0", "a", "x" * 32, "p_01-b", "-", "_", "ABC123", "0"])
def test_valid_ids_are_returned_unchanged(pid: str) -> None:
    assert validate_participant_id(pid) == pid


@pytest.mark.parametrize(
    "pid",
    [
        "",
        "x" * 33,
        ".",
        "..",
        "../P1",
        "P1/..",
        "a/b",
        "a\\b",
        "P1\n",
        "\nP1",
        "P 1",
        "P1.",
        "p\x00",
        "\u0661\u0662",  # Arabic-Indic digits: \d would match them
        "P\u00e9",  # e acute
        "\uff30\uff11",  # fullwidth P1
        "P1\t",
        "~",
        "$HOME",
        "C:",
    ],
)
def test_invalid_ids_are_refused_with_the_id_quoted(pid: str) -> None:
    with pytest.raises(InvalidParticipantId) as info:
        validate_participant_id(pid)
    assert repr(pid) in str(info.value)
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize("pid", [None, 1, b"P1", ["P1"]])
def test_non_strings_are_refused(pid: object) -> None:
    with pytest.raises(InvalidParticipantId):
        validate_participant_id(pid)


def test_messages_say_what_is_wrong() -> None:
    with pytest.raises(InvalidParticipantId, match="empty"):
        validate_participant_id("")
    with pytest.raises(InvalidParticipantId, match="33 characters"):
        validate_participant_id("a" * 33)
    with pytest.raises(InvalidParticipantId, match=r"'/'"):
        validate_participant_id("a/b")


@DETERMINISTIC
@given(st.text(max_size=40))
def test_any_text_is_accepted_exactly_when_it_matches_the_whitelist(pid: str) -> None:
    expected = 1 <= len(pid) <= 32 and all(c in ALLOWED for c in pid)
    try:
        validate_participant_id(pid)
        accepted = True
    except InvalidParticipantId:
        accepted = False
    assert accepted == expected


@DETERMINISTIC
@given(st.one_of(st.text(alphabet=ALLOWED, min_size=1, max_size=32), st.text(max_size=34)))
def test_no_accepted_id_yields_a_path_outside_the_data_folder(tmp_path: Path, pid: str) -> None:
    layout = DataLayout(tmp_path / "data")
    try:
        validate_participant_id(pid)
    except InvalidParticipantId:
        for build in (layout.participant_dir, layout.sessions_dir, layout.models_dir, layout.calibration_path):
            with pytest.raises(InvalidParticipantId):
                build(pid)
        with pytest.raises(InvalidParticipantId):
            layout.new_session_path(pid, "passive", "pid", STARTED)
        return
    root = layout.data_dir.resolve()
    participant = layout.participant_dir(pid)
    assert participant.name == pid
    assert participant.parent == layout.participants_dir
    paths = [
        participant,
        layout.sessions_dir(pid),
        layout.models_dir(pid),
        layout.calibration_path(pid),
        layout.new_session_path(pid, "passive", "pid", STARTED),
    ]
    for path in paths:
        assert path.resolve().is_relative_to(root / "participants" / pid), path


def test_layout_paths(tmp_path: Path) -> None:
    layout = DataLayout(tmp_path)
    assert layout.participant_dir("P1") == tmp_path / "participants" / "P1"
    assert layout.sessions_dir("P1") == tmp_path / "participants" / "P1" / "sessions"
    assert layout.models_dir("P1") == tmp_path / "participants" / "P1" / "models"
    assert layout.calibration_path("P1") == tmp_path / "participants" / "P1" / "calibration.json"


def test_new_session_path_is_named_by_utc_start_mode_and_controller(tmp_path: Path) -> None:
    layout = DataLayout(tmp_path)
    path = layout.new_session_path("P1", "passive", "pid", STARTED)
    assert path == layout.sessions_dir("P1") / "20261212T193000Z_passive_pid.h5"
    local = STARTED.astimezone(timezone(timedelta(hours=-5)))
    assert layout.new_session_path("P1", "passive", "pid", local) == path
    assert not path.parent.exists()  # computing a path creates nothing


def test_new_session_path_never_returns_an_existing_file(tmp_path: Path) -> None:
    layout = DataLayout(tmp_path)
    folder = layout.sessions_dir("P1")
    folder.mkdir(parents=True)
    names = []
    for _ in range(4):
        path = layout.new_session_path("P1", "active", "kmpc", STARTED)
        assert not path.exists()
        path.write_bytes(b"taken")
        names.append(path.name)
    assert names == [
        "20261212T193000Z_active_kmpc.h5",
        "20261212T193000Z_active_kmpc-2.h5",
        "20261212T193000Z_active_kmpc-3.h5",
        "20261212T193000Z_active_kmpc-4.h5",
    ]
    assert layout.session_files("P1") == sorted(folder.iterdir())


def test_new_session_path_refuses_naive_times_and_cleans_plugin_names(tmp_path: Path) -> None:
    layout = DataLayout(tmp_path)
    with pytest.raises(ValueError, match="time zone"):
        layout.new_session_path("P1", "passive", "pid", datetime(2026, 1, 1))
    path = layout.new_session_path("P1", "passive", "../my ctrl.v2", STARTED)
    assert path.name == "20261212T193000Z_passive_my-ctrl-v2.h5"
    assert path.parent == layout.sessions_dir("P1")
    with pytest.raises(ValueError):
        slug("///")


def test_participants_lists_only_valid_folders(tmp_path: Path) -> None:
    layout = DataLayout(tmp_path)
    assert layout.participants() == []
    for name in ("P2", "P1", "bad name"):
        (layout.participants_dir / name).mkdir(parents=True)
    assert layout.participants() == ["P1", "P2"]

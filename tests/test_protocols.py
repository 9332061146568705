"""Protocol files and the built-in protocol kinds (sine, multisine, ramp-hold, min-jerk)."""

from __future__ import annotations

import importlib.metadata
import math
import textwrap
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import kneeclinic_plugins.protocol_kinds as protocol_kinds
from kneeclinic.api import DEVICE_RANGE_DEG, ProtocolError, Reference
from kneeclinic.plugins import PluginRegistry, load_plugins
from kneeclinic.protocols import (
    ProtocolInfo,
    builtin_protocols_dir,
    find_protocol,
    is_protocol_path,
    list_protocols,
    load_protocol,
)

KINDS = {"sine", "multisine", "ramp-hold", "min-jerk"}
PAPER_SINES = {
    "sine-0.16hz-90-120": (0.16, 90.0, 120.0),
    "sine-0.20hz-90-120": (0.20, 90.0, 120.0),
    "sine-0.25hz-90-120": (0.25, 90.0, 120.0),
    "sine-0.20hz-90-125": (0.20, 90.0, 125.0),
    "sine-0.20hz-90-130": (0.20, 90.0, 130.0),
}
LOW, HIGH = DEVICE_RANGE_DEG


def _entry_point_registered() -> bool:
    return any(ep.value == "kneeclinic_plugins.protocol_kinds" for ep in importlib.metadata.entry_points(group="kneeclinic"))


@pytest.fixture(scope="module")
def registry() -> PluginRegistry:
    """The real plugin loader: through the entry point once the package is installed."""
    if _entry_point_registered():
        reg = load_plugins()
    else:  # pragma: no cover - only before `pip install -e .`
        reg = load_plugins(entry_points=False, extra_modules=[protocol_kinds])
    assert not [e for e in reg.errors if "protocol_kinds" in e.source], reg.errors
    return reg


def _write(folder: Path, name: str, text: str) -> Path:
    path = folder / f"{name}.toml"
    path.write_text(textwrap.dedent(text))
    return path


def _make(registry: PluginRegistry, kind: str, params: Mapping[str, Any]) -> Reference:
    return registry.make_reference(kind, params)


# --------------------------------------------------------------------- the loader


def test_protocol_kinds_load_through_the_entry_point(registry: PluginRegistry) -> None:
    assert _entry_point_registered(), "run `pip install -e .` so the entry point is registered"
    assert KINDS <= set(registry.names("protocol-kind"))
    for kind in KINDS:
        reg = registry.get("protocol-kind", kind)
        assert reg.source.startswith("entry point kneeclinic_plugins.protocol_kinds")
        assert reg.description


def test_builtin_dir_is_the_installed_package() -> None:
    folder = builtin_protocols_dir()
    assert folder.is_dir() and (folder / "__init__.py").is_file()
    assert {p.stem for p in folder.glob("*.toml")} >= set(PAPER_SINES)


def test_every_shipped_protocol_loads(registry: PluginRegistry) -> None:
    infos = list_protocols()
    names = {info.name for info in infos}
    assert set(PAPER_SINES) <= names
    assert {"multisine-90-120", "ramp-hold-90-120", "min-jerk-90-125"} <= names
    assert {info.kind for info in infos} == KINDS
    t = np.arange(-1.0, 120.0, 0.02)
    for info in infos:
        assert info.error is None, info.error
        assert info.description
        reference = load_protocol(info.name, registry)
        assert reference.name == info.name and reference.kind == info.kind
        assert isinstance(reference.params, dict) and reference.params
        angles = reference.angle_deg(t)
        assert angles.shape == t.shape and np.all(np.isfinite(angles))
        assert np.all((angles >= LOW) & (angles <= HIGH))
        assert angles[0] == pytest.approx(90.0)  # every shipped protocol starts near the hanging leg
        # loading by path gives the same reference
        np.testing.assert_array_equal(load_protocol(str(info.path), registry).angle_deg(t), angles)


@pytest.mark.parametrize(("name", "expected"), sorted(PAPER_SINES.items()))
def test_paper_sines(registry: PluginRegistry, name: str, expected: tuple[float, float, float]) -> None:
    frequency, low, high = expected
    reference = load_protocol(name, registry)
    assert reference.params == {"frequency_hz": frequency, "min_deg": low, "max_deg": high}
    assert reference.duration_s is None
    period = 1.0 / frequency
    assert float(reference.angle_deg(0.0)) == pytest.approx(low)
    assert float(reference.angle_deg(period / 2)) == pytest.approx(high)
    assert float(reference.angle_deg(period / 4)) == pytest.approx((low + high) / 2)
    assert float(reference.angle_deg(-3.0)) == pytest.approx(low)
    t = np.linspace(0.0, 60.0, 3001)
    np.testing.assert_allclose(reference.angle_deg(t + period), reference.angle_deg(t), atol=1e-9)
    # the dominant frequency of one minute sampled at 50 Hz
    samples = reference.angle_deg(np.arange(0.0, 100.0, 0.02))
    spectrum = np.abs(np.fft.rfft(samples - samples.mean()))
    assert np.fft.rfftfreq(samples.size, 0.02)[np.argmax(spectrum)] == pytest.approx(frequency, abs=0.011)
    # it rises from rest: zero velocity at the start, increasing over the first half period
    first_half = reference.angle_deg(np.linspace(0.0, period / 2, 200))
    assert np.all(np.diff(first_half) > 0)


# ---------------------------------------------------------------------------- kinds


def test_sine_with_cycles_has_a_duration_and_holds(registry: PluginRegistry) -> None:
    reference = _make(registry, "sine", {"frequency_hz": 0.5, "min_deg": 95.0, "max_deg": 115.0, "cycles": 3})
    assert reference.duration_s == pytest.approx(6.0)
    np.testing.assert_allclose(reference.angle_deg([6.0, 7.0, 1e6]), 95.0)
    # the sampled default of the contract agrees with the kind's exact bounds
    assert reference.bounds_deg() == pytest.approx((95.0, 115.0))
    assert Reference.bounds_deg(reference) == pytest.approx((95.0, 115.0))


def test_angle_is_vectorised_and_order_independent(registry: PluginRegistry) -> None:
    rng = np.random.default_rng(0)
    t = rng.uniform(-10.0, 200.0, size=(7, 11))
    for info in list_protocols():
        reference = load_protocol(info.name, registry)
        grid = reference.angle_deg(t)
        assert grid.shape == t.shape
        singles = np.array([float(reference.angle_deg(v)) for v in t.ravel()[::-1]])[::-1]
        np.testing.assert_allclose(grid.ravel(), singles, rtol=0, atol=1e-9)  # SIMD cos may differ by an ulp
        assert np.ndim(reference.angle_deg(1.5)) == 0


def test_multisine_starts_at_its_lowest_point_and_stays_in_its_envelope(registry: PluginRegistry) -> None:
    reference = load_protocol("multisine-90-120", registry)
    assert float(reference.angle_deg(0.0)) == pytest.approx(90.0)
    angles = reference.angle_deg(np.arange(0.0, 300.0, 0.01))
    assert angles.min() >= 90.0 - 1e-12 and angles.max() <= 120.0 + 1e-12
    assert angles.max() > 115.0  # the components do add up


def test_multisine_phase_is_in_degrees(registry: PluginRegistry) -> None:
    reference = _make(
        registry, "multisine", {"mid_deg": 110.0, "components": [{"frequency_hz": 0.25, "amplitude_deg": 10.0, "phase_deg": 90.0}]}
    )
    # mid - a cos(2 pi f t + 90 deg) = mid + a sin(2 pi f t): starts at mid
    assert float(reference.angle_deg(0.0)) == pytest.approx(110.0)
    assert float(reference.angle_deg(1.0)) == pytest.approx(120.0)


def test_ramp_hold_ramps_linearly_and_holds(registry: PluginRegistry) -> None:
    reference = load_protocol("ramp-hold-90-120", registry)
    assert reference.duration_s == pytest.approx(64.0)
    # step 1: ramp 90 -> 105 over 0-3 s, hold 3-8 s; step 2: ramp to 120 over 8-11 s, hold 11-16 s
    assert float(reference.angle_deg(1.5)) == pytest.approx(97.5)
    np.testing.assert_allclose(reference.angle_deg(np.linspace(3.0, 8.0, 50)), 105.0)
    np.testing.assert_allclose(reference.angle_deg(np.linspace(11.0, 16.0, 50)), 120.0)
    np.testing.assert_allclose(reference.angle_deg(np.linspace(27.0, 32.0, 50)), 90.0)
    # repeats with a 32 s period, then holds after the 64 s duration
    t = np.linspace(0.0, 32.0, 400)
    np.testing.assert_allclose(reference.angle_deg(t + 32.0), reference.angle_deg(t), atol=1e-9)
    np.testing.assert_allclose(reference.angle_deg([-5.0, 64.0, 100.0]), 90.0)


def test_ramp_hold_without_repeat_holds_the_last_angle(registry: PluginRegistry) -> None:
    reference = _make(
        registry,
        "ramp-hold",
        {"start_deg": 90.0, "steps": [{"angle_deg": 110.0, "ramp_s": 2.0, "hold_s": 0.0}, {"angle_deg": 130.0, "ramp_s": 4.0, "hold_s": 3.0}]},
    )
    assert reference.duration_s == pytest.approx(9.0)
    assert float(reference.angle_deg(2.0)) == pytest.approx(110.0)
    assert float(reference.angle_deg(4.0)) == pytest.approx(120.0)
    np.testing.assert_allclose(reference.angle_deg([6.0, 9.0, 50.0]), 130.0)


def test_ramp_hold_duration_can_extend_one_pass(registry: PluginRegistry) -> None:
    reference = _make(
        registry, "ramp-hold", {"start_deg": 100.0, "duration_s": 30.0, "steps": [{"angle_deg": 120.0, "ramp_s": 2.0, "hold_s": 1.0}]}
    )
    assert reference.duration_s == 30.0
    assert float(reference.angle_deg(25.0)) == pytest.approx(120.0)


def _derivatives(reference: Reference, t: float, h: float = 1e-4) -> tuple[float, float]:
    a = reference.angle_deg(np.array([t - h, t, t + h]))
    return (a[2] - a[0]) / (2 * h), (a[2] - 2 * a[1] + a[0]) / h**2


def test_min_jerk_hits_targets_with_zero_velocity_and_acceleration(registry: PluginRegistry) -> None:
    reference = load_protocol("min-jerk-90-125", registry)
    move, dwell = 2.5, 1.5
    assert reference.duration_s is None
    np.testing.assert_allclose(reference.angle_deg(np.linspace(0.0, dwell, 30)), 90.0)  # dwell at the first target
    arrive = dwell + move
    assert float(reference.angle_deg(arrive)) == pytest.approx(125.0)
    np.testing.assert_allclose(reference.angle_deg(np.linspace(arrive, arrive + dwell, 30)), 125.0)
    assert float(reference.angle_deg(2 * arrive)) == pytest.approx(90.0)  # back to the first
    for boundary in (dwell, arrive, arrive + dwell, 2 * arrive):
        velocity, acceleration = _derivatives(reference, boundary)
        assert abs(velocity) < 1e-3, boundary
        assert abs(acceleration) < 0.05, boundary
    # halfway through a move: the midpoint at the peak speed 1.875 x the mean speed
    middle = dwell + move / 2
    assert float(reference.angle_deg(middle)) == pytest.approx(107.5)
    velocity, acceleration = _derivatives(reference, middle)
    assert velocity == pytest.approx(1.875 * 35.0 / move, rel=1e-6)
    assert abs(acceleration) < 1e-3
    # monotonic during the move
    assert np.all(np.diff(reference.angle_deg(np.linspace(dwell, arrive, 300))) > 0)


def test_min_jerk_cycles_and_several_targets(registry: PluginRegistry) -> None:
    reference = _make(registry, "min-jerk", {"targets_deg": [90.0, 110.0, 100.0], "move_s": 2.0, "dwell_s": 0.0, "cycles": 2})
    assert reference.duration_s == pytest.approx(12.0)
    np.testing.assert_allclose(reference.angle_deg([0.0, 2.0, 4.0, 6.0, 8.0, 12.0, 20.0]), [90, 110, 100, 90, 110, 90, 90], atol=1e-9)


# ------------------------------------------------------------------------ lookups


def test_search_dirs_come_before_builtins(tmp_path: Path, registry: PluginRegistry) -> None:
    _write(
        tmp_path,
        "sine-0.20hz-90-120",
        """
        [protocol]
        kind = "sine"
        description = "a local override"
        [parameters]
        frequency_hz = 0.1
        min_deg = 90.0
        max_deg = 100.0
        """,
    )
    reference = load_protocol("sine-0.20hz-90-120", registry, [tmp_path])
    assert reference.params["frequency_hz"] == 0.1
    infos = {info.name: info for info in list_protocols([tmp_path])}
    assert infos["sine-0.20hz-90-120"].description == "a local override"
    assert set(PAPER_SINES) <= set(infos)
    assert load_protocol("sine-0.20hz-90-120", registry).params["frequency_hz"] == 0.2
    assert find_protocol("sine-0.16hz-90-120", [tmp_path]).parent == builtin_protocols_dir()


def test_missing_search_dir_is_skipped(tmp_path: Path, registry: PluginRegistry) -> None:
    assert load_protocol("sine-0.20hz-90-120", registry, [tmp_path / "absent"]).kind == "sine"


def test_unknown_name_lists_the_available_ones(registry: PluginRegistry) -> None:
    with pytest.raises(ProtocolError, match=r"unknown protocol 'sine-0\.3hz'.*available: .*sine-0\.20hz-90-120"):
        load_protocol("sine-0.3hz", registry)


def test_relative_toml_path_is_read_directly(tmp_path: Path, registry: PluginRegistry, monkeypatch: pytest.MonkeyPatch) -> None:
    _write(
        tmp_path,
        "mine",
        """
        [protocol]
        kind = "min-jerk"
        [parameters]
        targets_deg = [95.0, 105.0]
        move_s = 2.0
        dwell_s = 1.0
        """,
    )
    monkeypatch.chdir(tmp_path)
    assert is_protocol_path("mine.toml") and is_protocol_path("./mine") and not is_protocol_path("mine")
    reference = load_protocol("mine.toml", registry)
    assert (reference.name, reference.kind) == ("mine", "min-jerk")


def test_listing_reports_a_broken_file_without_failing(tmp_path: Path) -> None:
    (tmp_path / "broken.toml").write_text("[protocol\nkind = 'sine'\n")
    infos = {info.name: info for info in list_protocols([tmp_path], include_builtin=False)}
    assert list(infos) == ["broken"]
    assert infos["broken"].error is not None and "TOML syntax error" in infos["broken"].error
    assert isinstance(infos["broken"], ProtocolInfo)


def test_reference_params_are_a_copy(tmp_path: Path, registry: PluginRegistry) -> None:
    reference = load_protocol("multisine-90-120", registry)
    reference.params["components"][0]["amplitude_deg"] = 1000.0
    assert load_protocol("multisine-90-120", registry).params["components"][0]["amplitude_deg"] == 9.0


# -------------------------------------------------------------------- bad files


def _expect_error(path: Path, registry: PluginRegistry, *fragments: str) -> str:
    with pytest.raises(ProtocolError) as info:
        load_protocol(str(path), registry)
    message = str(info.value)
    assert message.startswith(str(path)), message
    for fragment in fragments:
        assert fragment in message, (fragment, message)
    return message


def test_missing_file(tmp_path: Path, registry: PluginRegistry) -> None:
    _expect_error(tmp_path / "absent.toml", registry, "no such protocol file")


def test_folder_instead_of_file(tmp_path: Path, registry: PluginRegistry) -> None:
    folder = tmp_path / "folder.toml"
    folder.mkdir()
    _expect_error(folder, registry, "is a folder")


def test_not_utf8(tmp_path: Path, registry: PluginRegistry) -> None:
    path = tmp_path / "latin.toml"
    path.write_bytes(b"[protocol]\nkind = \"sine\"\ndescription = \"caf\xe9\"\n")
    _expect_error(path, registry, "not UTF-8")


def test_toml_syntax_error_names_the_line(tmp_path: Path, registry: PluginRegistry) -> None:
    path = _write(tmp_path, "syntax", '[protocol]\nkind = "sine"\nname = \n')
    _expect_error(path, registry, "TOML syntax error", "line 3")


HEADER_CASES: list[tuple[str, str, tuple[str, ...]]] = [
    ("no-protocol", "[parameters]\nfrequency_hz = 0.2\n", ("missing the [protocol] table",)),
    ("protocol-not-table", 'protocol = "sine"\n', ("protocol: must be a table",)),
    ("no-kind", '[protocol]\ndescription = "x"\n', ("protocol.kind", "required")),
    ("empty-kind", '[protocol]\nkind = ""\n', ("protocol.kind", "required")),
    ("kind-not-string", "[protocol]\nkind = 3\n", ("protocol.kind", "must be a string")),
    ("unknown-kind", '[protocol]\nkind = "square"\n', ("protocol.kind", "'square'", "min-jerk, multisine, ramp-hold, sine")),
    ("unknown-top", '[protocol]\nkind = "sine"\n[extra]\na = 1\n', ("unknown top-level key", "'extra'")),
    ("unknown-protocol-key", '[protocol]\nkind = "sine"\nauthor = "me"\n', ("protocol.author", "unknown key")),
    ("name-mismatch", '[protocol]\nname = "other"\nkind = "sine"\n', ("protocol.name", "'other'", "name-mismatch.toml")),
    ("description-not-string", '[protocol]\nkind = "sine"\ndescription = 1\n', ("protocol.description",)),
    ("parameters-not-table", '[protocol]\nkind = "sine"\nparameters = 3\n', ("unknown key",)),
    ("parameters-scalar", 'parameters = 3\n[protocol]\nkind = "sine"\n', ("parameters: must be a table",)),
    ("no-parameters", '[protocol]\nkind = "sine"\n', ("parameters.frequency_hz", "required")),
]


@pytest.mark.parametrize(("name", "text", "fragments"), HEADER_CASES, ids=[c[0] for c in HEADER_CASES])
def test_bad_header(tmp_path: Path, registry: PluginRegistry, name: str, text: str, fragments: tuple[str, ...]) -> None:
    _expect_error(_write(tmp_path, name, text), registry, *fragments)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return value if value in ("inf", "nan", "-inf") else f'"{value}"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)


def _protocol_text(kind: str, params: Mapping[str, Any]) -> str:
    lines = ["[protocol]", f'kind = "{kind}"', "[parameters]"]
    tables: list[str] = []
    for key, value in params.items():
        if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            for item in value:
                tables.append(f"[[parameters.{key}]]")
                tables.extend(f"{k} = {_toml_value(v)}" for k, v in item.items())
        else:
            lines.append(f"{key} = {_toml_value(value)}")
    return "\n".join(lines + tables) + "\n"


SINE = {"frequency_hz": 0.2, "min_deg": 90.0, "max_deg": 120.0}
MULTI = {"mid_deg": 110.0, "components": [{"frequency_hz": 0.1, "amplitude_deg": 10.0}, {"frequency_hz": 0.3, "amplitude_deg": 5.0}]}
STEPS = [{"angle_deg": 110.0, "ramp_s": 2.0, "hold_s": 3.0}, {"angle_deg": 90.0, "ramp_s": 2.0, "hold_s": 3.0}]
RAMP = {"start_deg": 90.0, "steps": STEPS}
JERK = {"targets_deg": [90.0, 120.0], "move_s": 2.0, "dwell_s": 1.0}


def _with(base: Mapping[str, Any], **changes: Any) -> dict[str, Any]:
    out = {k: v for k, v in base.items() if k not in changes or changes[k] is not None}
    out.update({k: v for k, v in changes.items() if v is not None})
    return out


def _drop(base: Mapping[str, Any], key: str) -> dict[str, Any]:
    return {k: v for k, v in base.items() if k != key}


def _component(**changes: Any) -> dict[str, Any]:
    return _with({"frequency_hz": 0.1, "amplitude_deg": 5.0}, **changes)


def _step(**changes: Any) -> dict[str, Any]:
    return _with({"angle_deg": 110.0, "ramp_s": 2.0, "hold_s": 1.0}, **changes)


PARAMETER_CASES: list[tuple[str, str, dict[str, Any], tuple[str, ...]]] = [
    # sine
    ("sine-missing-frequency", "sine", _drop(SINE, "frequency_hz"), ("parameters.frequency_hz", "required")),
    ("sine-zero-frequency", "sine", _with(SINE, frequency_hz=0.0), ("parameters.frequency_hz", "greater than 0")),
    ("sine-negative-frequency", "sine", _with(SINE, frequency_hz=-0.2), ("parameters.frequency_hz",)),
    ("sine-high-frequency", "sine", _with(SINE, frequency_hz=5.0), ("parameters.frequency_hz", "at most 2")),
    ("sine-string-frequency", "sine", _with(SINE, frequency_hz="0.2"), ("parameters.frequency_hz", "must be a number")),
    ("sine-bool-frequency", "sine", _with(SINE, frequency_hz=True), ("parameters.frequency_hz", "must be a number")),
    ("sine-inf-max", "sine", _with(SINE, max_deg="inf"), ("parameters.max_deg", "finite")),
    ("sine-nan-min", "sine", _with(SINE, min_deg="nan"), ("parameters.min_deg", "finite")),
    ("sine-min-below-range", "sine", _with(SINE, min_deg=70.0), ("parameters.min_deg", "outside the device range 80-160")),
    ("sine-max-above-range", "sine", _with(SINE, max_deg=170.0), ("parameters.max_deg", "outside the device range")),
    ("sine-max-below-min", "sine", _with(SINE, max_deg=90.0), ("parameters.max_deg", "greater than min_deg")),
    ("sine-missing-max", "sine", _drop(SINE, "max_deg"), ("parameters.max_deg", "required")),
    ("sine-unknown-key", "sine", _with(SINE, frequncy_hz=0.2), ("parameters", "'frequncy_hz'", "known:")),
    ("sine-zero-cycles", "sine", _with(SINE, cycles=0), ("parameters.cycles", "greater than 0")),
    ("sine-too-fast", "sine", _with(SINE, frequency_hz=1.5, min_deg=80.0, max_deg=160.0), ("parameters.frequency_hz", "deg/s")),
    # multisine
    ("multi-missing-mid", "multisine", _drop(MULTI, "mid_deg"), ("parameters.mid_deg", "required")),
    ("multi-mid-out-of-range", "multisine", _with(MULTI, mid_deg=170.0), ("parameters.mid_deg", "device range")),
    ("multi-no-components", "multisine", _drop(MULTI, "components"), ("parameters.components", "required")),
    ("multi-empty-components", "multisine", _with(MULTI, components=[]), ("parameters.components", "at least 1")),
    ("multi-components-not-list", "multisine", _with(MULTI, components=3), ("parameters.components", "must be a list")),
    ("multi-component-not-table", "multisine", _with(MULTI, components=[1.0]), ("parameters.components[0]", "must be a table")),
    (
        "multi-missing-amplitude",
        "multisine",
        _with(MULTI, components=[_component(), _component(amplitude_deg=None)]),
        ("parameters.components[1].amplitude_deg", "required"),
    ),
    (
        "multi-zero-frequency",
        "multisine",
        _with(MULTI, components=[_component(frequency_hz=0.0)]),
        ("parameters.components[0].frequency_hz", "greater than 0"),
    ),
    (
        "multi-negative-amplitude",
        "multisine",
        _with(MULTI, components=[_component(amplitude_deg=-3.0)]),
        ("parameters.components[0].amplitude_deg",),
    ),
    (
        "multi-unknown-component-key",
        "multisine",
        _with(MULTI, components=[_component(offset_deg=3.0)]),
        ("parameters.components[0]", "'offset_deg'"),
    ),
    (
        "multi-too-large",
        "multisine",
        _with(MULTI, mid_deg=100.0, components=[_component(amplitude_deg=15.0), _component(amplitude_deg=10.0)]),
        ("parameters.components", "75-125", "device range"),
    ),
    (
        "multi-too-fast",
        "multisine",
        _with(MULTI, components=[_component(frequency_hz=1.9, amplitude_deg=20.0)]),
        ("parameters.components", "deg/s"),
    ),
    # ramp-hold
    ("ramp-missing-start", "ramp-hold", _drop(RAMP, "start_deg"), ("parameters.start_deg", "required")),
    ("ramp-missing-steps", "ramp-hold", _drop(RAMP, "steps"), ("parameters.steps", "required")),
    ("ramp-zero-ramp", "ramp-hold", _with(RAMP, steps=[_step(), _step(ramp_s=0.0)]), ("parameters.steps[1].ramp_s", "greater than 0")),
    ("ramp-negative-hold", "ramp-hold", _with(RAMP, steps=[_step(hold_s=-1.0)]), ("parameters.steps[0].hold_s", "at least 0")),
    ("ramp-angle-out-of-range", "ramp-hold", _with(RAMP, steps=[_step(), _step(angle_deg=165.0)]), ("parameters.steps[1].angle_deg", "device range")),
    ("ramp-missing-hold", "ramp-hold", _with(RAMP, steps=[_step(hold_s=None)]), ("parameters.steps[0].hold_s", "required")),
    ("ramp-unknown-step-key", "ramp-hold", _with(RAMP, steps=[_step(speed=3)]), ("parameters.steps[0]", "'speed'")),
    ("ramp-too-fast", "ramp-hold", _with(RAMP, steps=[_step(angle_deg=150.0, ramp_s=0.5)]), ("parameters.steps[0].ramp_s", "deg/s")),
    ("ramp-repeat-open", "ramp-hold", _with(RAMP, steps=[_step()], repeat=True), ("parameters.repeat", "must end where it starts")),
    ("ramp-repeat-not-bool", "ramp-hold", _with(RAMP, repeat="yes"), ("parameters.repeat", "true or false")),
    ("ramp-zero-duration", "ramp-hold", _with(RAMP, duration_s=0.0), ("parameters.duration_s", "greater than 0")),
    # min-jerk
    ("jerk-one-target", "min-jerk", _with(JERK, targets_deg=[100.0]), ("parameters.targets_deg", "at least 2")),
    ("jerk-targets-not-list", "min-jerk", _with(JERK, targets_deg=100.0), ("parameters.targets_deg", "must be a list")),
    ("jerk-target-out-of-range", "min-jerk", _with(JERK, targets_deg=[90.0, 75.0]), ("parameters.targets_deg[1]", "device range")),
    ("jerk-target-string", "min-jerk", _with(JERK, targets_deg=[90.0, "high"]), ("parameters.targets_deg[1]", "must be a number")),
    ("jerk-zero-move", "min-jerk", _with(JERK, move_s=0.0), ("parameters.move_s", "greater than 0")),
    ("jerk-negative-dwell", "min-jerk", _with(JERK, dwell_s=-0.5), ("parameters.dwell_s", "at least 0")),
    ("jerk-missing-dwell", "min-jerk", _drop(JERK, "dwell_s"), ("parameters.dwell_s", "required")),
    ("jerk-too-fast", "min-jerk", _with(JERK, move_s=0.3), ("parameters.move_s", "deg/s")),
    ("jerk-zero-cycles", "min-jerk", _with(JERK, cycles=0), ("parameters.cycles", "greater than 0")),
    ("jerk-unknown-key", "min-jerk", _with(JERK, targets=[1]), ("parameters", "'targets'")),
]


@pytest.mark.parametrize(("name", "kind", "params", "fragments"), PARAMETER_CASES, ids=[c[0] for c in PARAMETER_CASES])
def test_bad_parameters(
    tmp_path: Path, registry: PluginRegistry, name: str, kind: str, params: dict[str, Any], fragments: tuple[str, ...]
) -> None:
    path = _write(tmp_path, name, _protocol_text(kind, params))
    _expect_error(path, registry, *fragments)


@pytest.mark.parametrize(
    ("kind", "params"), [("sine", SINE), ("multisine", MULTI), ("ramp-hold", RAMP), ("min-jerk", JERK)]
)
def test_the_bad_parameter_bases_are_valid(tmp_path: Path, registry: PluginRegistry, kind: str, params: dict[str, Any]) -> None:
    """The cases above fail for the one change they make, not for something in the base."""
    reference = load_protocol(str(_write(tmp_path, f"ok-{kind}", _protocol_text(kind, params))), registry)
    assert reference.kind == kind and reference.params == params


def test_a_plugin_that_raises_is_reported_with_the_file(tmp_path: Path) -> None:
    plugins = tmp_path / "plugins"
    plugins.mkdir()
    (plugins / "broken_kind.py").write_text(
        textwrap.dedent(
            """
            from kneeclinic import hookimpl

            def make(parameters):
                raise ZeroDivisionError("oops")

            def make_wrong(parameters):
                return 42

            @hookimpl
            def register_protocol_kinds(register):
                register("broken", make, "always fails")
                register("wrong", make_wrong, "returns the wrong type")
            """
        )
    )
    reg = load_plugins([plugins], entry_points=False)
    assert not reg.errors
    broken = _write(tmp_path, "uses-broken", '[protocol]\nkind = "broken"\n')
    _expect_error(broken, reg, "protocol.kind", "'broken'", "broken_kind.py", "ZeroDivisionError", "oops")
    wrong = _write(tmp_path, "uses-wrong", '[protocol]\nkind = "wrong"\n')
    _expect_error(wrong, reg, "protocol.kind", "wrong type", "not a Reference")


# ------------------------------------------------------------------------- property


@st.composite
def sine_params(draw: st.DrawFn) -> dict[str, Any]:
    low = draw(st.floats(LOW, HIGH - 0.5))
    high = draw(st.floats(low + 0.1, HIGH))
    amp = (high - low) / 2
    max_f = min(protocol_kinds.MAX_FREQUENCY_HZ, protocol_kinds.MAX_SPEED_DEG_S / (2 * math.pi * amp) * 0.999)
    params: dict[str, Any] = {"frequency_hz": draw(st.floats(1e-3, max_f)), "min_deg": low, "max_deg": high}
    if draw(st.booleans()):
        params["cycles"] = draw(st.floats(0.25, 20.0))
    return params


@st.composite
def multisine_params(draw: st.DrawFn) -> dict[str, Any]:
    mid = draw(st.floats(LOW + 1.0, HIGH - 1.0))
    budget = min(mid - LOW, HIGH - mid)
    n = draw(st.integers(1, 4))
    weights = draw(st.lists(st.floats(0.05, 1.0), min_size=n, max_size=n))
    scale = draw(st.floats(0.05, 1.0)) * budget / sum(weights)
    amplitudes = [w * scale for w in weights]
    max_f = min(protocol_kinds.MAX_FREQUENCY_HZ, protocol_kinds.MAX_SPEED_DEG_S / (2 * math.pi * sum(amplitudes)) * 0.999)
    components = [
        {"frequency_hz": draw(st.floats(1e-3, max_f)), "amplitude_deg": a, "phase_deg": draw(st.floats(-360.0, 360.0))}
        for a in amplitudes
    ]
    return {"mid_deg": mid, "components": components}


def _ramp_time(draw: st.DrawFn, delta: float) -> float:
    return draw(st.floats(abs(delta) / protocol_kinds.MAX_SPEED_DEG_S * 1.001 + 0.01, 30.0))


@st.composite
def ramp_hold_params(draw: st.DrawFn) -> dict[str, Any]:
    start = draw(st.floats(LOW, HIGH))
    angles = draw(st.lists(st.floats(LOW, HIGH), min_size=1, max_size=5))
    repeat = draw(st.booleans())
    if repeat:
        angles.append(start)
    steps, previous = [], start
    for angle in angles:
        steps.append({"angle_deg": angle, "ramp_s": _ramp_time(draw, angle - previous), "hold_s": draw(st.floats(0.0, 10.0))})
        previous = angle
    params: dict[str, Any] = {"start_deg": start, "steps": steps, "repeat": repeat}
    if draw(st.booleans()):
        params["duration_s"] = draw(st.floats(0.5, 500.0))
    return params


@st.composite
def min_jerk_params(draw: st.DrawFn) -> dict[str, Any]:
    targets = draw(st.lists(st.floats(LOW, HIGH), min_size=2, max_size=5))
    cyclic = targets + targets[:1]
    largest = max(abs(b - a) for a, b in zip(cyclic, cyclic[1:]))
    move = draw(st.floats(protocol_kinds.MIN_JERK_PEAK_SPEED_FACTOR * largest / protocol_kinds.MAX_SPEED_DEG_S * 1.001 + 0.01, 20.0))
    params: dict[str, Any] = {"targets_deg": targets, "move_s": move, "dwell_s": draw(st.floats(0.0, 5.0))}
    if draw(st.booleans()):
        params["cycles"] = draw(st.floats(0.1, 10.0))
    return params


def _envelope(kind: str, params: Mapping[str, Any]) -> tuple[float, float]:
    if kind == "sine":
        return params["min_deg"], params["max_deg"]
    if kind == "multisine":
        total = sum(c["amplitude_deg"] for c in params["components"])
        return params["mid_deg"] - total, params["mid_deg"] + total
    if kind == "ramp-hold":
        angles = [params["start_deg"]] + [s["angle_deg"] for s in params["steps"]]
        return min(angles), max(angles)
    return min(params["targets_deg"]), max(params["targets_deg"])


kind_and_params = st.one_of(
    st.tuples(st.just("sine"), sine_params()),
    st.tuples(st.just("multisine"), multisine_params()),
    st.tuples(st.just("ramp-hold"), ramp_hold_params()),
    st.tuples(st.just("min-jerk"), min_jerk_params()),
)
times = st.lists(st.floats(-1e4, 1e6, allow_nan=False), min_size=1, max_size=40)


@given(case=kind_and_params, t=times)
@settings(max_examples=300, deadline=None, derandomize=True)
def test_valid_parameters_stay_within_their_range_for_any_time(
    registry: PluginRegistry, case: tuple[str, dict[str, Any]], t: list[float]
) -> None:
    kind, params = case
    reference = _make(registry, kind, params)
    low, high = _envelope(kind, params)
    assert LOW <= low <= high <= HIGH
    sample = np.concatenate([np.array(t), np.linspace(-1.0, 120.0, 200)])
    angles = reference.angle_deg(sample)
    assert angles.shape == sample.shape
    assert np.all(np.isfinite(angles))
    assert np.all((angles >= low) & (angles <= high)), (angles.min(), angles.max(), low, high)
    # t < 0 holds the start value
    np.testing.assert_array_equal(reference.angle_deg([-1.0, -50.0]), reference.angle_deg([0.0, 0.0]))

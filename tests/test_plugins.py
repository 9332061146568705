"""The plugin manager: entry points, plugins folders, misspelt hooks, broken plugins, listing."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from kneeclinic import hookspecs
from kneeclinic.api import ControllerContext, OptionError
from kneeclinic.plugins import UnknownPluginError, load_plugins

ROOT = Path(__file__).resolve().parents[1]


def write(folder: Path, name: str, text: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_text(text)
    return path


GOOD = '''
from kneeclinic import hookimpl
from kneeclinic.api import Controller
__version__ = "2.5"
class Zero(Controller):
    def compute(self, observation):
        return 0.0
@hookimpl
def register_controllers(register):
    register("zero", lambda options, context: Zero(), "always zero")
'''


def test_builtins_load_through_entry_points(registry) -> None:
    assert {"pid"} <= set(registry.names("controller"))
    assert {"simulated-leg"} <= set(registry.names("plant"))
    assert {"sine", "multisine", "ramp-hold", "min-jerk"} <= set(registry.names("protocol-kind"))
    for reg in registry.all():
        assert reg.source.startswith("entry point kneeclinic_plugins."), reg.source


def test_folder_plugin_is_loaded_with_its_source_and_version(tmp_path: Path) -> None:
    path = write(tmp_path / "p", "zero.py", GOOD)
    reg = load_plugins([tmp_path / "p"], entry_points=False)
    zero = reg.get("controller", "zero")
    assert zero.source == str(path) and zero.version == "2.5" and zero.description == "always zero"


def test_misspelt_hook_is_a_load_error_naming_the_hook(tmp_path: Path) -> None:
    write(tmp_path / "p", "typo.py", GOOD.replace("def register_controllers", "def register_controller"))
    reg = load_plugins([tmp_path / "p"], entry_points=False)
    assert reg.names("controller") == []
    assert len(reg.errors) == 1 and "register_controller" in reg.errors[0].message


def test_plugin_that_raises_on_import_is_reported_not_fatal(tmp_path: Path) -> None:
    write(tmp_path / "p", "broken.py", "raise RuntimeError('no coffee')\n")
    write(tmp_path / "p", "zero.py", GOOD)
    reg = load_plugins([tmp_path / "p"], entry_points=False)
    assert reg.names("controller") == ["zero"]
    assert "no coffee" in reg.errors[0].message and "broken.py" in reg.errors[0].source


def test_plugin_whose_register_raises_registers_nothing(tmp_path: Path) -> None:
    write(tmp_path / "p", "half.py", GOOD.replace(
        'register("zero", lambda options, context: Zero(), "always zero")',
        'register("zero", lambda options, context: Zero())\n    raise ValueError("half done")',
    ))
    reg = load_plugins([tmp_path / "p"], entry_points=False)
    assert reg.names("controller") == [] and "half done" in reg.errors[0].message


def test_duplicate_names_are_refused_naming_the_first_source(tmp_path: Path) -> None:
    write(tmp_path / "p", "a.py", GOOD)
    write(tmp_path / "p", "b.py", GOOD)
    reg = load_plugins([tmp_path / "p"], entry_points=False)
    assert reg.names("controller") == ["zero"]
    assert "already registered" in reg.errors[0].message and "a.py" in reg.errors[0].message


def test_unknown_plugin_lists_the_available_ones(registry) -> None:
    with pytest.raises(UnknownPluginError, match=r"unknown controller 'pdi' \(available: .*pid"):
        registry.get("controller", "pdi")


def test_unknown_option_is_refused_listing_known_ones(registry) -> None:
    with pytest.raises(OptionError, match=r"unknown option\(s\) kq .*known: .*kp"):
        registry.make_controller("pid", {"kq": "1"}, ControllerContext())


def test_malformed_option_value_names_the_key(registry) -> None:
    with pytest.raises(OptionError, match="'kp' must be a finite number"):
        registry.make_controller("pid", {"kp": "fast"}, ControllerContext())


def test_every_hook_is_documented() -> None:
    for name in ("register_controllers", "register_plants", "register_protocol_kinds"):
        doc = getattr(hookspecs, name).__doc__
        assert doc and "register(" in doc
        assert name in (ROOT / "docs" / "plugins.md").read_text()


def test_plugins_json_lists_every_plugin_with_kind_name_source_version(tmp_path: Path) -> None:
    write(tmp_path / "p", "zero.py", GOOD)
    out = subprocess.run(
        [sys.executable, "-m", "kneeclinic.cli.main", "plugins", "--json", "--plugins-dir", str(tmp_path / "p"),
         "--data-dir", str(tmp_path / "data")],
        capture_output=True, text=True, check=True,
    )
    data = json.loads(out.stdout)
    names = {(p["kind"], p["name"]) for p in data["plugins"]}
    assert ("controller", "zero") in names and ("controller", "pid") in names and ("plant", "simulated-leg") in names
    for plugin in data["plugins"]:
        assert set(plugin) >= {"kind", "name", "source", "version"}
    assert data["errors"] == []


def guide_example() -> str:
    """The one-file controller printed in docs/plugins.md, exactly as a reader copies it."""
    text = (ROOT / "docs" / "plugins.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(blocks) == 1
    return blocks[0]


def test_guide_example_loads_from_a_plugins_folder(tmp_path: Path) -> None:
    write(tmp_path / "p", "feedforward_p.py", guide_example())
    reg = load_plugins([tmp_path / "p"], entry_points=False)
    assert reg.errors == [] and reg.names("controller") == ["feedforward-p"]


def test_guide_example_runs_through_the_real_runner(tmp_path: Path, capsys) -> None:
    from kneeclinic.cli.main import main
    from kneeclinic.store import SessionFile

    write(tmp_path / "p", "feedforward_p.py", guide_example())
    code = main(["run", "--participant", "P4", "--controller", "feedforward-p", "--option", "kp=0.1",
                 "--duration", "10", "--json", "--plugins-dir", str(tmp_path / "p"), "--data-dir", str(tmp_path / "d")])
    record = json.loads(capsys.readouterr().out)
    assert code == 0 and record["controller"] == "feedforward-p" and record["safety_events"] == 0
    assert record["rmse_deg"] < 15
    with SessionFile.open(record["file"]) as session:
        assert session.metadata["controller"]["settings"] == {"kp": 0.1, "kv": 0.01}
        plugins = session.metadata["plugins"]
        assert any("feedforward_p.py" in source for source in plugins.values())


def test_a_controller_that_raises_stops_the_session_safely_with_a_message(tmp_path: Path, capsys) -> None:
    from kneeclinic.cli.main import main
    from kneeclinic.store import SessionFile

    write(tmp_path / "p", "flaky.py", GOOD.replace("return 0.0", "raise KeyError('gain table')").replace('"zero"', '"flaky"'))
    code = main(["run", "--participant", "P4", "--controller", "flaky", "--duration", "10", "--json",
                 "--plugins-dir", str(tmp_path / "p"), "--data-dir", str(tmp_path / "d")])
    out = capsys.readouterr()
    record = json.loads(out.out)
    assert code == 1 and record["status"] == "faulted"
    assert record["events"][0]["kind"] == "controller-error" and "gain table" in record["events"][0]["message"]
    assert "flaky.py" in record["events"][0]["message"]
    with SessionFile.open(record["file"]) as session:
        assert session.completed and session.events[0].kind == "controller-error"
        assert (session.control["duty_applied"] == 0.0).all()


@pytest.mark.parametrize(
    ("getter", "raw", "expected"),
    [("float", "0.5", 0.5), ("float", 2, 2.0), ("int", "7", 7), ("int", 3.0, 3), ("bool", "yes", True),
     ("bool", "off", False), ("bool", True, True), ("str", 5, "5")],
)
def test_options_convert_strings_and_toml_values(getter: str, raw, expected) -> None:
    from kneeclinic.api import Options

    assert getattr(Options({"k": raw}), getter)("k") == expected


@pytest.mark.parametrize(
    ("getter", "raw"), [("float", "nan"), ("float", "inf"), ("float", "x"), ("int", 1.5), ("int", True), ("bool", "maybe")]
)
def test_options_refuse_bad_values_naming_the_key(getter: str, raw) -> None:
    from kneeclinic.api import Options

    with pytest.raises(OptionError, match=r"controller 'c': option 'k' must be"):
        getattr(Options({"k": raw}, owner="controller 'c'"), getter)("k")


def test_options_required_and_defaults() -> None:
    from kneeclinic.api import Options

    opts = Options({})
    assert opts.float("kp", 0.1) == 0.1 and opts.used_keys() == {"kp"} and opts.used_keys(real=True) == set()
    with pytest.raises(OptionError, match="option 'port' is required"):
        opts.str("port")


def test_a_study_compares_the_guide_example_with_pid_in_parallel_workers(tmp_path: Path, capsys) -> None:
    """A plugin author's controller from --plugins-dir reaches batch's spawned workers; no models needed."""
    from kneeclinic.cli.main import main

    write(tmp_path / "p", "feedforward_p.py", guide_example())
    study = tmp_path / "compare.toml"
    study.write_text("""
[study]
name = "compare"

[[participants]]
id = "R3"
plant = { name = "simulated-leg", participant = "random:3" }

[collection]
groups = 1
modes = ["passive"]
duration_s = 2

[training]
emg = []

[[evaluations]]
controller = "feedforward-p"
modes = ["passive"]
duration_s = 4
repeats = 2
options = { kp = 0.1 }

[[evaluations]]
controller = "pid"
modes = ["passive"]
duration_s = 4
repeats = 2
""")
    out = tmp_path / "out"
    assert main(["batch", str(study), "--out", str(out), "--jobs", "2", "--plugins-dir", str(tmp_path / "p"), "--json"]) == 0
    record = json.loads(capsys.readouterr().out)
    assert record["complete"] is True and record["models"] == 0 and record["runs"] == 4
    summary = json.loads((out / "summary.json").read_text())
    assert sorted({r["controller"] for r in summary["runs"]}) == ["feedforward-p", "pid"]
    assert all(r["model"] == "none" and r["participant"] == "R3" for r in summary["runs"])
    assert "## Table II" not in (out / "report.md").read_text()  # no model-based controller: no KMPC table

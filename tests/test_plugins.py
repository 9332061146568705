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
    with pytest.raises(OptionError, match="'kp' must be a number"):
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

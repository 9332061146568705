"""Every package in the source tree is listed in pyproject.toml, so a wheel install works too."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
IMPORT_ROOTS = {"kneeclinic": "kneeclinic", "plugins": "kneeclinic_plugins", "protocols": "kneeclinic_protocols"}


def test_every_package_is_listed() -> None:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    listed = set(config["tool"]["setuptools"]["packages"])
    found = set()
    for folder, import_name in IMPORT_ROOTS.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            parts = init.parent.relative_to(ROOT / folder).parts
            found.add(".".join((import_name, *parts)))
    assert found == listed


def test_package_dir_maps_the_spec_layout() -> None:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert config["tool"]["setuptools"]["package-dir"] == {v: k for k, v in IMPORT_ROOTS.items()}

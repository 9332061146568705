"""A USB serial adapter's latency timer: lowered at connect where permitted, otherwise the connection is refused."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from kneeclinic.api import PluginError
from kneeclinic.plugins import PluginRegistry
from kneeclinic.link import usb_latency
from kneeclinic.link.usb_latency import (
    MAX_MS,
    TARGET_MS,
    LatencyTimerTooLong,
    ensure_low_latency,
    latency_timer_file,
)
from tests.serial_emulators import emulator_thread


def _refuse(self: Path, *args: object, **kwargs: object) -> int:
    raise PermissionError(13, "Permission denied", str(self))


def _adapter(tmp_path: Path, name: str, timer_ms: int) -> tuple[str, Path]:
    """A fake sysfs entry for ``name`` and a by-id style symlink to a device node of that name."""
    sysfs = tmp_path / "sys"
    timer = sysfs / "bus" / "usb-serial" / "devices" / name / "latency_timer"
    timer.parent.mkdir(parents=True)
    timer.write_text(f"{timer_ms}\n")
    node = tmp_path / "dev" / name
    node.parent.mkdir()
    node.touch()
    by_id = tmp_path / "dev" / "usb-FTDI_FT232R_A10K-if00-port0"
    by_id.symlink_to(node)
    return str(by_id), sysfs


def test_a_long_latency_timer_is_lowered_to_one_ms(tmp_path: Path) -> None:
    port, sysfs = _adapter(tmp_path, "ttyUSB3", 16)
    found = ensure_low_latency(port, sysfs)
    assert found is not None and (found.found_ms, found.now_ms) == (16, TARGET_MS)
    assert latency_timer_file(port, sysfs) == sysfs / "bus/usb-serial/devices/ttyUSB3/latency_timer"
    assert (sysfs / "bus/usb-serial/devices/ttyUSB3/latency_timer").read_text().strip() == str(TARGET_MS)
    assert "lowered from 16 to 1 ms" in found.describe()


def test_a_short_latency_timer_is_left_alone(tmp_path: Path) -> None:
    port, sysfs = _adapter(tmp_path, "ttyUSB0", MAX_MS)
    found = ensure_low_latency(port, sysfs)
    assert found is not None and found.found_ms == found.now_ms == MAX_MS
    assert (sysfs / "bus/usb-serial/devices/ttyUSB0/latency_timer").read_text().strip() == str(MAX_MS)


def test_a_timer_that_cannot_be_lowered_is_refused_naming_value_and_fix(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    port, sysfs = _adapter(tmp_path, "ttyUSB1", 16)

    monkeypatch.setattr(Path, "write_text", _refuse)
    with pytest.raises(LatencyTimerTooLong) as refused:
        ensure_low_latency(port, sysfs)
    message = str(refused.value)
    assert "16 ms" in message and f"echo {TARGET_MS} | sudo tee" in message and "ttyUSB1/latency_timer" in message


def test_ports_without_such_a_timer_pass(tmp_path: Path) -> None:
    assert ensure_low_latency("socket://127.0.0.1:7000", tmp_path) is None
    assert ensure_low_latency(str(tmp_path / "ttyACM0"), tmp_path) is None  # a native USB device: no sysfs entry


def test_the_serial_plant_lowers_the_timer_or_refuses_the_adapter(
    registry: PluginRegistry, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with emulator_thread(registry) as running:
        name = Path(os.path.realpath(running.path)).name  # the pty's node stands in for /dev/ttyUSBn
        timer = tmp_path / "bus" / "usb-serial" / "devices" / name / "latency_timer"
        timer.parent.mkdir(parents=True)
        timer.write_text("16\n")
        monkeypatch.setattr(usb_latency, "SYSFS", tmp_path)
        with monkeypatch.context() as patch:
            patch.setattr(Path, "write_text", _refuse)
            with pytest.raises(PluginError, match=r"serial: the USB serial adapter .* 16 ms \(its latency timer\)"):
                registry.make_plant("serial", {"port": running.path})
        assert timer.read_text().strip() == "16"
        plant, _ = registry.make_plant("serial", {"port": running.path})
        try:
            assert plant.describe()["usb_latency_timer"] == "USB adapter latency timer lowered from 16 to 1 ms"
        finally:
            plant.close()
        assert timer.read_text().strip() == "1"


def test_ports_shows_an_adapters_latency_timer_without_changing_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from types import SimpleNamespace

    from kneeclinic.cli import ports_cmd
    from kneeclinic.cli.main import main

    port, sysfs = _adapter(tmp_path, "ttyUSB5", 16)
    fake = SimpleNamespace(device=port, description="FT232R USB UART", hwid="USB VID:PID=0403:6001", vid=0x0403,
                           pid=0x6001, serial_number="A10K", manufacturer="FTDI")
    monkeypatch.setattr(ports_cmd.list_ports, "comports", lambda: [fake])
    monkeypatch.setattr(usb_latency, "SYSFS", sysfs)
    assert main(["ports"]) == 0
    assert "latency timer 16 ms: connecting sets it to 1 ms" in capsys.readouterr().out
    assert main(["ports", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["ports"][0]["latency_timer_ms"] == 16
    assert (sysfs / "bus/usb-serial/devices/ttyUSB5/latency_timer").read_text().strip() == "16"  # only looked at

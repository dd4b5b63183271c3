"""`mrm-hil scan` (issue #12): finds the emulated modules with their identity, enables nothing."""

from __future__ import annotations

import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from drivers.bus import BusConfig, open_bus
from drivers.protocol import ModuleState, TimeSource
from drivers.scan import modules_toml, scan
from service.config import load_config
from service.harness.lockstep import make_emulator
from virtual_bus.emulator import Emulator

ROOT = Path(__file__).resolve().parents[1]
CFG = ROOT / "config" / "mrm2.toml"


@pytest.fixture
def emulated() -> Iterator[tuple[Emulator, str]]:
    channel = f"scan-{id(object())}"
    cfg = load_config(CFG, ["emulator.settle_s=0.3"])
    bus = open_bus(BusConfig("virtual", channel))
    emu = make_emulator(cfg, bus, time_source=TimeSource.SYNC)
    emu.boot()
    stop = threading.Event()
    th = threading.Thread(target=emu.run, args=(stop,), daemon=True)
    th.start()
    yield emu, channel
    stop.set()
    th.join(5)
    emu.arm.close()
    bus.shutdown()


def test_scan_lists_each_node_with_its_identity_and_enables_nothing(emulated: tuple[Emulator, str]) -> None:
    emu, channel = emulated
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        found = scan(bus, window_s=0.5)
    finally:
        bus.shutdown()
    assert list(found) == [1, 2]
    cfg = load_config(CFG)
    for m in cfg.modules:
        a = found[m.node].announce
        assert a is not None
        assert (a.gear_ratio, a.motor_counts_per_rev, a.link_bits) == (
            m.gear_ratio,
            m.motor_counts_per_rev,
            m.link_bits,
        )
        assert a.torque_constant_nm_per_a == pytest.approx(m.torque_constant_nm_per_a)
        assert found[m.node].state is ModuleState.DISABLED
    assert all(t.state is ModuleState.DISABLED for t in emu.twins)
    block = modules_toml(found)
    assert block.count("[[modules]]") == 2 and "gear_ratio = 101" in block


def test_nobody_answering_is_exit_1_with_a_hint() -> None:
    res = subprocess.run(
        [sys.executable, "-m", "service.cli", "scan", "--config", str(CFG),
         "--set", 'bus.interface="virtual"', "--window", "0.3"],
        capture_output=True, text=True, cwd=ROOT, timeout=60,
    )  # fmt: skip
    assert res.returncode == 1
    assert "no module answered" in res.stdout and "bit rate" in res.stdout

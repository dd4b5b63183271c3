"""The shipped systemd units: they parse (systemd-analyze verify), grant real time the standard way,
name real `mrm-hil` commands, and the daemon's never enables the robot on its own."""

from __future__ import annotations

import configparser
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

from service.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
UNITS = sorted((ROOT / "config" / "systemd").glob("*.service"))


def render(unit: Path, out: Path) -> Path:
    import getpass

    text = unit.read_text().replace("@ROOT@", str(ROOT)).replace("@USER@", getpass.getuser())
    path = out / unit.name
    path.write_text(text)
    return path


def parsed(unit: Path) -> configparser.ConfigParser:
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str  # type: ignore[assignment,method-assign]
    cp.read(unit)
    return cp


def test_three_units_ship() -> None:
    assert [u.name for u in UNITS] == [
        "mrm-hil-bus.service",
        "mrm-hil-daemon.service",
        "mrm-hil-emulate.service",
    ]


def test_systemd_analyze_verifies_the_rendered_units(tmp_path: Path) -> None:
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.fail("systemd-analyze is not installed: `make sysdeps` installs Debian systemd for this test")
    rendered = [render(u, tmp_path) for u in UNITS]
    r = subprocess.run([tool, "verify", *map(str, rendered)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.parametrize("unit", UNITS, ids=lambda u: u.name)
def test_units_grant_real_time_and_run_real_commands(unit: Path, tmp_path: Path) -> None:
    svc = parsed(render(unit, tmp_path))["Service"]
    assert svc["CPUSchedulingPolicy"] == "fifo"
    assert 1 <= int(svc["CPUSchedulingPriority"]) <= 99
    assert svc["LimitRTPRIO"] and svc["LimitMEMLOCK"] == "infinity"
    argv = shlex.split(svc["ExecStart"])
    assert Path(argv[0]).name == "mrm-hil"
    args = build_parser().parse_args(argv[1:])  # a real subcommand with real options
    assert Path(args.config).is_file()
    assert svc["Restart"] == "on-failure"


def test_the_daemon_unit_starts_disabled_and_stops_with_sigterm(tmp_path: Path) -> None:
    svc = parsed(render(ROOT / "config/systemd/mrm-hil-daemon.service", tmp_path))["Service"]
    argv = shlex.split(svc["ExecStart"])
    args = build_parser().parse_args(argv[1:])
    assert args.command == "run" and not args.enable  # a restart never re-enables the robot
    assert svc["KillSignal"] == "SIGTERM"


def test_priorities_keep_the_chain_order() -> None:
    prio = {u.name: int(parsed(u)["Service"]["CPUSchedulingPriority"]) for u in UNITS}
    assert prio["mrm-hil-daemon.service"] > prio["mrm-hil-bus.service"] > prio["mrm-hil-emulate.service"]

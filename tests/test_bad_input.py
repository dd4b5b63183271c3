"""Every bad input is one clear message and exit 2, before anything starts (issue #11, item 8).

Each row runs the real CLI as a user would. No hub is running: a command that got past its input
checks would fail later with exit 1 ("cannot open ... bus"), so exit 2 proves the check came first.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MRM2 = str(ROOT / "config" / "mrm2.toml")


def _files(tmp: Path) -> dict[str, str]:
    binary = tmp / "binary.toml"
    binary.write_bytes(bytes(range(256)))
    extends_dir = tmp / "extends-dir.toml"
    extends_dir.write_text(f'extends = "{tmp}"\n')
    truth = tmp / "truth.toml"
    truth.write_text((ROOT / "config" / "mrm2-emulator.toml").read_text() + "")
    text = truth.read_text()
    truth.write_text(text.replace('urdf = "urdf/mrm2.urdf"', 'urdf = "missing.urdf"'))
    open_dashboard = tmp / "open.json5"
    open_dashboard.write_text('{"mode": "peer", "listen": {"endpoints": ["tcp/0.0.0.0:7999"]}}')
    return {"BIN": str(binary), "EXTDIR": str(extends_dir), "DIR": str(tmp), "TRUTH": str(truth),
            "OPEN": str(open_dashboard), "MISSING": str(tmp / "nope.json5")}  # fmt: skip


CASES = [
    # (argv, what the one line must name)
    (["run", "--config", MRM2, "--set", "modules.0.dq_max_rad_s=inf"], "modules.0.dq_max_rad_s"),
    (["run", "--config", MRM2, "--set", "modules.0.max_torsion_mrad=inf"], "modules.0.max_torsion_mrad"),
    (
        ["run", "--config", MRM2, "--set", "modules.0.rotor_inertia_kgm2=1e300"],
        "modules.0.rotor_inertia_kgm2",
    ),
    (["run", "--config", MRM2, "--set", "telemetry.queue_samples=100000000000"], "telemetry.queue_samples"),
    (["run", "--config", MRM2, "--set", 'telemetry.enabled="yes"'], "telemetry.enabled"),
    (["run", "--config", MRM2, "--set", "loop.rate_hz=nan"], "loop.rate_hz"),
    (
        ["run", "--config", MRM2, "--set", "controller.rbf_robust.rho_f_nm=inf"],
        "controller.rbf_robust.rho_f_nm",
    ),
    (["run", "--config", "{DIR}"], "is a directory"),
    (["run", "--config", "{BIN}"], "not a text file"),
    (["run", "--config", "{EXTDIR}"], "is a directory"),
    (["bus", "--port", "99999"], "--port"),
    (["bus", "--port", "http"], "--port"),
    (["bus", "--host", "0.0.0.0"], "--allow-remote"),
    (["bus", "--join", "group:no-such-group"], "--join"),
    (["bus", "--join", "everyone"], "--join"),
    (["emulate", "--config", MRM2, "--nodes", ""], "--nodes"),
    (["emulate", "--config", MRM2, "--nodes", "1,x"], "--nodes"),
    (["emulate", "--config", MRM2, "--nodes", "3"], "emulator.nodes"),
    (["emulate", "--config", MRM2, "--set", "emulator.nodes=[]"], "emulator.nodes"),
    (["run", "--config", MRM2, "--duration", "nan"], "--duration"),
    (["run", "--config", MRM2, "--duration", "-1"], "--duration"),
    (["run", "--config", MRM2, "--bus-log-max-bytes", "-5"], "--bus-log-max-bytes"),
    (["run", "--config", MRM2, "--bus-log", "{DIR}"], "--bus-log"),
    (["run", "--config", MRM2, "--bus-log", "{DIR}/traffic.txt"], "--bus-log"),
    (["run", "--config", MRM2, "--bus-log", "/no/such/dir/traffic.log"], "--bus-log"),
    (["emulate", "--config", MRM2, "--set", "emulator.truth={TRUTH}"], "missing.urdf"),
    (["ctl", "trajectory", "[1,2]"], "JSON object"),
    (["ctl", "trajectory", "{not json"], "not JSON"),
    (["ctl", "--zenoh", "{MISSING}", "estop"], "--zenoh"),
    (["ctl", "--timeout", "nan", "status"], "--timeout"),
    (["dashboard", "--no-viewer", "--zenoh-config", "{OPEN}"], "not loopback"),
    (["sim", "--config", MRM2, "--duration", "0"], "--duration"),
]
# fmt: on


@pytest.mark.parametrize(("argv", "named"), CASES, ids=[" ".join(c[0][:1] + c[0][-2:]) for c in CASES])
def test_bad_input_is_one_clear_error_and_exit_2(tmp_path: Path, argv: list[str], named: str) -> None:
    files = _files(tmp_path)
    argv = [a.format(**files) if "{" in a and "}" in a and not a.startswith("{not") else a for a in argv]
    res = subprocess.run(
        [sys.executable, "-m", "service.cli", *argv], capture_output=True, text=True, cwd=ROOT, timeout=60
    )
    assert res.returncode == 2, (res.stdout, res.stderr)
    out = res.stderr + res.stdout
    assert "Traceback" not in out, out
    assert any(named in line for line in out.splitlines()), out


def test_emulate_nodes_emulates_only_those() -> None:
    """`--nodes 2` beside a real node 1 on the same bus: only node 2 is emulated."""
    res = subprocess.run(
        [sys.executable, "-m", "service.cli", "emulate", "--config", MRM2, "--bus", "virtual", "--nodes", "2",
         "--duration", "0.5", "--rt-priority", "0", "--set", "emulator.settle_s=0.3"],
        capture_output=True, text=True, cwd=ROOT, timeout=60,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "mrm-hil emulate: nodes [2] on virtual" in res.stdout, res.stdout

"""Losing the hub is a bus fault, never a crash or a hang (issue #11, item 5).

The user's processes (`mrm-hil bus`, `emulate --time wall`, `run`), SIGKILL of the hub under a
disabled and an enabled daemon, with and without telemetry; the hub restarted on the same port.
The daemon must say `bus_lost`, keep serving, reopen and resume DISABLED; the emulator must
reconnect; with telemetry, `ctl clear` + `ctl enable` must then work without restarting anything.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from support import free_port, wait_until

from drivers.traffic_log import logged_files, read_frames

ROOT = Path(__file__).resolve().parents[1]
CFG = ROOT / "config" / "mrm2.toml"
PY = [sys.executable, "-m", "service.cli"]
# Holding position with a soft PD and tolerant timing: this test is about the bus, not the floor.
CALM = [
    "--controller", "pd", "--set", "controller.pd.lambda_=30", "--set", "trajectory.amplitude_deg=[0.0, 0.0]",
    "--set", "loop.missing_cycles_limit=100", "--set", "loop.late_cycles_limit=100",
    "--set", "loop.enable_confirm_s=1.0",
]  # fmt: skip


class Proc:
    """A process whose combined output is collected line by line (never a pipe nobody reads)."""

    def __init__(self, argv: list[str]) -> None:
        self.popen = subprocess.Popen(
            [*PY, *argv], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.popen.stdout is not None
        for line in self.popen.stdout:
            self.lines.append(line.rstrip("\n"))

    def said(self, text: str) -> bool:
        return any(text in line for line in self.lines)

    def wait_for(self, text: str, timeout_s: float) -> None:
        wait_until(lambda: self.said(text) or self.popen.poll() is not None, timeout_s, repr(text))
        assert self.said(text), "\n".join(self.lines[-30:])

    def stop(self, sig: int = signal.SIGTERM) -> int:
        if self.popen.poll() is None:
            self.popen.send_signal(sig)
        try:
            return self.popen.wait(20)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            return self.popen.wait()


def _zenoh(tmp: Path) -> tuple[Path, Path]:
    port = free_port()
    ep = [f"tcp/127.0.0.1:{port}"]
    peer, client = tmp / "peer.json5", tmp / "client.json5"
    no_scout = {"scouting": {"multicast": {"enabled": False}}}
    peer.write_text(
        json.dumps({"mode": "peer", **no_scout, "listen": {"endpoints": ep}, "connect": {"endpoints": []}})
    )
    client.write_text(json.dumps({"mode": "client", **no_scout, "connect": {"endpoints": ep}}))
    return peer, client


def _ctl(client: Path, *verb: str) -> dict[str, object]:
    r = subprocess.run(
        [*PY, "ctl", "--zenoh", str(client), "--timeout", "5", *verb],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    reply: dict[str, object] = json.loads(r.stdout.strip().splitlines()[-1])
    return reply


@pytest.mark.wall_time
@pytest.mark.parametrize(
    ("enabled", "telemetry"), [(False, False), (False, True), (True, False), (True, True)]
)
def test_hub_killed_and_restarted_under_the_daemon(tmp_path: Path, enabled: bool, telemetry: bool) -> None:
    port = free_port()
    on_port = ["--config", str(CFG), "--set", f"bus.port={port}"]
    bus = Proc(["bus", *on_port])
    procs = [bus]
    try:
        bus.wait_for("listening", 30)
        emu = Proc(["emulate", "--time", "wall", *on_port, "--set", "emulator.settle_s=0.3"])
        procs.append(emu)
        emu.wait_for("mrm-hil emulate: nodes", 30)
        extra = ["--enable"] if enabled else []
        if telemetry:
            peer, client = _zenoh(tmp_path)
            extra += ["--telemetry", "--set", f"telemetry.zenoh_config={peer}"]
        log = tmp_path / "run.log"
        run = Proc(["run", *on_port, *CALM, *extra, "--bus-log", str(log)])
        procs.append(run)
        run.wait_for("modules OK", 30)
        if enabled:
            run.wait_for("disabled → enabled", 10)

        killed_s = time.time()
        bus.stop(signal.SIGKILL)
        run.wait_for("bus_lost", 10)
        assert run.popen.poll() is None, "the daemon died with its bus"
        assert run.said("→ fault") if enabled else run.said("disabled → fault")
        if telemetry:
            st = _ctl(client, "status")
            assert st["state"] == "fault" and "bus_lost" in str(st["stats"]), st
        emu.wait_for("bus lost", 10)

        bus = Proc(["bus", *on_port])
        procs.append(bus)
        run.wait_for("bus reopened", 20)
        emu.wait_for("bus back", 20)
        assert run.popen.poll() is None and emu.popen.poll() is None
        if telemetry:
            assert _ctl(client, "clear")["ok"]  # the modules latched WATCHDOG while their bus was gone
            wait_until(lambda: _ctl(client, "status")["state"] == "disabled", 10, "cleared")
            assert _ctl(client, "enable")["ok"]
            wait_until(
                lambda: _ctl(client, "status")["state"] == "enabled",
                10,
                "enabled again:\n" + "\n".join(run.lines),
            )
        else:
            assert not run.said("→ enabled: bus") and run.lines.count("[state] disabled → enabled") <= 1
        assert run.stop() == 0, "\n".join(run.lines[-30:])
        assert not any("Traceback" in line for p in procs for line in p.lines)
        # one traffic log across the loss: what crossed before it (discovery at least) is still
        # there, followed by the SYNCs after the reopen, the only ones after the kill (a second
        # logger used to start the file again at the reopen)
        frames = list(read_frames(logged_files(log)))
        assert any(m.timestamp < killed_s for m in frames)
        assert any(m.arbitration_id == 0x080 and not m.is_rx and m.timestamp > killed_s for m in frames)
    finally:
        for p in reversed(procs):
            p.stop()

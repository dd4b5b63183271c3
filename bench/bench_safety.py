"""Reaction times of the safety rules the README's "Safety and faults" table quotes.

Lockstep rows are exact (cycles of the 1 kHz loop, from the cycle the cause reaches the bus to the
cycle the robot is FAULT and the modules' state shows the reaction). The hub rows are wall time
with the user's processes (`mrm-hil bus`, `emulate --time wall`, `run`): SIGKILL of the hub →
the daemon's `bus_lost` event, and the restarted hub → `bus reopened` / the emulator back.
Usage: python bench/bench_safety.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import can

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dashboards.sinks import free_port
from drivers.codec import encode_current_cmd, encode_status
from drivers.protocol import FaultFlag, ModuleState, NmtCommand
from service.config import load_config
from service.harness.lockstep import Sim
from service.loop import RobotState
from virtual_bus.faults import FlakyBus

ROOT = Path(__file__).resolve().parents[1]
CFG = ROOT / "config" / "mrm2.toml"


def _sim() -> Sim:
    return Sim(load_config(CFG, ["emulator.settle_s=0.3"]), controller="pd")


def _cycles_until(sim: Sim, cond: Callable[[], bool], limit: int = 1000) -> int:
    for k in range(1, limit + 1):
        sim.loop.run_once()
        if cond():
            return k
    return -1


def _inject(sim: Sim, frame: tuple[int, bytes]) -> None:
    bus = can.Bus(interface=sim.interface, channel=sim.channel)
    bus.send(can.Message(arbitration_id=frame[0], data=frame[1], is_extended_id=False))
    bus.shutdown()


def _faulted(sim: Sim) -> Callable[[], bool]:
    return lambda: sim.loop.state is RobotState.FAULT


def lockstep_rows() -> list[tuple[str, str]]:
    rows = []
    for enabled in (False, True):
        with _sim() as sim:
            if enabled:
                sim.loop.request_enable()
            for _ in range(50):
                sim.loop.run_once()
            _inject(sim, encode_current_cmd(1, 1.0, sim.loop.bus.seq))
            k = _cycles_until(sim, _faulted(sim))
            estop = _cycles_until(sim, lambda: all(t.state is ModuleState.FAULT for t in sim.emulator.twins))
            state = "enabled" if enabled else "disabled"
            rows.append(
                (
                    f"another master's CURRENT_CMD, robot {state}",
                    f"FAULT in {k} cycle, ESTOP applied +{estop}",
                )
            )
    with _sim() as sim:
        twin = sim.emulator.twins[0]
        handle = twin.handle
        twin.handle = lambda i, d, t: [] if i == 0 and d[0] == NmtCommand.ENABLE else handle(i, d, t)  # type: ignore[method-assign,assignment]
        sim.loop.request_enable()
        k = _cycles_until(sim, _faulted(sim))
        rows.append(
            ("module ignores ENABLE (enable_confirm_s = 50 ms)", f"module_not_enabled after {k} cycles")
        )
    with _sim() as sim:
        sim.loop.request_enable()
        for _ in range(50):
            sim.loop.run_once()
        _inject(sim, encode_status(1, ModuleState.FAULT, FaultFlag(0x0108), 0.0, 0))
        rows.append(
            ("STATUS FAULT with a reserved fault bit", f"FAULT in {_cycles_until(sim, _faulted(sim))} cycle")
        )
    with _sim() as sim:
        flaky = FlakyBus(sim.loop.bus.bus)
        sim.loop.bus.bus = flaky
        sim.loop.request_enable()
        for _ in range(50):
            sim.loop.run_once()
        flaky.fail_sends(10**6)
        k = _cycles_until(sim, _faulted(sim))
        rows.append(("bus refuses every frame (send_error_limit 10)", f"bus_lost after {k} cycles"))
    return rows


class _Proc:
    def __init__(self, argv: list[str]) -> None:
        self.popen = subprocess.Popen(
            [sys.executable, "-m", "service.cli", *argv], cwd=ROOT, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        self.lines: list[tuple[float, str]] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.popen.stdout is not None
        for line in self.popen.stdout:
            self.lines.append((time.monotonic(), line))

    def when(self, text: str, after: float, timeout_s: float = 30.0) -> float:
        deadline = time.monotonic() + timeout_s
        words = (text, text.replace("_", " "))  # an already faulted robot says "bus lost: ..."
        while time.monotonic() < deadline:
            for t, line in list(self.lines):
                if t >= after and any(w in line for w in words):
                    return t
            time.sleep(0.001)  # polling another process's output
        raise TimeoutError(text)

    def stop(self, sig: int = signal.SIGTERM) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(sig)
        try:
            self.popen.wait(20)
        except subprocess.TimeoutExpired:
            self.popen.kill()


def hub_rows(repeat: int) -> list[tuple[str, str]]:
    lost, reopened, back = [], [], []
    for _ in range(repeat):
        on = ["--config", str(CFG), "--set", f"bus.port={free_port()}"]
        bus = _Proc(["bus", *on])
        bus.when("listening", 0.0)
        emu = _Proc(["emulate", "--time", "wall", *on])
        emu.when("mrm-hil emulate: nodes", 0.0)
        run = _Proc(
            ["run", "--enable", *on, "--controller", "pd", "--set", "trajectory.amplitude_deg=[0.0, 0.0]"]
        )
        run.when("→ enabled", 0.0)
        time.sleep(1.0)  # enabled for a second (the measured event is the kill, not this)
        try:
            t_kill = time.monotonic()
            bus.stop(signal.SIGKILL)
            lost.append(run.when("bus_lost", t_kill) - t_kill)
            t_up = time.monotonic()
            bus = _Proc(["bus", *on])
            reopened.append(run.when("bus reopened", t_up) - t_up)
            back.append(emu.when("bus back", t_up) - t_up)
        finally:
            for p in (run, emu, bus):
                p.stop()

    def fmt(xs: list[float]) -> str:
        return f"median {statistics.median(xs) * 1e3:.1f} ms, max {max(xs) * 1e3:.1f} ms (n={len(xs)})"

    return [
        ("hub SIGKILLed under an enabled daemon → bus_lost", fmt(lost)),
        ("hub restarted → daemon's bus reopened (backoff 0.1 … 3.2 s)", fmt(reopened)),
        ("hub restarted → emulator reconnected", fmt(back)),
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="hub kills (wall-time rows)")
    args = ap.parse_args()
    rows = lockstep_rows() + hub_rows(args.repeat)
    width = max(len(r[0]) for r in rows)
    for what, figure in rows:
        print(f"{what:<{width}}  {figure}")


if __name__ == "__main__":
    main()

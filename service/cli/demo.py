"""`mrm-hil demo` (what `make demo` runs): the whole system, no hardware, no root.

1. The paper's 36 s experiment (rbf_robust vs robust vs pd, lockstep, bit-reproducible)
   with the paper-like parameters → results.json, figures 2-9, summary.md.
2. Real-time HIL over the userspace bus, every part its own process as a user runs them:
   `mrm-hil emulate --serve-bus` (the modules serving the bus), `mrm-hil dashboard --save
   hil.rrd`, `mrm-hil run --enable --telemetry --bus-log` → the cycle statistics, a candump
   log and a Rerun recording of the run. The emulator and the daemon share one CPU
   (`realtime.chain_cpu=auto`): the layout that held most often on a 2-vCPU VM (docs/realtime.md,
   eighth round); `mrm-hil bus` + `mrm-hil emulate --time wall` is the same chain with the hub
   as a process of its own, as a real bus stands apart from its modules.
"""

from __future__ import annotations

import argparse
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from rich.console import Console

from service.cli.experiment import print_table
from service.config import load_config
from service.controllers import NAMES
from service.harness.experiment import run_experiment

PAPERLIKE = Path("config/mrm2-paperlike.toml")
# The chain's processes on one CPU: a vCPU the host holds then freezes all of them at once, and
# the two-process chain needs about 65 % of that CPU (docs/realtime.md, eighth round).
ONE_CPU = ["--set", "realtime.chain_cpu=auto"]


def _spawn(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "service.cli", *args], stdout=log.open("wb"), stderr=subprocess.STDOUT
    )


def _wait_port(port: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)  # polling a port that is coming up, with a deadline
    raise RuntimeError(f"nothing listens on 127.0.0.1:{port} after {timeout_s:g} s")


def _stop(proc: subprocess.Popen[bytes], timeout_s: float = 20.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def hil_run(config: Path, out: Path, seconds: float, console: Console) -> int:
    cfg = load_config(config)
    port = cfg.bus.port
    sets = ["--config", str(config)]
    console.print(
        f"[bold]HIL[/bold]: the emulator serving the bus on 127.0.0.1:{port}, daemon at 1 kHz for "
        f"{seconds:g} s, both on one CPU"
    )
    emu = _spawn(["emulate", *sets, *ONE_CPU, "--serve-bus"], out / "emulate.out")
    procs = [emu]
    try:
        _wait_port(port, 30)
        dash = _spawn(["dashboard", "--no-viewer", "--save", str(out / "hil.rrd")], out / "dashboard.out")
        procs.append(dash)
        run = subprocess.run(
            [
                sys.executable,
                "-m",
                "service.cli",
                "run",
                *sets,
                "--enable",
                "--telemetry",
                *ONE_CPU,
                "--duration",
                str(seconds),
                "--bus-log",
                str(out / "bus.log"),
            ],
            capture_output=True,
            text=True,
            timeout=seconds + 120,
        )
        (out / "run.out").write_text(run.stdout + run.stderr)
        console.print(run.stdout.strip().splitlines()[-1] if run.stdout.strip() else run.stderr[-2000:])
        faults = [ln for ln in run.stderr.splitlines() if ln.startswith("[fault]")]
        if faults:
            console.print(
                f"[yellow]the HIL run ended in a fault[/yellow]: {faults[0].removeprefix('[fault] ')}. "
                "The daemon did what its safety rules say (zero current, DISABLE). On a shared "
                "2-vCPU machine a module process can still go silent for 3 periods or answer late for "
                "10 (a vCPU taken away, or the chain's own stalls): measured in docs/realtime.md."
            )
        return run.returncode
    finally:
        for proc in reversed(procs):
            _stop(proc)


def main(args: argparse.Namespace) -> int:
    console = Console()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    config = args.config if args.config != Path("config/mrm2.toml") else PAPERLIKE
    cfg = load_config(config, args.overrides)
    console.print(f"[bold]experiment[/bold]: {config}, 36 s, three controllers, same trajectory and seed")
    results = run_experiment(cfg, list(NAMES), 36.0, out, console)
    print_table(results, console)
    from dashboards.report import write_report

    write_report(out)
    rc = hil_run(config, out, 20.0, console)
    console.print(
        f"\nwritten to {out}/: results.json, summary.md, fig2-9 PNGs, traces/, hil.rrd "
        f"(view: .venv/bin/rerun {out}/hil.rrd), bus.log (candump), *.out process logs"
    )
    return rc

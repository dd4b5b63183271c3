"""The user's real-time chain as separate processes, for benchmarks: bus, emulator, dashboard, daemon.

Every process is started as a user would start it (`python -m service.cli ...`, default flags, so
real-time priorities come from the config); only ports are chosen free so runs do not collide.
Logs go to files in `out`, never to a pipe nobody reads.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dashboards.sinks import free_port, wait_port

ROOT = Path(__file__).resolve().parents[1]
PY = [sys.executable, "-m", "service.cli"]


def zenoh_files(out: Path, port: int) -> tuple[Path, Path]:
    """A peer listening on `port` (the daemon's) and a client config connecting to it (ours)."""
    endpoint = [f"tcp/127.0.0.1:{port}"]
    paths = []
    for mode, links in (("peer", {"listen": {"endpoints": endpoint}, "connect": {"endpoints": []}}),
                        ("client", {"connect": {"endpoints": endpoint}})):  # fmt: skip
        path = out / f"zenoh-{mode}.json5"
        path.write_text(json.dumps({"mode": mode, "scouting": {"multicast": {"enabled": False}}, **links}))
        paths.append(path)
    return paths[0], paths[1]


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen[str]
    log: Path

    def stop(self, timeout_s: float = 30.0) -> int:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
        try:
            return self.popen.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            return self.popen.wait()


@dataclass
class Chain:
    out: Path
    overrides: list[str] = field(default_factory=list)  # --set for bus, emulator and daemon
    bus_port: int = field(default_factory=free_port)
    zenoh_port: int = field(default_factory=free_port)
    procs: list[Proc] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        self.peer, self.client = zenoh_files(self.out, self.zenoh_port)

    @property
    def sets(self) -> list[str]:
        return [a for o in [f"bus.port={self.bus_port}", *self.overrides] for a in ("--set", o)]

    def start(self, name: str, argv: list[str]) -> Proc:
        log = self.out / f"{name}.log"
        p = subprocess.Popen(
            [*PY, *argv], stdout=log.open("w"), stderr=subprocess.STDOUT, text=True, cwd=ROOT
        )
        proc = Proc(name, p, log)
        self.procs.append(proc)
        return proc

    def start_bus(self) -> Proc:
        proc = self.start("bus", ["bus", *self.sets])
        wait_port(self.bus_port, 20.0)
        return proc

    def start_emulator(self, *, serve_bus: bool = False) -> Proc:
        """`emulate --time wall`; with `serve_bus`, `emulate --serve-bus` (no `bus` process then)."""
        proc = self.start("emulate", ["emulate", "--serve-bus" if serve_bus else "--time=wall", *self.sets])
        wait_log(proc.log, "mrm-hil emulate: nodes", 30.0)
        if serve_bus:
            wait_port(self.bus_port, 20.0)
        return proc

    def start_dashboard(self, rrd: Path) -> Proc:
        return self.start(
            "dashboard",
            [
                "dashboard",
                "--no-viewer",
                "--save",
                str(rrd),
                "--connect",
                f"tcp/127.0.0.1:{self.zenoh_port}",
                "--progress",
            ],
        )

    def start_daemon(self, seconds: float, *, telemetry: bool = True, extra: list[str] | None = None) -> Proc:
        tel = ["--telemetry", "--set", f"telemetry.zenoh_config={self.peer}"] if telemetry else []
        return self.start(
            "run", ["run", "--enable", "--duration", str(seconds), *self.sets, *tel, *(extra or [])]
        )

    def floor(self, seconds: float) -> dict[str, Any]:
        """The daemon's clock on an empty loop at its own priority, beside whatever already runs."""
        r = subprocess.run(
            [*PY, "doctor", "--floor-only", str(seconds), *self.sets],
            capture_output=True,
            text=True,
            cwd=ROOT,
            timeout=seconds + 60,
        )
        result: dict[str, Any] = json.loads(r.stdout.strip().splitlines()[-1])
        return result

    def stop(self) -> None:
        for p in reversed(self.procs):
            p.stop()


def wait_log(path: Path, text: str, timeout_s: float) -> None:
    """Until `text` appears in a process's log (its own readiness line)."""
    deadline = time.monotonic() + timeout_s
    while text not in path.read_text(errors="replace"):
        if time.monotonic() > deadline:
            raise TimeoutError(f"{path.name}: no {text!r} within {timeout_s:g} s")
        time.sleep(0.05)  # polling a file another process writes, with a deadline


def daemon_stats(log: Path) -> dict[str, Any] | None:
    m = re.search(r"^cycle statistics: (.*)$", log.read_text(errors="replace"), re.M)
    return json.loads(m.group(1)) if m else None


def dashboard_progress(log: Path) -> dict[str, int]:
    """The dashboard's last `progress samples=N batches=N events=N gaps=N` line."""
    found = re.findall(r"^progress (.*)$", log.read_text(errors="replace"), re.M)
    if not found:
        return {}
    return {k: int(v) for k, v in re.findall(r"(\w+)=(\d+)", found[-1])}


def wait_dashboard(dash_log: Path, published: int, timeout_s: float) -> dict[str, int]:
    """The dashboard may still be ingesting the last batches: wait until it counted them."""
    deadline = time.monotonic() + timeout_s
    while True:
        prog = dashboard_progress(dash_log)
        if prog.get("samples", 0) >= published or time.monotonic() > deadline:
            return prog
        time.sleep(0.2)  # polling a log file written by another process

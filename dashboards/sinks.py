"""Where the dashboard's Rerun data goes: native viewer, web viewer on 127.0.0.1, and/or an .rrd file.

WHY not `rr.spawn()` / `rr.serve_web_viewer()`: spawn blocks ~11 s and silently fails without a
display, and the web/gRPC servers bind 0.0.0.0 by default. We start the `rerun` CLI ourselves
with `--bind 127.0.0.1` and host the gRPC server in-process with `GrpcServerSink(bind_ip=...)`.
Viewer processes are started BEFORE the recording and the Zenoh session exist (no fork after).
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path

import rerun as rr

LOOPBACK = "127.0.0.1"


def rerun_cli() -> str:
    """The real `rerun` binary of rerun-sdk, else `rerun` next to the interpreter or on PATH.

    WHY the binary: `.venv/bin/rerun` is a Python wrapper that runs it as a child, so terminating
    the wrapper would leave the viewer/server running.
    """
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin is not None:
        binary = Path(spec.origin).parent / "rerun"
        if binary.is_file() and os.access(binary, os.X_OK):
            return str(binary)
    here = Path(sys.executable).parent / "rerun"
    if here.exists():
        return str(here)
    found = shutil.which("rerun")
    if found is None:
        raise FileNotFoundError("the rerun CLI (from rerun-sdk) is not installed")
    return found


def has_display(env: dict[str, str] | None = None) -> bool:
    e = os.environ if env is None else env
    return bool(e.get("DISPLAY") or e.get("WAYLAND_DISPLAY"))


def grpc_url(port: int) -> str:
    return f"rerun+http://{LOOPBACK}:{port}/proxy"


def web_url(web_port: int, grpc_port: int) -> str:
    """The page to open: web viewer on loopback, told to connect to our loopback gRPC server."""
    return f"http://{LOOPBACK}:{web_port}/?url={urllib.parse.quote(grpc_url(grpc_port), safe='')}"


def wait_port(port: int, timeout_s: float, proc: subprocess.Popen[bytes] | None = None) -> None:
    """Poll until something accepts on 127.0.0.1:port (or the process died / deadline passed)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"viewer process exited with {proc.returncode} before listening on {port}")
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex((LOOPBACK, port)) == 0:
                return
        time.sleep(0.05)
    raise TimeoutError(f"nothing listens on {LOOPBACK}:{port} after {timeout_s} s")


def free_port() -> int:
    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


@dataclass(frozen=True, slots=True)
class SinkPlan:
    """What to open; `viewer` is native | web | server | none."""

    viewer: str
    save: Path | None
    grpc_port: int
    web_port: int


def plan_sinks(
    *,
    web: bool,
    save: Path | None,
    no_viewer: bool,
    grpc_port: int,
    web_port: int,
    env: dict[str, str] | None = None,
) -> SinkPlan:
    """Choose sinks: --web wins; a display gives the native viewer; headless without --save
    falls back to a loopback gRPC server (connect a viewer later); --save adds a file."""
    if web:
        viewer = "web"
    elif no_viewer:
        viewer = "none"
    elif has_display(env):
        viewer = "native"
    elif save is None:
        viewer = "server"
    else:
        viewer = "none"
    return SinkPlan(viewer=viewer, save=save, grpc_port=grpc_port, web_port=web_port)


@dataclass(slots=True)
class OpenSinks:
    """The started viewer process (if any) and the sinks to attach; `close()` stops what we started."""

    plan: SinkPlan
    procs: list[subprocess.Popen[bytes]] = field(default_factory=list)
    messages: list[str] = field(default_factory=list)

    def attach(self, rec: rr.RecordingStream) -> None:
        """Set the recording's sinks (call after start(), once the recording exists)."""
        sinks: list[rr.GrpcSink | rr.GrpcServerSink | rr.FileSink] = []
        p = self.plan
        if p.viewer == "native":
            sinks.append(rr.GrpcSink(grpc_url(p.grpc_port)))
        elif p.viewer in ("web", "server"):
            sinks.append(rr.GrpcServerSink(bind_ip=LOOPBACK, port=p.grpc_port))
        if p.save is not None:
            p.save.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(p.save)))
        if sinks:
            rec.set_sinks(*sinks)

    def close(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
        self.procs.clear()


def start(plan: SinkPlan) -> OpenSinks:
    """Start viewer processes the plan needs; record the URLs to print."""
    out = OpenSinks(plan)
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    if plan.viewer == "native":
        cmd = [rerun_cli(), "--bind", LOOPBACK, "--port", str(plan.grpc_port)]
        proc = subprocess.Popen(cmd, env=env, stdin=subprocess.DEVNULL)
        out.procs.append(proc)
        wait_port(plan.grpc_port, 20.0, proc)
        out.messages.append(f"native viewer listening on {grpc_url(plan.grpc_port)}")
    elif plan.viewer == "web":
        # The CLI only hosts the static viewer here; data comes from our in-process gRPC server.
        cmd = [
            rerun_cli(),
            "--serve-web",
            "--bind",
            LOOPBACK,
            "--web-viewer-port",
            str(plan.web_port),
            grpc_url(plan.grpc_port),
        ]
        proc = subprocess.Popen(
            cmd, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        out.procs.append(proc)
        wait_port(plan.web_port, 20.0, proc)
        out.messages.append(f"web viewer: {web_url(plan.web_port, plan.grpc_port)}")
    elif plan.viewer == "server":
        out.messages.append(
            f"no display: serving on {grpc_url(plan.grpc_port)} (run `rerun {grpc_url(plan.grpc_port)}`)"
        )
    if plan.save is not None:
        out.messages.append(f"recording to {plan.save}")
    return out

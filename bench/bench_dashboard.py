"""Dashboard CPU at 1 kHz: a real dashboard process fed over Zenoh (loopback) for 20 s.

Prints the dashboard's CPU time / wall time while telemetry flows (startup excluded) and whether
every sample arrived. Batches of 50 samples every 50 ms, as the daemon's publisher sends them.
Usage: .venv/bin/python bench/bench_dashboard.py [--seconds 20] [--sink save|server]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh
from procstat import cpu_s, rss_mb

from dashboards.sinks import free_port
from service.sample import CycleSample
from service.telemetry.schema import encode_batch, telemetry_key

REPO = Path(__file__).resolve().parents[1]


def samples(seq0: int, n: int) -> list[CycleSample]:
    out = []
    for seq in range(seq0, seq0 + n):
        t = seq * 1e-3
        q_d = np.array(
            [math.radians(20) * math.sin(math.pi / 18 * t), math.radians(20) * math.sin(math.pi / 10 * t)]
        )
        e = 1e-3 * np.sin(np.array([0.0, 1.0]) + 3 * t)
        w = np.full((2, 5), math.tanh(t))
        out.append(
            CycleSample(
                seq=seq, t_s=t, q_d_rad=q_d, q_rad=q_d + e, e_rad=e, r_rad_s=10 * e,
                tau_cmd_nm=0.1 * np.cos(q_d), tau_est_nm=10 * np.cos(q_d), current_cmd_a=0.3 * np.cos(q_d),
                signals={"u_robust_nm": 0.01 * e, "u_adaptive_nm": 0.02 * e, "w_z": w, "w_d": -w},
                period_s=1e-3, compute_latency_s=1e-4, deadline_missed=False, enabled=True,
            )
        )  # fmt: skip
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--sink", choices=("save", "server"), default="save")
    a = ap.parse_args()
    n_batches = int(a.seconds * 20)
    print(f"encoding {n_batches} batches of 50 samples ...", flush=True)
    payloads = [
        encode_batch(samples(k * 50, 50), robot="mrm2", joint_names=["joint1", "joint2"], dropped_total=0)
        for k in range(n_batches)
    ]
    port, grpc_port = free_port(), free_port()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    session = zenoh.open(conf)
    pub = session.declare_publisher(telemetry_key("mrm2"), congestion_control=zenoh.CongestionControl.BLOCK)
    tmp = tempfile.mkdtemp()
    sink_args = ["--save", f"{tmp}/bench.rrd"] if a.sink == "save" else ["--grpc-port", str(grpc_port)]
    cmd = [sys.executable, "-m", "dashboards.main", "dashboard", "--connect", f"tcp/127.0.0.1:{port}",
           "--progress", *sink_args]  # fmt: skip
    env = {**os.environ, "RERUN_ANALYTICS": "0", "PYTHONUNBUFFERED": "1"}
    env.pop("DISPLAY", None)
    dash = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, text=True)
    last = [0]
    ready = threading.Event()

    def reader() -> None:
        assert dash.stdout is not None
        for line in dash.stdout:
            if "ready" in line:
                ready.set()
            if line.startswith("progress samples="):
                last[0] = int(line.split()[1].split("=")[1])

    threading.Thread(target=reader, daemon=True).start()
    if not ready.wait(60):
        print("dashboard did not start")
        return 1
    deadline = time.monotonic() + 30
    while not getattr(pub.matching_status, "matching", False):
        if time.monotonic() > deadline:
            print("dashboard never subscribed")
            return 1
        time.sleep(0.01)
    cpu0, t0 = cpu_s(dash.pid), time.monotonic()
    rss: list[float] = []
    for k, p in enumerate(payloads):
        if k % 20 == 0:
            rss.append(rss_mb(dash.pid))
        # Absolute schedule: batch k leaves at t0 + 50 ms * (k + 1), like a 1 kHz loop's publisher.
        delay = t0 + 0.05 * (k + 1) - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        pub.put(p)
    wall = time.monotonic() - t0
    cpu1 = cpu_s(dash.pid)
    expected = n_batches * 50
    wait_until = time.monotonic() + 10
    while last[0] < expected and time.monotonic() < wait_until:
        time.sleep(0.05)
    dash.send_signal(signal.SIGTERM)
    rc = dash.wait(timeout=30)
    session.close()  # type: ignore[no-untyped-call]
    cpu = cpu1 - cpu0
    print(f"sink={a.sink} input=1000 samples/s (2 joints, 5 nodes) for {wall:.1f} s wall")
    print(f"dashboard CPU: {cpu:.2f} s = {100 * cpu / wall:.1f} % of one core")
    print(f"samples received: {last[0]} / {expected}; dashboard exit code {rc}")
    half = len(rss) // 2
    if half >= 2:
        slope = (rss[-1] - rss[half]) / ((len(rss) - 1 - half) / 3600.0)
        print(f"dashboard RSS {rss[0]:.0f} → {rss[half]:.0f} (half) → {rss[-1]:.0f} MB: {slope:+.0f} MB/h")
    return 0 if rc == 0 and last[0] == expected else 1


if __name__ == "__main__":
    sys.exit(main())

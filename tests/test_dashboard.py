"""The dashboard: URDF kinematics, the Zenoh -> Rerun bridge in a real process, sinks on loopback.

The end-to-end test publishes schema-v2 batches from a real Zenoh session on a free loopback port,
restarts that "daemon" (new session, sequence back to 0), leaves a gap, sends a second robot and
a malformed payload, then SIGTERMs the dashboard and reads its .rrd back with Rerun's own reader.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from dashboards import sinks
from dashboards.arm3d import ArmModel, UrdfError
from dashboards.main import add_dashboard_args
from service.sample import CycleSample
from service.telemetry.schema import alive_key, encode_batch, encode_event, events_key, telemetry_key

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable
RERUN = sinks.rerun_cli()
ENV = {**os.environ, "RERUN_ANALYTICS": "0", "PYTHONUNBUFFERED": "1"}
NODES = 5

# --------------------------------------------------------------------------- helpers


def make_samples(seq_first: int, n: int, joints: int = 2, period_s: float = 1e-3) -> list[CycleSample]:
    """n consecutive cycles of the paper's sines (plus a small error) at period_s."""
    out = []
    for k in range(n):
        seq = seq_first + k
        t = seq * period_s
        q_d = np.array(
            [math.radians(20) * math.sin(math.pi / (18 if j == 0 else 10) * t) for j in range(joints)]
        )
        e = 0.001 * np.sin(np.arange(joints) + 3 * t)
        w = (
            np.outer(np.arange(1.0, joints + 1), np.arange(1.0, NODES + 1)).astype(np.float64)
            * 0.01
            * math.tanh(t)
        )
        out.append(
            CycleSample(
                seq=seq,
                t_s=t,
                q_d_rad=q_d,
                q_rad=q_d + e,
                e_rad=e,
                r_rad_s=10 * e,
                tau_cmd_nm=0.1 * np.cos(np.arange(joints) + t),
                tau_est_nm=10 * np.cos(np.arange(joints) + t),
                current_cmd_a=0.3 * np.cos(np.arange(joints) + t),
                signals={
                    "u_robust_nm": 0.01 * np.ones(joints),
                    "u_adaptive_nm": 0.02 * np.ones(joints),
                    "w_z": w,
                    "w_d": -w,
                },
                period_s=period_s,
                compute_latency_s=1e-4,
                deadline_missed=seq % 500 == 0,
                enabled=True,
            )
        )
    return out


def batches(
    seq_first: int,
    n: int,
    *,
    robot: str = "mrm2",
    names: Sequence[str] = ("joint1", "joint2"),
    size: int = 50,
) -> Iterator[bytes]:
    for start in range(seq_first, seq_first + n, size):
        samples = make_samples(start, min(size, seq_first + n - start), joints=len(names))
        yield encode_batch(samples, robot=robot, joint_names=list(names), dropped_total=0)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def zconf(*, listen: str) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("listen/endpoints", json.dumps([listen]))
    c.insert_json5("connect/endpoints", "[]")
    return c


class Daemon:
    """A stand-in telemetry publisher: one Zenoh session = one daemon run (with a liveliness token)."""

    def __init__(self, port: int, robots: Sequence[str] = ("mrm2",)) -> None:
        self.session = zenoh.open(zconf(listen=f"tcp/127.0.0.1:{port}"))
        block = zenoh.CongestionControl.BLOCK  # the test must not lose data to its own flooding
        self.pubs = {
            r: self.session.declare_publisher(telemetry_key(r), congestion_control=block) for r in robots
        }
        self.events = self.session.declare_publisher(events_key(robots[0]), congestion_control=block)
        self.token = self.session.liveliness().declare_token(alive_key(robots[0]))

    def wait_matched(self, timeout_s: float = 20.0) -> None:
        deadline = time.monotonic() + timeout_s
        # matching_status is a MatchingStatus object in 1.10 (the stub says bool): read .matching.
        while not all(getattr(p.matching_status, "matching", False) for p in self.pubs.values()):
            assert time.monotonic() < deadline, "dashboard never subscribed"
            time.sleep(0.02)

    def close(self) -> None:
        self.token.undeclare()  # type: ignore[no-untyped-call]
        self.session.close()  # type: ignore[no-untyped-call]


class Proc:
    """A child process whose stdout lines are collected by a thread (no sleeps to synchronise)."""

    def __init__(self, args: list[str]) -> None:
        self.p = subprocess.Popen(
            args, cwd=REPO, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.put(line.rstrip("\n"))

    def wait_line(self, pred: object, timeout_s: float = 30.0) -> str:
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or (self.p.poll() is not None and self.lines.empty()):
                raise AssertionError("no matching line; output so far:\n" + "\n".join(self.seen[-40:]))
            try:
                line = self.lines.get(timeout=min(left, 0.5))
            except queue.Empty:
                continue
            self.seen.append(line)
            if callable(pred) and pred(line):
                return line

    def stop(self) -> int:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
        try:
            return self.p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.p.kill()
            raise


def progress_samples(line: str) -> int:
    if not line.startswith("progress samples="):
        return -1
    return int(line.split()[1].split("=")[1])


def read_rows(rrd: Path, entities: Sequence[str], index: str = "time") -> dict[str, Any]:
    """Rerun's own reader: entity -> pandas DataFrame of its rows on `index`."""
    import rerun as rr

    with rr.server.Server(host="127.0.0.1", datasets={"d": [str(rrd)]}) as srv:
        ds = srv.client().get_dataset("d")
        return {e: ds.filter_contents([e]).reader(index=index).to_pandas() for e in entities}


# --------------------------------------------------------------------------- URDF / kinematics

TEST_URDF = """<?xml version="1.0"?>
<robot name="t3">
  <link name="base"/><link name="a"/><link name="b"/><link name="c"/><link name="tool"/>
  <link name="rotor"/>
  <joint name="rot" type="continuous"><parent link="base"/><child link="rotor"/><axis xyz="0 0 1"/></joint>
  <joint name="j1" type="revolute"><parent link="base"/><child link="a"/>
    <origin xyz="0 0 0.1"/><axis xyz="0 0 1"/></joint>
  <joint name="j2" type="revolute"><parent link="a"/><child link="b"/>
    <origin xyz="0.2 0 0" rpy="1.5707963267948966 0 0"/><axis xyz="0 0 1"/></joint>
  <joint name="j3" type="prismatic"><parent link="b"/><child link="c"/>
    <origin xyz="0.3 0 0"/><axis xyz="1 0 0"/></joint>
  <joint name="tool_joint" type="fixed"><parent link="c"/><child link="tool"/><origin xyz="0.05 0 0"/></joint>
</robot>
"""


def test_fk_generic_chain_matches_hand_computation() -> None:
    # The drawn chain ends at the deepest named joint's link (c), so the fixed tool joint is off it.
    m = ArmModel(TEST_URDF, ["j1", "j2", "j3"])
    assert [j.name for j in m.chain] == ["j1", "j2", "j3"]
    pts = m.points(np.array([[0.0, 0.0, 0.0], [math.pi / 2, 0.0, 0.1], [0.0, math.pi / 2, 0.0]]))
    assert pts.shape == (3, 5, 3)
    np.testing.assert_allclose(
        pts[0], np.array([[0, 0, 0], [0, 0, 0.1], [0.2, 0, 0.1], [0.5, 0, 0.1], [0.5, 0, 0.1]]), atol=1e-9
    )
    # j1 = 90° about z turns the arm to +y; j3 slides 0.1 m further along the link.
    np.testing.assert_allclose(pts[1][-1], [0, 0.6, 0.1], atol=1e-9)
    # j2's frame is rolled 90° about x, so its z axis is world -y: j2 = +90° about -y lifts x to +z.
    np.testing.assert_allclose(pts[2][3], [0.2, 0.0, 0.4], atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-math.pi, math.pi), min_size=2, max_size=2))
def test_fk_keeps_link_lengths_of_the_project_urdf(q: list[float]) -> None:
    m = ArmModel.from_file(REPO / "config/urdf/mrm2.urdf", ["joint1", "joint2"])
    p = m.points(np.array([q]))[0]
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    np.testing.assert_allclose(seg, [0.30, 0.25], atol=1e-6)
    # Planar arm in x-z (axes along -y): nothing leaves the plane.
    np.testing.assert_allclose(p[:, 1], 0.0, atol=1e-9)


def test_fk_rejects_unusable_urdfs() -> None:
    with pytest.raises(UrdfError, match="not XML"):
        ArmModel("<robot", ["j1"])
    with pytest.raises(UrdfError, match="no movable joint"):
        ArmModel(TEST_URDF, ["elbow"])
    with pytest.raises(UrdfError, match="not on one serial chain"):
        ArmModel(TEST_URDF, ["rot", "j2"])


# --------------------------------------------------------------------------- sinks


def test_sink_plan() -> None:
    kw = {"grpc_port": 1, "web_port": 2}
    assert sinks.plan_sinks(web=True, save=None, no_viewer=False, env={}, **kw).viewer == "web"
    assert (
        sinks.plan_sinks(web=False, save=None, no_viewer=False, env={"DISPLAY": ":0"}, **kw).viewer
        == "native"
    )
    assert sinks.plan_sinks(web=False, save=None, no_viewer=False, env={}, **kw).viewer == "server"
    assert sinks.plan_sinks(web=False, save=Path("x.rrd"), no_viewer=False, env={}, **kw).viewer == "none"
    assert (
        sinks.web_url(9090, 9876)
        == "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876%2Fproxy"
    )


def _listeners(port: int) -> set[str]:
    """Local addresses listening on `port` (IPv4 and IPv6), from /proc/net/tcp*."""
    out = set()
    for name in ("tcp", "tcp6"):
        for line in Path(f"/proc/net/{name}").read_text().splitlines()[1:]:
            f = line.split()
            addr, p = f[1].rsplit(":", 1)
            if f[3] == "0A" and int(p, 16) == port:
                out.add(addr)
    return out


def test_web_sink_binds_loopback_only_and_serves_the_viewer(tmp_path: Path) -> None:
    grpc, web, zport = free_port(), free_port(), free_port()
    args = [
        PY,
        "-m",
        "dashboards.main",
        "dashboard",
        "--web",
        "--grpc-port",
        str(grpc),
        "--web-port",
        str(web),
    ]
    proc = Proc([*args, "--connect", f"tcp/127.0.0.1:{zport}"])
    try:
        url_line = proc.wait_line(lambda s: "web viewer: http" in s)
        url = url_line.split("web viewer: ", 1)[1]
        assert url == sinks.web_url(web, grpc)
        proc.wait_line(lambda s: "ready" in s)
        assert _listeners(grpc) == {"0100007F"} and _listeners(web) == {"0100007F"}
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        with opener.open(f"http://127.0.0.1:{web}/", timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read().lower()
    finally:
        assert proc.stop() == 0


def test_dashboard_args_have_documented_defaults() -> None:
    import argparse

    p = argparse.ArgumentParser()
    add_dashboard_args(p)
    a = p.parse_args([])
    assert (a.robot, a.web, a.save, a.grpc_port, a.web_port) == ("*", False, None, 9876, 9090)


# --------------------------------------------------------------------------- end to end


def test_dashboard_process_records_zenoh_telemetry_to_rrd(tmp_path: Path) -> None:
    port = free_port()
    rrd = tmp_path / "live.rrd"
    daemon = Daemon(port, robots=("mrm2", "mrm2b"))
    dash = Proc(
        [
            PY, "-m", "dashboards.main", "dashboard", "--connect", f"tcp/127.0.0.1:{port}",
            "--save", str(rrd),
            "--progress", "--arm-hz", "50", "--urdf", "config/urdf/mrm2.urdf", "--flush-ms", "50",
        ]
    )  # fmt: skip
    try:
        dash.wait_line(lambda s: "ready" in s)
        daemon.wait_matched()
        # Run 1: seq 0..1999 with batch 1000..1049 lost on the way (a gap), an event, a bad payload.
        for payload in batches(0, 2000):
            if b'"seq_first":1000,' not in payload:
                daemon.pubs["mrm2"].put(payload)
        for payload in batches(0, 300, robot="mrm2b", names=("jA",), size=100):
            daemon.pubs["mrm2b"].put(payload)
        daemon.events.put(
            encode_event(robot="mrm2", kind="fault", message="test fault", t_s=1.0, fields={"node": 2})
        )
        daemon.pubs["mrm2"].put(b'{"schema": 1, "robot": "mrm2"}')
        dash.wait_line(lambda s: progress_samples(s) >= 1950 + 300)
        # The daemon restarts: a new session on the same port, sequence numbers from 0 again.
        daemon.close()
        daemon = Daemon(port)
        daemon.wait_matched()
        for payload in batches(0, 500):
            daemon.pubs["mrm2"].put(payload)
        last = dash.wait_line(lambda s: progress_samples(s) >= 1950 + 300 + 500)
        assert (
            progress_samples(last) == 2750 and "gaps=1" in last and "restarts=1" in last and "bad=1" in last
        )
    finally:
        rc = dash.stop()
        daemon.close()
    assert rc == 0, "\n".join(dash.seen)
    verify = subprocess.run(
        [RERUN, "rrd", "verify", str(rrd)], env=ENV, capture_output=True, text=True, check=False
    )
    assert verify.returncode == 0, verify.stdout + verify.stderr

    j1 = "/mrm2/joints/joint1"
    ents = [
        f"{j1}/angle_deg",
        f"{j1}/error_deg",
        f"{j1}/torque_motor_nm",
        f"{j1}/torque_link_nm",
        f"{j1}/current_a",
        f"{j1}/w_z",
        "/mrm2/joints/joint2/w_d",
        "/mrm2/loop/period_ms",
        "/mrm2/loop/deadline_misses",
        "/mrm2/loop/dropped_total",
        "/mrm2/arm",
        "/mrm2/events",
        "/mrm2b/joints/jA/angle_deg",
    ]
    rows = read_rows(rrd, ents)
    n = {e: len(df) for e, df in rows.items()}
    for e in ents[:8]:
        assert n[e] == 1950 + 500, (e, n[e])
    assert n["/mrm2/loop/deadline_misses"] == 2450
    assert n["/mrm2/loop/dropped_total"] == 39 + 10  # one row per batch
    # Arm at 50 Hz of a 1 kHz stream: every 20th seq; run 1 lost 1000, 1020, 1040 in the gap.
    assert n["/mrm2/arm"] == (100 - 3) + 25
    assert n["/mrm2b/joints/jA/angle_deg"] == 300

    angle = rows[f"{j1}/angle_deg"]
    first = np.asarray(angle[f"{j1}/angle_deg:Scalars:scalars"].iloc[1], dtype=np.float64)
    q_d = make_samples(1, 1)[0].q_d_rad[0]
    np.testing.assert_allclose(
        first, [math.degrees(q_d), math.degrees(q_d + 0.001 * math.sin(3e-3))], rtol=1e-9
    )
    w = np.asarray(rows[f"{j1}/w_z"][f"{j1}/w_z:Scalars:scalars"].iloc[-1], dtype=np.float64)
    assert w.shape == (NODES,)

    texts = [str(t) for t in rows["/mrm2/events"]["/mrm2/events:TextLog:text"]]
    joined = "\n".join(texts)
    assert "gap: 50 samples missing (seq 1000..1049)" in joined
    assert "daemon restarted: seq 0 follows 1999" in joined
    assert "[fault] test fault" in joined and '"node": 2' in joined
    assert "bad telemetry payload" in joined
    assert "daemon mrm2 is alive" in joined


def test_save_segments_split_the_recording_without_losing_rows(tmp_path: Path) -> None:
    """--save-segment-min: a fresh RecordingStream per segment (bounds rerun's per-stream memory)."""
    port = free_port()
    rrd = tmp_path / "seg.rrd"
    daemon = Daemon(port)
    dash = Proc(
        [
            PY, "-m", "dashboards.main", "dashboard", "--connect", f"tcp/127.0.0.1:{port}",
            "--save", str(rrd), "--save-segment-min", "0.02", "--progress", "--flush-ms", "50",
        ]
    )  # fmt: skip
    try:
        dash.wait_line(lambda s: "ready" in s)
        daemon.wait_matched()
        for payload in batches(0, 1000):
            daemon.pubs["mrm2"].put(payload)
        dash.wait_line(lambda s: progress_samples(s) >= 1000)
        # The next rotation after those samples were ingested (on a slow machine others came first).
        dash.wait_line(lambda s: "recording continues in" in s)
        for payload in batches(1000, 1000):
            daemon.pubs["mrm2"].put(payload)
        dash.wait_line(lambda s: progress_samples(s) >= 2000)
    finally:
        rc = dash.stop()
        daemon.close()
    assert rc == 0, "\n".join(dash.seen)
    segments = [rrd, *sorted(tmp_path.glob("seg.[0-9][0-9][0-9].rrd"))]
    assert segments[1] == tmp_path / "seg.001.rrd"
    total = 0
    ent = "/mrm2/joints/joint1/angle_deg"
    for seg in segments:
        verify = subprocess.run([RERUN, "rrd", "verify", str(seg)], env=ENV, capture_output=True, text=True)
        assert verify.returncode == 0, verify.stdout + verify.stderr
        total += _rows_or_zero(seg, ent)
    assert total == 2000


def _rows_or_zero(rrd: Path, entity: str) -> int:
    """Rows of `entity`; 0 for a segment that rotated before any sample arrived (no time index)."""
    try:
        return len(read_rows(rrd, [entity])[entity])
    except ValueError as exc:
        if "does not exist" not in str(exc):
            raise
        return 0


def test_a_re_enable_is_not_a_restart_and_wall_time_keeps_running() -> None:
    """t_s is controller time: it stands still while disabled and restarts at 0 on enable.
    The bridge's clock is seq × period, and only seq going back means a new daemon."""
    import rerun as rr

    from dashboards.bridge import Bridge
    from service.telemetry.schema import decode_batch

    rec = rr.RecordingStream("test-bridge")
    rec.memory_recording()
    bridge = Bridge(rec, live=False, clock=lambda: 1000.0)
    first = make_samples(0, 100)
    disabled = [dataclasses.replace(s, t_s=first[-1].t_s, enabled=False) for s in make_samples(100, 100)]
    again = [dataclasses.replace(s, t_s=(s.seq - 200) * 1e-3) for s in make_samples(200, 100)]
    walls = []
    for chunk in (first, disabled, again):
        for k in range(0, 100, 25):
            payload = encode_batch(
                chunk[k : k + 25], robot="mrm2", joint_names=["joint1", "joint2"], dropped_total=0
            )
            bridge.ingest(decode_batch(payload), recv_unix_s=1000.0)
            walls.append(bridge._pending["mrm2"].segments[-1].wall_s)
    assert bridge.stats.restarts == 0 and bridge.stats.gaps == 0 and bridge.stats.samples == 300
    wall = np.concatenate(walls)
    np.testing.assert_allclose(np.diff(wall), 1e-3, rtol=1e-9)  # one period per cycle, disabled or not
    bridge.flush()

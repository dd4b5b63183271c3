"""Telemetry in its own process: the loop writes ring rows, the publisher process does Zenoh.

A real Zenoh session on loopback, the real worker process; the test plays the loop's side.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh
from support import free_port, make_sample, wait_until

from service.telemetry import client, schema
from service.telemetry.commands import Verb
from service.telemetry.link import RemoteCommand, TelemetryLink, TelemetryStartError, WorkerSpec
from service.telemetry.ring import RowLayout
from service.telemetry.rows import sample_layout
from service.telemetry.session import close_session, loopback_connector, open_session, undeclare
from service.telemetry.worker import RunningStats

ROBOT = "lnk"


def spec(zenoh_config: Path) -> WorkerSpec:
    return WorkerSpec(
        robot=ROBOT,
        joint_names=["joint1", "joint2"],
        nodes=[1, 2],
        signals={"u_robust_nm": [2], "u_adaptive_nm": [2], "w_z": [2, 5], "w_d": [2, 5]},
        signal_labels={"u_robust_nm": "robust term (N·m)"},
        zenoh_config=str(zenoh_config),
        batch_samples=50,
        batch_period_s=0.02,
        queue_samples=20_000,
        max_amplitude_deg=45.0,
        max_omega_rad_s=2.0,
        q_min_deg=[-60.0, -60.0],
        q_max_deg=[60.0, 60.0],
        controllers=["rbf_robust", "robust", "pd"],
    )


@pytest.fixture
def linked(tmp_path: Path) -> Iterator[tuple[TelemetryLink, zenoh.Session]]:
    port = free_port()
    cfg = tmp_path / "peer.json5"
    cfg.write_text(json.dumps({"mode": "peer", "scouting": {"multicast": {"enabled": False}},
                               "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}))  # fmt: skip
    link = TelemetryLink(spec(cfg)).start()
    session = open_session(loopback_connector(port))
    try:
        yield link, session
    finally:
        close_session(session)
        link.close()


def test_every_row_arrives_over_zenoh_in_order(linked: tuple[TelemetryLink, zenoh.Session]) -> None:
    link, session = linked
    got: list[int] = []
    sub = session.declare_subscriber(
        schema.telemetry_key(ROBOT),
        lambda s: got.extend(range(schema.decode_batch(s.payload.to_bytes()).seq_first,
                                   schema.decode_batch(s.payload.to_bytes()).seq_last + 1)),
    )  # fmt: skip
    wait_until(lambda: link.pid is not None, 5, "worker")
    time.sleep(0.5)  # the subscriber's declaration reaches the worker's session (Zenoh routing)
    for k in range(3000):
        link.offer(make_sample(k, k * 1e-3))
    wait_until(lambda: len(got) >= 3000, 20, "3000 samples")
    assert got == list(range(3000))
    undeclare(sub)


def test_status_is_answered_by_the_worker_without_the_loop(
    linked: tuple[TelemetryLink, zenoh.Session],
) -> None:
    """A status query costs the loop nothing: the worker answers from the rows it read, even while
    the loop's side does not run at all (here: never drains, never offers again)."""
    link, session = linked
    link.status(state="enabled", controller="rbf_robust", fault="")
    for k in range(500):
        s = make_sample(k, k * 1e-3)
        s.deadline_missed = k < 5
        link.offer(s)
    # the percentiles follow the counters within PERCENTILES_EVERY_S
    wait_until(lambda: _status(session).stats["window_cycles"] == 500, 10, "status to see 500 cycles")
    st = _status(session)
    assert st.state == "enabled" and st.controller == "rbf_robust"
    assert st.stats["deadline_misses"] == 5 and st.stats["window_cycles"] == 500
    assert st.stats["jitter_p99_s"] >= 0 and st.stats["telemetry"]["offered"] == 500


def _status(session: zenoh.Session) -> schema.Status:
    return client.status_on(session, robot=ROBOT, timeout_s=2.0)


def test_a_command_reaches_the_loop_and_its_answer_the_caller(
    linked: tuple[TelemetryLink, zenoh.Session],
) -> None:
    link, session = linked
    answers: list[dict[str, object]] = []
    caller = threading.Thread(target=lambda: answers.append(client.ctl_on(session, "estop", robot=ROBOT)))
    caller.start()
    deadline = time.monotonic() + 10
    taken: list[RemoteCommand] = []
    while not taken and time.monotonic() < deadline:
        taken = list(link.drain())  # the loop drains once per cycle
        time.sleep(0.001)
    assert [c.command.verb for c in taken] == [Verb.ESTOP]
    taken[0].reply(True)
    caller.join(10)
    assert answers == [{"ok": True}]
    # nobody drains: the caller hears the loop is not running, and the command, when the loop
    # finally looks, is refused as expired instead of acting late
    late = client.ctl_on(session, "enable", robot=ROBOT, timeout_s=3.0)
    assert late["ok"] is False and "timeout" in str(late["error"])
    assert list(link.drain()) == []  # it was in the pipe, and came out refused


def test_the_worker_leaves_when_the_daemon_dies(tmp_path: Path) -> None:
    """The alive token goes with the daemon: the worker exits when its pipe from the loop closes."""
    port = free_port()
    cfg = tmp_path / "peer.json5"
    cfg.write_text(json.dumps({"mode": "peer", "scouting": {"multicast": {"enabled": False}},
                               "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}))  # fmt: skip
    link = TelemetryLink(spec(cfg)).start()
    pid = link.pid
    assert pid is not None
    os.close(link._msg_w)  # what the kernel does when the daemon is killed
    link._msg_w = -1
    assert link._proc is not None and link._proc.wait(20) == 0
    link.close()


def test_a_dead_worker_never_stops_the_loop(linked: tuple[TelemetryLink, zenoh.Session]) -> None:
    link, _ = linked
    assert link.pid is not None
    os.kill(link.pid, signal.SIGKILL)
    assert link._proc is not None
    link._proc.wait(10)
    for k in range(100):  # rows and events keep being accepted, nothing raises
        link.offer(make_sample(k, 0.0))
        link.event("warning", "still running")
    assert link.stats.worker_lost
    assert list(link.drain()) == []


def test_an_unsafe_zenoh_config_is_a_start_error(tmp_path: Path) -> None:
    cfg = tmp_path / "bad.json5"
    cfg.write_text(json.dumps({"mode": "peer", "listen": {"endpoints": ["tcp/0.0.0.0:7447"]}}))
    with pytest.raises(TelemetryStartError, match=r"multicast|loopback"):
        TelemetryLink(spec(cfg)).start()


class _Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _rows(layout: RowLayout, first: int, periods_s: list[float]) -> np.ndarray:
    rows = np.zeros((len(periods_s), layout.width))
    rows[:, layout.offset("seq")] = np.arange(first, first + len(periods_s))
    rows[:, layout.offset("period_s")] = periods_s
    rows[:, layout.offset("deadline_missed")] = 1.0
    return rows


def test_status_counters_are_live_and_its_percentiles_are_refreshed_at_most_twice_a_second() -> None:
    """A query at any rate costs microseconds: the percentiles (6.7 ms of CPU over a full window)
    are recomputed only when rows came and their refresh interval passed."""
    layout = sample_layout(2, {"w_z": (2, 5)})
    clock = _Clock()
    stats = RunningStats(layout, 1e-3, percentiles_every_s=0.5, clock=clock)
    assert "period_p99_s" not in stats.snapshot()["stats"]  # no rows: no percentiles
    stats.add(_rows(layout, 0, [1e-3] * 100))
    first = stats.snapshot()["stats"]
    assert first["window_cycles"] == 100 and first["period_p99_s"] == pytest.approx(1e-3)
    assert first["percentiles_age_s"] == 0.0
    stats.add(_rows(layout, 100, [3e-3] * 100))
    clock.t += 0.2
    early = stats.snapshot()["stats"]
    assert early["cycles"] == 200 and early["deadline_misses"] == 200  # the counters: live
    assert early["window_cycles"] == 100 and early["period_p99_s"] == pytest.approx(1e-3)
    assert early["percentiles_age_s"] == pytest.approx(0.2)
    clock.t += 0.3
    late = stats.snapshot()["stats"]
    assert late["window_cycles"] == 200 and late["period_p99_s"] == pytest.approx(3e-3)
    assert late["jitter_max_s"] == pytest.approx(2e-3) and late["percentiles_age_s"] == 0.0
    clock.t += 5.0  # no rows since: nothing to recompute, the figures only age
    assert stats.snapshot()["stats"]["percentiles_age_s"] == pytest.approx(5.0)

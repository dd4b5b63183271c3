"""Telemetry over real Zenoh sessions on loopback: schema, safety check, lossless 1 kHz, stalls, liveliness.

Producers run in spawned processes (never fork after zenoh.open). Ports are picked free per test;
7447 is never used here.
"""

from __future__ import annotations

import gc
import itertools
import json
import math
import multiprocessing as mp
import os
import signal
import socket
import statistics
import threading
import time
from array import array
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st
from support import make_sample

from service.telemetry import client, schema
from service.telemetry.publisher import (
    WAIT_BEFORE_DROP_KEY,
    WAIT_BEFORE_DROP_US,
    ZenohTelemetry,
    publisher_overrides,
)
from service.telemetry.session import (
    CLIENT_LOOPBACK,
    PEER_LOOPBACK,
    ROUTER_TLS,
    UnsafeZenohConfig,
    close_session,
    is_loopback_endpoint,
    load_config,
    loopback_connector,
    loopback_peer,
    open_session,
)

JOINTS = ("joint1", "joint2")
NODES = 5
CTX = mp.get_context("spawn")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    assert port != 7447
    return port


def wait_until(pred: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.005)


# --------------------------------------------------------------------------- schema


finite = st.floats(-1e6, 1e6, allow_nan=False)


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(1, 60),
    n_joints=st.integers(1, 4),
    nodes=st.integers(0, 6),
    first=st.integers(0, 2**40),
    value=finite,
    nan_at=st.none() | st.integers(0, 59),
)
def test_batch_roundtrip(
    n: int, n_joints: int, nodes: int, first: int, value: float, nan_at: int | None
) -> None:
    samples = [make_sample(first + i, value + i, n_joints, nodes) for i in range(n)]
    if nan_at is not None and nan_at < n:
        samples[nan_at].q_rad = np.full(n_joints, math.nan)
    names = [f"j{i}" for i in range(n_joints)]
    payload = schema.encode_batch(samples, robot="r1", joint_names=names, dropped_total=3)
    json.loads(payload, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))
    b = schema.decode_batch(payload)
    assert (b.robot, b.seq_first, b.seq_last, b.n_samples, b.dropped_total) == (
        "r1",
        first,
        first + n - 1,
        n,
        3,
    )
    assert b.joint_names == tuple(names)
    assert b.signal_layout == (
        ("u_robust_nm", "u_robust_nm", 0),
        ("u_adaptive_nm", "u_adaptive_nm", 0),
        ("w_z", "w_z", nodes),
        ("w_d", "w_d", nodes),
    )
    for name in schema.JOINT_FIELDS:
        expect = np.array([getattr(s, name) for s in samples]).T
        np.testing.assert_array_equal(b.joints[name], expect)
    for name in ("u_robust_nm", "u_adaptive_nm"):
        np.testing.assert_array_equal(b.joints[name], np.array([s.signals[name] for s in samples]).T)
    for name in ("w_z", "w_d"):
        expect = np.transpose(np.array([s.signals[name] for s in samples]), (1, 2, 0))
        np.testing.assert_array_equal(b.weights[name], expect)
    np.testing.assert_array_equal(b.t_s, [s.t_s for s in samples])
    assert b.deadline_missed.tolist() == [s.deadline_missed for s in samples]
    assert b.enabled.tolist() == [s.enabled for s in samples]


def test_encode_refuses_gaps_and_empty() -> None:
    with pytest.raises(ValueError, match="contiguous"):
        schema.encode_batch(
            [make_sample(0, 0), make_sample(2, 0)], robot="r", joint_names=JOINTS, dropped_total=0
        )
    with pytest.raises(ValueError, match="empty"):
        schema.encode_batch([], robot="r", joint_names=JOINTS, dropped_total=0)
    with pytest.raises(ValueError, match="per sample"):
        schema.encode_batch([make_sample(0, 0)], robot="r", joint_names=("a",), dropped_total=0)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=200) | st.text(max_size=200).map(str.encode))
def test_decode_garbage_raises_schema_error(raw: bytes) -> None:
    for decode in (schema.decode_batch, schema.decode_event, schema.decode_status):
        with pytest.raises(schema.SchemaError):
            decode(raw)


def test_decode_refuses_other_version_and_bad_shapes() -> None:
    good = json.loads(
        schema.encode_batch([make_sample(5, 0.0)], robot="r", joint_names=JOINTS, dropped_total=0)
    )
    mutate: Callable[[dict[str, Any]], object]
    for mutate in (
        lambda m: m.update(schema=1),  # v1: the paper's fixed signals
        lambda m: m.update(seq_last=m["seq_last"] + 1),  # claims 2 samples, carries 1
        lambda m: m["joints"].pop("q_rad"),
        lambda m: m["weights"].update(w_z=[[1.0]]),
        lambda m: m["weights"].update(w_z=[[[1.0]], [[1.0], [2.0]]]),  # ragged nodes
        lambda m: m["joints"].update(u_robust_nm=[1.0, 2.0]),  # a signal must be (joints, N)
        lambda m: m.pop("weights"),
        lambda m: m.update(labels={"w_z": 3}),
        lambda m: m.update(enabled=[2]),
        lambda m: m.update(seq_first=True),
    ):
        bad = json.loads(json.dumps(good))
        mutate(bad)
        with pytest.raises(schema.SchemaError):
            schema.decode_batch(json.dumps(bad).encode())


def test_keys_and_event_roundtrip() -> None:
    assert schema.telemetry_key("mrm2") == "mrm/mrm2/telemetry"
    assert schema.telemetry_key("*") == "mrm/*/telemetry"
    assert schema.cmd_key("mrm2", "estop") == "mrm/mrm2/cmd/estop"
    assert schema.robot_from_key("mrm/abc/events") == "abc"
    for bad in ("a/b", "", "x*"):
        with pytest.raises(ValueError):
            schema.telemetry_key(bad)
    with pytest.raises(ValueError):
        schema.cmd_key("r", "launch")
    raw = schema.encode_event(
        robot="r", kind="fault", message="m", t_s=1.5, fields={"node": np.int64(3), "x": math.inf}
    )
    ev = schema.decode_event(raw)
    assert (ev.kind, ev.t_s, ev.fields) == ("fault", 1.5, {"node": 3, "x": None})


# --------------------------------------------------------------------------- session safety


def test_shipped_configs_are_checked() -> None:
    load_config(PEER_LOOPBACK)
    load_config(CLIENT_LOOPBACK)
    cfg = load_config(ROUTER_TLS)  # passes only because it opts in explicitly
    listen = json.loads(cfg.get_json("listen/endpoints"))
    assert not all(is_loopback_endpoint(e) for e in listen)
    text = ROUTER_TLS.read_text()
    assert "allow_non_loopback: true" in text and "0.0.0.0" not in text.split("never")[0]
    peer = json.loads(load_config(PEER_LOOPBACK).get_json("listen/endpoints"))
    assert peer == ["tcp/127.0.0.1:7447"]


@pytest.mark.parametrize(
    ("cfg", "problem"),
    [
        ({}, "multicast"),
        (
            {"scouting": {"multicast": {"enabled": True}}, "listen": {"endpoints": ["tcp/127.0.0.1:1"]}},
            "multicast",
        ),
        ({"scouting": {"multicast": {"enabled": False}}}, r"tcp/\[::\]:0"),  # peer default listens everywhere
        (
            {"scouting": {"multicast": {"enabled": False}}, "listen": {"endpoints": ["tcp/0.0.0.0:1"]}},
            "0.0.0.0",
        ),
        (
            {
                "scouting": {"multicast": {"enabled": False}},
                "listen": {"endpoints": {"peer": ["tcp/10.0.0.1:1"]}},
            },
            "10.0.0.1",
        ),
        (
            {
                "mode": "client",
                "scouting": {"multicast": {"enabled": False}},
                "connect": {"endpoints": ["tcp/example.org:1"]},
            },
            "example.org",
        ),
        (
            {
                "metadata": {"mrm_hil": {"allow_multicast": True}},
                "listen": {"endpoints": ["udp/192.168.1.1:1"]},
            },
            "192.168.1.1",
        ),
    ],
)
def test_unsafe_configs_refused(cfg: dict[str, Any], problem: str) -> None:
    with pytest.raises(UnsafeZenohConfig, match=problem):
        load_config(cfg)


def test_opt_in_and_overrides() -> None:
    opted = {
        "metadata": {"mrm_hil": {"allow_non_loopback": True}},
        "scouting": {"multicast": {"enabled": False}},
        "listen": {"endpoints": ["tcp/192.168.1.1:1"]},
    }
    load_config(opted)
    with pytest.raises(UnsafeZenohConfig):  # opting into the network does not opt into multicast
        load_config({**opted, "scouting": {"multicast": {"enabled": True}}})
    with pytest.raises(UnsafeZenohConfig):  # overrides are checked too
        load_config(PEER_LOOPBACK, overrides={"listen/endpoints": ["tcp/0.0.0.0:9"]})
    assert is_loopback_endpoint("tcp/[::1]:7447") and is_loopback_endpoint("tls/localhost:1#iface=lo")
    assert is_loopback_endpoint("unixsock-stream//tmp/x.sock")
    assert not is_loopback_endpoint("tcp/[::]:7447") and not is_loopback_endpoint("garbage")


def test_the_publisher_waits_for_room_before_zenoh_drops_a_batch_unless_told_otherwise(
    tmp_path: Path,
) -> None:
    """Zenoh's own 1 ms lost a batch to a dashboard held up a few ms (one of ten 60 s runs): the
    publisher's session waits 50 ms, unless the user's file, dict or overrides name the setting.
    The key must exist in this Zenoh (an unknown one raises)."""
    config = load_config(PEER_LOOPBACK, overrides=publisher_overrides(PEER_LOOPBACK, None))
    assert config.get_json(WAIT_BEFORE_DROP_KEY) == str(WAIT_BEFORE_DROP_US)
    mine = load_config(
        PEER_LOOPBACK, overrides=publisher_overrides(PEER_LOOPBACK, {WAIT_BEFORE_DROP_KEY: 1000})
    )
    assert mine.get_json(WAIT_BEFORE_DROP_KEY) == "1000"
    wait = {"congestion_control": {"drop": {"wait_before_drop": 2000}}}
    users = {**loopback_peer(free_port()), "transport": {"link": {"tx": {"queue": wait}}}}
    assert publisher_overrides(users, None) == {}
    assert load_config(users).get_json(WAIT_BEFORE_DROP_KEY) == "2000"
    file = tmp_path / "daemon.json5"
    file.write_text(json.dumps(users))
    assert publisher_overrides(file, None) == {}
    assert WAIT_BEFORE_DROP_KEY in publisher_overrides(loopback_peer(free_port()), None)


# --------------------------------------------------------------------------- in-process publisher behaviour


@pytest.fixture
def sub_session() -> Iterator[tuple[int, zenoh.Session]]:
    port = free_port()
    sess = open_session(loopback_connector(port))
    yield port, sess
    close_session(sess)


def _collect(sess: zenoh.Session, key: str) -> tuple[list[bytes], Any]:
    got: list[bytes] = []
    sub = sess.declare_subscriber(key, lambda s: got.append(s.payload.to_bytes()))
    return got, sub


def test_full_queue_drops_and_counts_then_close_flushes(sub_session: tuple[int, zenoh.Session]) -> None:
    port, sess = sub_session
    got, _sub = _collect(sess, schema.telemetry_key("q"))
    # batch_samples > capacity and a long period: the thread sleeps, so the queue fills deterministically.
    tel = ZenohTelemetry(
        loopback_peer(port),
        robot="q",
        joint_names=JOINTS,
        batch_samples=1000,
        batch_period_s=5.0,
        queue_samples=10,
    )
    try:
        wait_until(lambda: tel.has_subscribers, 10, "subscriber match")
        for i in range(100):
            tel.offer(make_sample(i, i * 1e-3))
        assert tel.stats()["dropped"] == 90 and tel.queue_depth == 10 and tel.stats()["max_queue_depth"] == 10
    finally:
        tel.close()
    stats = tel.stats()
    assert (stats["offered"], stats["published"], stats["dropped"]) == (100, 10, 90)
    tel.offer(make_sample(100, 0.1))  # after close: counted, not queued, no exception
    assert tel.stats()["dropped"] == 91
    wait_until(lambda: len(got) >= 1, 5, "flushed batch")
    b = schema.decode_batch(got[0])
    assert (b.seq_first, b.seq_last, b.dropped_total) == (0, 9, 90)


def test_gap_in_queue_splits_batches(sub_session: tuple[int, zenoh.Session]) -> None:
    port, sess = sub_session
    got, _sub = _collect(sess, schema.telemetry_key("g"))
    tel = ZenohTelemetry(
        loopback_peer(port), robot="g", joint_names=JOINTS, batch_samples=50, batch_period_s=0.02
    )
    try:
        wait_until(lambda: tel.has_subscribers, 10, "subscriber match")
        for seq in [*range(0, 30), *range(40, 60)]:  # the loop skipped 30..39
            tel.offer(make_sample(seq, seq * 1e-3))
        wait_until(lambda: tel.stats()["published"] == 50, 5, "publication")
    finally:
        tel.close()
    ranges = sorted((b.seq_first, b.seq_last) for b in map(schema.decode_batch, got))
    assert ranges == [(0, 29), (40, 59)]


def test_events_status_and_liveliness_in_process(sub_session: tuple[int, zenoh.Session]) -> None:
    port, sess = sub_session
    events, _sub = _collect(sess, schema.events_key("e"))
    alive: list[zenoh.SampleKind] = []
    _ls = sess.liveliness().declare_subscriber(
        schema.alive_key("e"), lambda s: alive.append(s.kind), history=True
    )
    state = {"state": "enabled", "controller": "pd", "cycles": 42, "stats": {"misses": 1}}
    tel = ZenohTelemetry(loopback_peer(port), robot="e", joint_names=JOINTS, status_provider=lambda: state)
    try:
        wait_until(lambda: zenoh.SampleKind.PUT in alive, 10, "liveliness token")
        tel.offer(make_sample(0, 12.5))
        tel.event("fault", "node 3 silent", node=3)
        tel.event("bogus", "x", t_s=1.0)
        wait_until(lambda: len(events) == 2, 5, "events")
        first, second = (schema.decode_event(e) for e in events)
        assert (first.kind, first.message, first.fields, first.t_s) == (
            "fault",
            "node 3 silent",
            {"node": 3},
            12.5,
        )
        assert (second.kind, second.fields, second.t_s) == ("warning", {"given_kind": "bogus"}, 1.0)
        st_ = client.status_on(sess, robot="e", timeout_s=2)
        assert (st_.state, st_.controller, st_.cycles, st_.stats["misses"]) == ("enabled", "pd", 42, 1)
        assert st_.stats["telemetry"]["offered"] == 1
        state["state"] = "exploded"  # invalid state -> error reply, not a crash
        with pytest.raises(RuntimeError, match="status unavailable"):
            client.status_on(sess, robot="e", timeout_s=2)
    finally:
        tel.close()
    wait_until(lambda: zenoh.SampleKind.DELETE in alive, 5, "token undeclared at close")


# --------------------------------------------------------------------------- cross-process: 1 kHz producer


def _producer(
    cfg: dict[str, Any],
    robot: str,
    n_cycles: int,
    wait_for_subscriber: bool,
    phase: Any,
    counter: Any,
    stop: Any,
    out: Any,
) -> None:
    """A synthetic 1 kHz loop offering CycleSamples; reports per-cycle offer cost and lateness."""
    tel = ZenohTelemetry(cfg, robot=robot, joint_names=JOINTS)
    if wait_for_subscriber:
        deadline = time.monotonic() + 20
        while not tel.has_subscribers and time.monotonic() < deadline:
            time.sleep(0.01)
    out.put(("ready", None))
    period = 1e-3
    gc.disable()
    cost_us, late_us, phases = array("d"), array("d"), array("b")
    t0 = time.perf_counter()
    deadline = t0 + period
    seq = 0
    while seq < n_cycles and not stop.is_set():
        remaining = deadline - time.perf_counter()
        if remaining > 3e-4:
            time.sleep(remaining - 2e-4)
        while time.perf_counter() < deadline:
            pass
        wake = time.perf_counter()
        sample = make_sample(seq, wake - t0)
        c0 = time.perf_counter()
        tel.offer(sample)
        c1 = time.perf_counter()
        cost_us.append((c1 - c0) * 1e6)
        late_us.append((wake - deadline) * 1e6)
        phases.append(phase.value)
        seq += 1
        counter.value = seq
        deadline += period
        if wake - deadline > 0.02:  # resynchronise after a long stall instead of bursting
            deadline = wake + period
    gc.enable()
    tel.flush(10)
    out.put(
        (
            "done",
            {"stats": tel.stats(), "cost_us": list(cost_us), "late_us": list(late_us), "phase": list(phases)},
        )
    )
    if wait_for_subscriber:
        # Stay alive (token declared) until the test SIGKILLs us. Plain sleep: a process killed
        # inside mp.Event.wait() leaves the Event's semaphores locked for everyone else.
        time.sleep(60)
    tel.close()


def _offer_then_close(cfg: dict[str, Any], robot: str, n_cycles: int, out: Any) -> None:
    """A daemon's last seconds: offer at ~1 kHz, then close() and exit at once (SIGTERM path)."""
    tel = ZenohTelemetry(cfg, robot=robot, joint_names=JOINTS)
    deadline = time.monotonic() + 20
    while not tel.has_subscribers and time.monotonic() < deadline:
        time.sleep(0.01)
    for seq in range(n_cycles):
        tel.offer(make_sample(seq, seq * 1e-3))
        time.sleep(1e-3)  # the producer's pace, not a synchronisation
    tel.close()
    out.put(("closed", tel.stats()))


def test_the_last_batches_arrive_although_the_daemon_closes_right_after() -> None:
    """close() publishes what is queued before the session goes: nothing lost on SIGTERM."""
    port = free_port()
    robot = "tail"
    n_cycles = 2000
    sess = open_session(loopback_connector(port))
    seqs: list[tuple[int, int]] = []
    last = threading.Event()

    def on_batch(s: zenoh.Sample) -> None:
        b = schema.decode_batch(s.payload.to_bytes())
        seqs.append((b.seq_first, b.seq_last))
        if b.seq_last == n_cycles - 1:
            last.set()

    _sub = sess.declare_subscriber(schema.telemetry_key(robot), on_batch)
    out = CTX.Queue()
    proc = CTX.Process(
        target=_offer_then_close, args=(loopback_peer(port), robot, n_cycles, out), daemon=True
    )
    proc.start()
    try:
        stats = _get(out, "closed", 60)
        proc.join(10)
        assert stats["published"] == n_cycles and stats["dropped"] == 0
        assert last.wait(5), (
            f"the tail never arrived: got up to seq {max(s[1] for s in seqs) if seqs else None}"
        )
        assert sum(b - a + 1 for a, b in seqs) == n_cycles
    finally:
        if proc.is_alive():
            proc.kill()
        close_session(sess)


def _stall_subscriber(cfg: dict[str, Any], robot: str, ready: Any) -> None:
    sess = open_session(cfg)
    got = [0]

    def on_sample(_s: zenoh.Sample) -> None:
        got[0] += 1
        ready.set()

    _sub = sess.declare_subscriber(schema.telemetry_key(robot), on_sample)
    while True:
        time.sleep(1)


def _get(out: Any, tag: str, timeout_s: float) -> Any:
    kind, value = out.get(timeout=timeout_s)
    assert kind == tag, (kind, tag)
    return value


def test_10s_at_1khz_lossless_across_processes_and_token_gone_on_sigkill() -> None:
    port = free_port()
    robot = "lossless"
    n_cycles = 10_000
    sess = open_session(loopback_connector(port))
    batches: list[tuple[int, int, int]] = []
    last_seq = threading.Event()

    def on_batch(s: zenoh.Sample) -> None:
        b = schema.decode_batch(s.payload.to_bytes())
        batches.append((b.seq_first, b.seq_last, b.dropped_total))
        if b.seq_last == n_cycles - 1:
            last_seq.set()

    alive, gone = threading.Event(), threading.Event()

    def on_alive(s: zenoh.Sample) -> None:
        (alive if s.kind == zenoh.SampleKind.PUT else gone).set()

    _sub = sess.declare_subscriber(schema.telemetry_key(robot), on_batch)
    _ls = sess.liveliness().declare_subscriber(schema.alive_key(robot), on_alive, history=True)
    # Keep references to every shared object until the child has started (they are unlinked on GC).
    out, stop, phase, counter = CTX.Queue(), CTX.Event(), CTX.Value("i", 0), CTX.Value("l", 0)
    proc = CTX.Process(
        target=_producer,
        args=(loopback_peer(port), robot, n_cycles, True, phase, counter, stop, out),
        daemon=True,
    )
    proc.start()
    try:
        _get(out, "ready", 30)
        assert alive.wait(10), "liveliness token not seen"
        report = _get(out, "done", 40)
        assert last_seq.wait(10), "last batch never arrived"
        assert report["stats"]["dropped"] == 0 and report["stats"]["published"] == n_cycles
        batches.sort()
        assert batches[0][0] == 0 and batches[-1][1] == n_cycles - 1
        for (_, prev_last, _), (first, _, dropped) in itertools.pairwise(batches):
            assert first == prev_last + 1, f"gap after seq {prev_last}"
            assert dropped == 0
        assert sum(last - first + 1 for first, last, _ in batches) == n_cycles
        assert not gone.is_set()
        t_kill = time.monotonic()
        os.kill(proc.pid or 0, signal.SIGKILL)
        assert gone.wait(5), "liveliness token still present 5 s after SIGKILL"
        print(f"token gone {1e3 * (time.monotonic() - t_kill):.1f} ms after SIGKILL; {len(batches)} batches")
    finally:
        if proc.is_alive():
            proc.kill()
        proc.join(5)
        close_session(sess)


def test_no_subscriber_and_stalled_subscriber_do_not_change_loop_timing() -> None:
    port = free_port()
    robot = "stall"
    phase, counter, stop, out = CTX.Value("i", 0), CTX.Value("l", 0), CTX.Event(), CTX.Queue()
    proc = CTX.Process(
        target=_producer,
        args=(loopback_peer(port), robot, 10**9, False, phase, counter, stop, out),
        daemon=True,
    )
    ready = CTX.Event()
    sub = CTX.Process(target=_stall_subscriber, args=(loopback_connector(port), robot, ready), daemon=True)
    proc.start()
    try:
        _get(out, "ready", 30)
        base = counter.value
        wait_until(lambda: counter.value - base >= 2000, 30, "phase 0: no subscriber")
        sub.start()
        assert ready.wait(20), "subscriber process got no telemetry"
        phase.value = 1
        base = counter.value
        wait_until(lambda: counter.value - base >= 2000, 30, "phase 1: live subscriber")
        os.kill(sub.pid or 0, signal.SIGSTOP)
        phase.value = 2
        base = counter.value
        wait_until(lambda: counter.value - base >= 3000, 30, "phase 2: stalled subscriber")
        stop.set()
        report = _get(out, "done", 30)
    finally:
        stop.set()
        if sub.pid is not None:
            os.kill(sub.pid, signal.SIGKILL)
            sub.join(5)
        proc.join(15)
        if proc.is_alive():
            proc.kill()
    cost = {
        p: [c for c, ph in zip(report["cost_us"], report["phase"], strict=True) if ph == p] for p in range(3)
    }
    late = {
        p: [c for c, ph in zip(report["late_us"], report["phase"], strict=True) if ph == p] for p in range(3)
    }
    med_cost = {p: statistics.median(v) for p, v in cost.items()}
    med_late = {p: statistics.median(v) for p, v in late.items()}
    print(f"offer median µs per phase {med_cost}; lateness median µs {med_late}; stats {report['stats']}")
    for p in (1, 2):
        assert med_cost[p] <= 3.0 * med_cost[0] + 5.0, f"offer() cost changed in phase {p}: {med_cost}"
        assert med_late[p] <= 3.0 * med_late[0] + 50.0, f"loop lateness changed in phase {p}: {med_late}"
    assert max(max(v) for v in cost.values()) < 1e5  # no single offer() stalled anywhere near 0.1 s


def test_ctl_without_daemon_reports_no_reply() -> None:
    port = free_port()
    reply = client.ctl(
        "estop", robot="nobody", zenoh_config=loopback_connector(port, mode="client"), timeout_s=0.5
    )
    assert reply["ok"] is False and reply["error"].startswith("no reply")
    assert client.ctl("launch", robot="x")["error"].startswith("unknown verb")

"""Remote commands end to end over real Zenoh sessions on loopback, with a loop stand-in thread."""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
import zenoh
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from service.controllers.params import TrajectoryParams
from service.telemetry import client, schema
from service.telemetry.commands import (
    Command,
    CommandError,
    CommandInbox,
    CommandServer,
    ControllerArgs,
    PendingCommand,
    TrajectoryLimits,
    Verb,
    parse_payload,
    validate_command,
)
from service.telemetry.session import close_session, loopback_connector, loopback_peer, open_session

LIMITS = TrajectoryLimits(
    n_joints=2, max_amplitude_deg=30.0, max_omega_rad_s=1.0, q_min_deg=[-45, -45], q_max_deg=[45, 45]
)
CONTROLLERS = ("rbf_robust", "robust", "pd")
GOOD_TRAJ = {"amplitude_deg": [20.0, 20.0], "omega_rad_s": [0.17, 0.31]}


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class LoopStandIn:
    """Drains the inbox once per ~1 ms 'cycle' and enforces the loop's own rules."""

    def __init__(self, inbox: CommandInbox) -> None:
        self.inbox = inbox
        self.state = "disabled"
        self.controller = "rbf_robust"
        self.trajectory: TrajectoryParams | None = None
        self.cycle = 0
        self.applied: list[tuple[int, Command]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> LoopStandIn:
        self._thread.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._stop.set()
        self._thread.join(5)

    def _run(self) -> None:
        while not self._stop.wait(0.001):
            self.cycle += 1
            for pending in self.inbox.drain():
                ok, error = self.apply(pending.command)
                self.applied.append((self.cycle, pending.command))
                pending.reply(ok, error)

    def apply(self, cmd: Command) -> tuple[bool, str | None]:
        match cmd:
            case Command(verb=Verb.ESTOP):
                self.state = "fault"
            case Command(verb=Verb.CLEAR):
                if self.state != "fault":
                    return False, "nothing to clear"
                self.state = "disabled"
            case Command(verb=Verb.ENABLE):
                if self.state == "fault":
                    return False, "clear the fault first"
                self.state = "enabled"
            case Command(verb=Verb.DISABLE):
                self.state = "disabled"
            case Command(verb=Verb.CONTROLLER, args=ControllerArgs(name=name)):
                if self.state != "disabled":
                    return False, "controller change only while disabled"
                self.controller = name
            case Command(verb=Verb.TRAJECTORY, args=TrajectoryParams() as params):
                self.trajectory = params
            case _:
                return False, f"unhandled {cmd}"
        return True, None


@pytest.fixture(scope="module")
def served() -> Iterator[tuple[CommandServer, zenoh.Session]]:
    port = free_port()
    server_sess = open_session(loopback_peer(port))
    server = CommandServer(
        server_sess, robot="cmd", limits=LIMITS, controllers=CONTROLLERS, reply_timeout_s=0.3
    )
    client_sess = open_session(loopback_connector(port, mode="client"), retry_for_s=5)
    yield server, client_sess
    close_session(client_sess)
    server.close()
    close_session(server_sess)


def ctl(sess: zenoh.Session, verb: str, payload: Any = None) -> dict[str, Any]:
    return client.ctl_on(sess, verb, payload, robot="cmd", timeout_s=3)


def test_every_verb_end_to_end(served: tuple[CommandServer, zenoh.Session]) -> None:
    server, sess = served
    with LoopStandIn(server.inbox) as loop:
        assert ctl(sess, "enable") == {"ok": True} and loop.state == "enabled"
        refused = ctl(sess, "controller", {"name": "pd"})
        assert refused == {"ok": False, "error": "controller change only while disabled"}
        assert loop.controller == "rbf_robust"
        assert ctl(sess, "disable") == {"ok": True} and loop.state == "disabled"
        assert ctl(sess, "controller", {"name": "pd"}) == {"ok": True} and loop.controller == "pd"
        assert ctl(sess, "trajectory", {**GOOD_TRAJ, "offset_deg": [5, -5]}) == {"ok": True}
        assert loop.trajectory is not None and loop.trajectory.offset_deg == [5.0, -5.0]
        assert ctl(sess, "enable") == {"ok": True}
        assert ctl(sess, "estop", {}) == {"ok": True} and loop.state == "fault"
        assert ctl(sess, "enable")["ok"] is False and loop.state == "fault"
        assert ctl(sess, "clear") == {"ok": True} and loop.state == "disabled"
        verbs = [c.verb.value for _, c in loop.applied]
    assert set(verbs) == set(schema.CMD_VERBS)


def test_no_loop_times_out_and_the_command_is_withdrawn(served: tuple[CommandServer, zenoh.Session]) -> None:
    server, sess = served
    reply = ctl(sess, "enable")
    assert reply["ok"] is False and reply["error"].startswith("timeout: loop not running")
    # A loop that starts later must not execute the stale "enable".
    assert list(server.inbox.drain()) == []


def _assert_refused(server: CommandServer, sess: zenoh.Session, verb: str, raw: bytes) -> None:
    before = server.rejected
    replies = list(sess.get(schema.cmd_key("cmd", verb), payload=raw, timeout=3))
    assert len(replies) == 1 and replies[0].ok is not None
    reply = json.loads(replies[0].ok.payload.to_bytes())
    assert reply["ok"] is False and isinstance(reply["error"], str) and reply["error"]
    assert not reply["error"].startswith(("timeout", "busy")), reply  # refused by validation, not by the loop
    assert server.rejected == before + 1
    assert len(server.inbox) == 0


def _accepted(verb: str, raw: bytes) -> bool:
    try:
        validate_command(verb, raw, limits=LIMITS, controllers=CONTROLLERS)
    except CommandError:
        return False
    return True


json_leaf = (
    st.none()
    | st.booleans()
    | st.integers(-(10**6), 10**6)
    | st.floats(allow_nan=False)
    | st.text(max_size=8)
)
json_value = st.recursive(
    json_leaf,
    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=8), c, max_size=3),
    max_leaves=8,
)


def _mutations() -> st.SearchStrategy[tuple[str, dict[str, Any]]]:
    """Payload dicts that are each wrong in at least one way, per verb."""
    bad_type = ["20", True, None, [20.0]]
    # Out of range for amplitude (max 30) and omega (max 1, > 0); offsets/phases only by type or size.
    bad_for = {"amplitude_deg": [45.0, -1.0, *bad_type], "omega_rad_s": [45.0, -1.0, 0.0, *bad_type]}
    key_value = st.sampled_from(["amplitude_deg", "omega_rad_s", "offset_deg", "phase_deg"]).flatmap(
        lambda k: st.tuples(st.just(k), st.sampled_from(bad_for.get(k, [1e9, -1e9, *bad_type])))
    )
    traj = st.one_of(
        st.builds(
            lambda kv, j: {**GOOD_TRAJ, kv[0]: [kv[1], 0.1] if j else [0.1, kv[1]]}, key_value, st.booleans()
        ),
        st.builds(
            lambda k: {kk: vv for kk, vv in GOOD_TRAJ.items() if kk != k}, st.sampled_from(list(GOOD_TRAJ))
        ),
        st.builds(
            lambda k, v: {**GOOD_TRAJ, k: v},
            st.text(min_size=1, max_size=8).filter(
                lambda k: k not in ("amplitude_deg", "omega_rad_s", "offset_deg", "phase_deg")
            ),
            json_value,
        ),
        st.builds(
            lambda n: {"amplitude_deg": [10.0] * n, "omega_rad_s": [0.1] * n}, st.sampled_from([0, 1, 3])
        ),
        st.just({"amplitude_deg": [30.0, 30.0], "omega_rad_s": [0.1, 0.1], "offset_deg": [20.0, 0.0]}),
        st.just({"amplitude_deg": [10.0, 10.0], "omega_rad_s": [1.5, 0.1]}),
    )
    controller = st.one_of(
        st.builds(lambda n: {"name": n}, st.text(max_size=12).filter(lambda n: n not in CONTROLLERS)),
        st.builds(lambda v: {"name": v}, json_leaf.filter(lambda v: not isinstance(v, str))),
        st.builds(lambda v: {"name": "pd", "extra": v}, json_value),
        st.just({}),
    )
    no_args = st.dictionaries(st.text(max_size=8), json_value, min_size=1, max_size=3)
    return st.one_of(
        traj.map(lambda d: ("trajectory", d)),
        controller.map(lambda d: ("controller", d)),
        st.tuples(st.sampled_from(["enable", "disable", "estop", "clear"]), no_args),
    )


SETTINGS = settings(
    max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


@SETTINGS
@given(case=_mutations())
def test_malformed_dicts_get_error_replies_and_nothing_reaches_the_loop(
    served: tuple[CommandServer, zenoh.Session], case: tuple[str, dict[str, Any]]
) -> None:
    verb, payload = case
    raw = json.dumps(payload).encode()
    assert not _accepted(verb, raw), f"mutation unexpectedly valid: {verb} {payload}"
    _assert_refused(*served, verb, raw)


@SETTINGS
@given(
    verb=st.sampled_from(schema.CMD_VERBS),
    raw=st.one_of(
        st.binary(max_size=64),
        json_value.map(lambda v: json.dumps(v).encode()),
        st.sampled_from(
            [b"NaN", b'{"name": NaN}', b'{"amplitude_deg": [Infinity, 1]}', b"[]", b'"pd"', b"\xff{"]
        ),
        st.text(alphabet='{}[]":,0123456789.-eEnulltrufas ', max_size=40).map(str.encode),
    ),
)
def test_malformed_bytes_get_error_replies(
    served: tuple[CommandServer, zenoh.Session], verb: str, raw: bytes
) -> None:
    assume(not _accepted(verb, raw))  # e.g. b"{}" is a valid "estop"
    _assert_refused(*served, verb, raw)


def test_validation_unit() -> None:
    cmd = validate_command(
        "trajectory", json.dumps(GOOD_TRAJ).encode(), limits=LIMITS, controllers=CONTROLLERS
    )
    assert cmd.verb is Verb.TRAJECTORY and isinstance(cmd.args, TrajectoryParams)
    assert validate_command("estop", b"", limits=LIMITS, controllers=CONTROLLERS) == Command(Verb.ESTOP)
    assert validate_command("estop", b" {} ", limits=LIMITS, controllers=CONTROLLERS) == Command(Verb.ESTOP)
    ok = validate_command("controller", b'{"name":"pd"}', limits=LIMITS, controllers=CONTROLLERS)
    assert ok.args == ControllerArgs("pd")
    for raw in (b'{"a": NaN}', b"[1]", b"\xff", b"x" * 70_000):
        with pytest.raises(CommandError):
            parse_payload(raw)
    with pytest.raises(CommandError, match="unknown verb"):
        validate_command("launch", b"", limits=LIMITS, controllers=CONTROLLERS)


def test_inbox_and_pending_semantics() -> None:
    inbox = CommandInbox(capacity=2)
    assert inbox.drain() == ()
    a, b, c = (PendingCommand(Command(Verb.ESTOP)) for _ in range(3))
    assert inbox.put(a) and inbox.put(b) and not inbox.put(c)  # bounded
    assert b._withdraw()  # timed out before the loop took it
    assert list(inbox.drain()) == [a]  # next drain: FIFO, withdrawn ones skipped
    assert not a._withdraw()  # taken by the loop: cannot be withdrawn any more
    a.reply(False, "first")
    a.reply(True)  # only the first reply counts
    assert a.wait(0) == {"ok": False, "error": "first"}
    assert PendingCommand(Command(Verb.CLEAR)).wait(0.01) is None


def test_estop_reaches_a_draining_loop_within_two_cycles(served: tuple[CommandServer, zenoh.Session]) -> None:
    server, sess = served
    # The inbox side of the 2-cycle bound: whatever is queued when a cycle starts is drained in it.
    pending = PendingCommand(Command(Verb.ESTOP))
    assert server.inbox.put(pending)
    with LoopStandIn(server.inbox) as loop:
        deadline = time.monotonic() + 5
        while not loop.applied and time.monotonic() < deadline:
            time.sleep(0.001)
        assert loop.applied and loop.applied[0][0] <= 2 and loop.state == "fault"
        assert ctl(sess, "clear") == {"ok": True}

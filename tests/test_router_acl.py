"""config/zenoh/router-tls.json5 run for real: a Zenoh router with TLS + user/password + ACL on loopback.

The router is opened from the shipped file; only the listen endpoint (tls/127.0.0.1:<free port>),
certificate paths, the users file and the router's own password are overridden, and the file's
`allow_non_loopback` opt-in is switched off so session.py's loopback check guards this test too.
Three client sessions connect to it over TLS, each with its own user: `mrm-daemon` (CommandServer
+ ZenohTelemetry + the stand-in control loop from test_security.py), `operator` and `viewer`
(the shipped secure-operator/secure-viewer client files, with this test's port, CA and passwords).

Two control experiments at the end change only the ACL: with access_control disabled the viewer's
estop is applied and its fake telemetry reaches the operator (so the ACL assertions are able to
fail); without the daemon's egress `declare_subscriber` rule ("learn-subscribers", missing from the
file until this test found it) no telemetry reaches anyone, because a client with declared
publishers filters on the writer side and never learns that someone subscribed.
"""

from __future__ import annotations

import contextlib
import json
import queue
import secrets
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh
from support import wait_until
from test_security import (
    CONTROLLERS,
    LIMITS,
    NO_REPLY_TIMEOUT_S,
    QUIET_CYCLES,
    ROBOT,
    SECURE_OPERATOR,
    SECURE_VIEWER,
    LoopStandIn,
    _make_ca,
    free_port,
    make_key_and_csr,
    sign_server_cert,
)

from service.telemetry import client, schema
from service.telemetry.commands import CommandServer, Verb
from service.telemetry.publisher import ZenohTelemetry
from service.telemetry.session import ROUTER_TLS, close_session, load_config, open_session, undeclare

JOINTS = ("joint1", "joint2")
USERS = ("mrm-daemon", "operator", "viewer")
FAKE = b'{"schema": 1, "robot": "mrm2", "fake": true}'
WAIT_S = 5.0  # upper bound for anything that is expected to happen


@dataclass(frozen=True)
class RouterPki:
    ca_pem: Path
    router_pem: Path
    router_key: Path


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> RouterPki:
    if shutil.which("openssl") is None:
        pytest.fail(
            "the `openssl` command is needed to make the test certificates (Debian package `openssl`)"
        )
    d = tmp_path_factory.mktemp("router-pki")
    ca_key, ca_pem = _make_ca(d, "mrm-router-test-ca")
    make_key_and_csr(d, "router")
    sign_server_cert(d, "router", ca_key, ca_pem, "router", "DNS:localhost,IP:127.0.0.1")
    return RouterPki(ca_pem, d / "router.pem", d / "router.key")


@pytest.fixture(scope="module")
def credentials(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, str], Path]:
    passwords = {user: secrets.token_urlsafe(16) for user in USERS}
    users = tmp_path_factory.mktemp("router-creds") / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in passwords.items()))
    users.chmod(0o600)
    return passwords, users


def router_overrides(port: int, pki: RouterPki, users: Path) -> dict[str, Any]:
    """What a test replaces in router-tls.json5 (everything else, the ACL above all, is the file's)."""
    return {
        # No opt-in (zenoh cannot insert below `metadata`): check_config then enforces 127.0.0.1.
        "metadata": {"mrm_hil": {"allow_non_loopback": False, "allow_multicast": False}},
        "listen/endpoints": [f"tls/127.0.0.1:{port}"],
        "transport/link/tls/root_ca_certificate": str(pki.ca_pem),
        "transport/link/tls/listen_certificate": str(pki.router_pem),
        "transport/link/tls/listen_private_key": str(pki.router_key),
        "transport/auth/usrpwd/password": secrets.token_urlsafe(16),
        "transport/auth/usrpwd/dictionary_file": str(users),
    }


def client_config(port: int, pki: RouterPki, user: str, password: str) -> zenoh.Config:
    """A client of the router as `user`: the shipped secure client file with port, CA and credentials."""
    shipped = SECURE_VIEWER if user == "viewer" else SECURE_OPERATOR
    return load_config(
        shipped,
        overrides={
            "connect/endpoints": [f"tls/127.0.0.1:{port}"],
            "transport/link/tls/root_ca_certificate": str(pki.ca_pem),
            "transport/auth/usrpwd/user": user,
            "transport/auth/usrpwd/password": password,
        },
    )


class Inbox:
    """A subscriber whose callback only enqueues payloads; the test thread waits on the queue."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.queue: queue.Queue[bytes] = queue.Queue()
        self.seen: list[bytes] = []
        self._sub = session.declare_subscriber(key, lambda s: self.queue.put(s.payload.to_bytes()))

    def next(self, timeout_s: float = WAIT_S) -> bytes:
        try:
            payload = self.queue.get(timeout=timeout_s)
        except queue.Empty:
            raise AssertionError(f"nothing received within {timeout_s} s") from None
        self.seen.append(payload)
        return payload

    def genuine_batches(self, n: int) -> list[schema.TelemetryBatch]:
        """The next n messages, each of which must be a real batch from the daemon."""
        return [schema.decode_batch(self.next()) for _ in range(n)]

    def until_fake(self, timeout_s: float = WAIT_S) -> None:
        while self.next(timeout_s) != FAKE:
            pass

    def close(self) -> None:
        undeclare(self._sub)


@dataclass
class Deployment:
    router: zenoh.Session
    daemon: zenoh.Session
    operator: zenoh.Session
    viewer: zenoh.Session
    loop: LoopStandIn
    server: CommandServer
    telemetry: ZenohTelemetry


@contextlib.contextmanager
def deploy(
    pki: RouterPki, credentials: tuple[dict[str, str], Path], *, extra: dict[str, Any] | None = None
) -> Iterator[Deployment]:
    """Router from the shipped file, then the daemon, operator and viewer as clients of it."""
    passwords, users = credentials
    port = free_port()
    with contextlib.ExitStack() as stack:
        router = open_session(ROUTER_TLS, overrides=router_overrides(port, pki, users) | (extra or {}))
        stack.callback(close_session, router)
        sessions: dict[str, zenoh.Session] = {}
        for user in USERS:
            sessions[user] = open_session(client_config(port, pki, user, passwords[user]))
            stack.callback(close_session, sessions[user])
        daemon = sessions["mrm-daemon"]
        server = CommandServer(daemon, robot=ROBOT, limits=LIMITS, controllers=CONTROLLERS)
        stack.callback(server.close)
        loop = LoopStandIn(server.inbox)
        telemetry = ZenohTelemetry(  # the config argument is unused when a session is given
            ROUTER_TLS, session=daemon, robot=ROBOT, joint_names=JOINTS, status_provider=loop.status
        )
        stack.callback(telemetry.close)
        loop.sink = telemetry

        def known_to_the_router() -> bool:  # the daemon's declarations reach it asynchronously
            try:
                return client.status_on(sessions["viewer"], robot=ROBOT, timeout_s=WAIT_S).robot == ROBOT
            except TimeoutError:
                return False

        wait_until(known_to_the_router, 30, "the daemon's status queryable, through the router")
        loop.start()
        stack.callback(loop.stop)
        yield Deployment(router, daemon, sessions["operator"], sessions["viewer"], loop, server, telemetry)


@pytest.fixture(scope="module")
def net(pki: RouterPki, credentials: tuple[dict[str, str], Path]) -> Iterator[Deployment]:
    with deploy(pki, credentials) as d:
        yield d


def barrier(session: zenoh.Session) -> None:
    """An allowed round trip through the router to the daemon: everything sent before it was handled."""
    assert client.status_on(session, robot=ROBOT, timeout_s=WAIT_S).robot == ROBOT


# --------------------------------------------------------------------------- the file itself


def test_router_file_is_a_default_deny_router_and_passes_check_config_on_loopback(
    pki: RouterPki, credentials: tuple[dict[str, str], Path]
) -> None:
    cfg = load_config(ROUTER_TLS, overrides=router_overrides(free_port(), pki, credentials[1]))
    assert json.loads(cfg.get_json("mode")) == "router"
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    acl = json.loads(cfg.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    subjects = {u for s in acl["subjects"] for u in s["usernames"]}
    assert subjects == set(USERS)


# --------------------------------------------------------------------------- viewer


def test_viewer_receives_telemetry_events_alive_and_status(net: Deployment) -> None:
    # The daemon is a client with declared publishers: Zenoh filters on the writer side, so it only
    # puts once the router has forwarded it the subscriptions (the ACL must allow that, egress).
    events = Inbox(net.viewer, schema.events_key(ROBOT))  # declared first, so in place once ...
    inbox = Inbox(net.viewer, schema.telemetry_key(ROBOT))
    try:
        batches = inbox.genuine_batches(3)  # ... the later telemetry subscription delivers
        assert net.telemetry.has_subscribers
        net.telemetry.event("info", "router acl test event")
        event = schema.decode_event(events.next())
        assert event.robot == ROBOT and event.message == "router acl test event"
    finally:
        inbox.close()
        events.close()
    assert {b.robot for b in batches} == {ROBOT} and all(b.joint_names == JOINTS for b in batches)
    assert batches[0].seq_last < batches[1].seq_first < batches[2].seq_first
    replies = net.viewer.liveliness().get(schema.alive_key("*"), timeout=WAIT_S)
    assert [str(r.ok.key_expr) for r in replies if r.ok is not None] == [schema.alive_key(ROBOT)]
    status = client.status_on(net.viewer, robot=ROBOT, timeout_s=WAIT_S)
    assert status.robot == ROBOT and status.state in schema.STATES


def test_viewer_estop_gets_no_reply_and_the_loop_applies_nothing(net: Deployment) -> None:
    before = net.loop.applied_snapshot()
    rejected_before = net.server.rejected
    reply = client.ctl_on(net.viewer, "estop", robot=ROBOT, timeout_s=NO_REPLY_TIMEOUT_S)
    assert reply["ok"] is False and reply["error"].startswith("no reply"), reply
    barrier(net.viewer)  # had the router let the query through, the CommandServer would have it now
    net.loop.wait_cycles(QUIET_CYCLES)  # ... and the live loop would have drained and applied it
    assert net.loop.applied_snapshot() == before
    assert net.server.rejected == rejected_before and len(net.server.inbox) == 0
    assert client.status_on(net.viewer, robot=ROBOT, timeout_s=WAIT_S).state != "fault"


def test_viewer_fake_telemetry_never_reaches_the_operator(net: Deployment) -> None:
    inbox = Inbox(net.operator, schema.telemetry_key(ROBOT))
    try:
        inbox.genuine_batches(1)  # the operator's subscription is in place and receives real batches
        for _ in range(5):
            net.viewer.put(schema.telemetry_key(ROBOT), FAKE)
        barrier(net.viewer)  # the router has handled the fake puts (forwarded or dropped) by now
        batches = inbox.genuine_batches(5)  # decode_batch would fail on the fake payload
        assert all(b.robot == ROBOT for b in batches)
        assert FAKE not in inbox.seen
    finally:
        inbox.close()


def test_viewer_cannot_answer_commands_in_the_daemons_place(net: Deployment) -> None:
    fake = net.viewer.declare_queryable(
        schema.cmd_key(ROBOT, "estop"), lambda q: q.reply(q.key_expr, b'{"ok": false, "error": "fake"}')
    )
    try:
        barrier(net.viewer)
        replies = list(
            net.operator.get(
                schema.cmd_key(ROBOT, "estop"),
                timeout=WAIT_S,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,  # a fake reply must not hide behind the real one
            )
        )
        assert [schema.decode_reply(r.ok.payload.to_bytes()) for r in replies if r.ok] == [{"ok": True}]
    finally:
        undeclare(fake)
        assert client.ctl_on(net.operator, "clear", robot=ROBOT, timeout_s=WAIT_S) == {"ok": True}


# --------------------------------------------------------------------------- operator


def test_operator_estop_is_answered_and_applied(net: Deployment) -> None:
    n_before = len(net.loop.applied_snapshot())
    assert client.ctl_on(net.operator, "estop", robot=ROBOT, timeout_s=WAIT_S) == {"ok": True}
    assert net.loop.applied_snapshot()[n_before:] == [Verb.ESTOP]
    assert client.status_on(net.operator, robot=ROBOT, timeout_s=WAIT_S).state == "fault"
    assert client.status_on(net.viewer, robot=ROBOT, timeout_s=WAIT_S).state == "fault"
    assert client.ctl_on(net.operator, "clear", robot=ROBOT, timeout_s=WAIT_S) == {"ok": True}
    assert net.loop.applied_snapshot()[n_before:] == [Verb.ESTOP, Verb.CLEAR]
    assert client.status_on(net.operator, robot=ROBOT, timeout_s=WAIT_S).state == "disabled"


def test_operator_receives_telemetry_but_cannot_publish_it(net: Deployment) -> None:
    inbox = Inbox(net.viewer, schema.telemetry_key(ROBOT))
    try:
        inbox.genuine_batches(1)
        net.operator.put(schema.telemetry_key(ROBOT), FAKE)
        barrier(net.operator)
        inbox.genuine_batches(3)
        assert FAKE not in inbox.seen
    finally:
        inbox.close()
    batch = next(client.subscribe_telemetry(session=net.operator, robot=ROBOT, idle_timeout_s=WAIT_S))
    assert batch.robot == ROBOT


# --------------------------------------------------------------------------- control experiment


def test_control_without_acl_the_viewer_estop_and_fake_telemetry_get_through(
    pki: RouterPki, credentials: tuple[dict[str, str], Path]
) -> None:
    """Only access_control changes: the same checks now see the viewer's estop and fake telemetry."""
    with deploy(pki, credentials, extra={"access_control/enabled": False}) as open_net:
        assert client.ctl_on(open_net.viewer, "estop", robot=ROBOT, timeout_s=WAIT_S) == {"ok": True}
        assert open_net.loop.applied_snapshot() == [Verb.ESTOP]
        inbox = Inbox(open_net.operator, schema.telemetry_key(ROBOT))
        try:
            inbox.genuine_batches(1)
            open_net.viewer.put(schema.telemetry_key(ROBOT), FAKE)
            inbox.until_fake()
        finally:
            inbox.close()


def test_control_without_the_learn_subscribers_rule_no_telemetry_reaches_anyone(
    pki: RouterPki, credentials: tuple[dict[str, str], Path]
) -> None:
    """Why the daemon's egress declare_subscriber rule exists: without it the router never tells the
    daemon about subscribers, its writer-side filter stays closed and every batch is dropped locally."""
    acl = json.loads(load_config(ROUTER_TLS).get_json("access_control"))
    for policy in acl["policies"]:
        policy["rules"] = [r for r in policy["rules"] if r != "learn-subscribers"]
    with deploy(pki, credentials, extra={"access_control": acl}) as broken:
        inbox = Inbox(broken.viewer, schema.telemetry_key(ROBOT))
        try:
            barrier(broken.viewer)
            broken.loop.wait_cycles(QUIET_CYCLES)  # several batch periods of the publisher
            with pytest.raises(AssertionError, match="nothing received"):
                inbox.next(NO_REPLY_TIMEOUT_S)
            assert not broken.telemetry.has_subscribers
            assert broken.telemetry.stats()["batches"] > 0  # it did "publish", into the filter
        finally:
            inbox.close()

"""Issue #6 item 5: the secure Zenoh configuration (TLS + user/password + ACL) on real loopback sessions.

The daemon side is opened from the shipped config/zenoh/secure-daemon.json5 and the clients from
secure-viewer.json5 / secure-operator.json5; only ports, certificate paths and passwords are
overridden (throwaway CA and credentials made here in tmp). A stand-in control loop drains the
CommandServer inbox every ~1 ms, records what it applied and feeds the telemetry publisher, so
"the viewer's estop does nothing" is checked where it matters: the loop applied nothing.
"""

from __future__ import annotations

import contextlib
import json
import secrets
import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from service.sample import CycleSample
from service.telemetry import client, schema
from service.telemetry.commands import CommandInbox, CommandServer, TrajectoryLimits, Verb
from service.telemetry.publisher import ZenohTelemetry
from service.telemetry.session import (
    CONFIG_DIR,
    close_session,
    is_loopback_endpoint,
    load_config,
    open_session,
    undeclare,
)

SECURE_DAEMON = CONFIG_DIR / "secure-daemon.json5"
SECURE_OPERATOR = CONFIG_DIR / "secure-operator.json5"
SECURE_VIEWER = CONFIG_DIR / "secure-viewer.json5"
CREDENTIALS_EXAMPLE = CONFIG_DIR / "credentials.example.txt"

ROBOT = "mrm2"
JOINTS = ("joint1", "joint2")
NODES = 5
LIMITS = TrajectoryLimits(n_joints=2, max_amplitude_deg=30.0, max_omega_rad_s=1.0)
CONTROLLERS = ("rbf_robust", "robust", "pd")
NO_REPLY_TIMEOUT_S = 1.0  # how long a client waits for a reply that the ACL should never let through
QUIET_CYCLES = 200  # loop cycles (~0.2 s) during which a wrongly admitted command would have shown up


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_until(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.005)


# --------------------------------------------------------------------------- throwaway PKI


@dataclass(frozen=True)
class Pki:
    ca_pem: Path
    daemon_pem: Path
    daemon_key: Path
    other_ca_pem: Path  # a CA that did NOT sign the daemon's certificate


def _openssl(*args: str, cwd: Path) -> None:
    done = subprocess.run(["openssl", *args], cwd=cwd, capture_output=True, text=True, timeout=30)
    if done.returncode != 0:
        raise AssertionError(f"openssl {' '.join(args)} failed:\n{done.stderr}")


def _make_ca(directory: Path, name: str) -> tuple[Path, Path]:
    key, pem = directory / f"{name}.key", directory / f"{name}.pem"
    _openssl(
        "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
        "-days", "2", "-subj", f"/CN={name}", "-keyout", key.name, "-out", pem.name,
        cwd=directory,
    )  # fmt: skip
    return key, pem


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    if shutil.which("openssl") is None:
        pytest.fail(
            "the `openssl` command is needed to make the test certificates; install it with "
            "`apt-get install openssl` (Debian package `openssl`)"
        )
    d = tmp_path_factory.mktemp("pki")
    ca_key, ca_pem = _make_ca(d, "mrm-test-ca")
    _, other_ca_pem = _make_ca(d, "mrm-other-ca")
    make_key_and_csr(d, "daemon")
    sign_server_cert(d, "daemon", ca_key, ca_pem, "daemon", "DNS:localhost,IP:127.0.0.1")
    sign_server_cert(d, "daemon", ca_key, ca_pem, "elsewhere", "DNS:robot-pc")
    return Pki(ca_pem, d / "daemon.pem", d / "daemon.key", other_ca_pem)  # + elsewhere.pem beside them


def make_key_and_csr(d: Path, stem: str) -> None:
    """STEM.key (P-256) and STEM.csr for CN=localhost in d."""
    _openssl(
        "req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
        "-subj", "/CN=localhost", "-keyout", f"{stem}.key", "-out", f"{stem}.csr",
        cwd=d,
    )  # fmt: skip


def sign_server_cert(d: Path, csr_stem: str, ca_key: Path, ca_pem: Path, out_stem: str, san: str) -> Path:
    """OUT_STEM.pem: the CA's signature on CSR_STEM.csr for subjectAltName `san`, valid 2 days.

    The extension file matters: without -extfile openssl writes an X.509 v1 certificate, which
    Zenoh's TLS (rustls) refuses, and clients check the dialled address against subjectAltName.
    """
    (d / f"{out_stem}.ext").write_text(
        f"subjectAltName={san}\n"
        "basicConstraints=critical,CA:FALSE\n"
        "keyUsage=critical,digitalSignature\n"
        "extendedKeyUsage=serverAuth\n"
    )
    _openssl(
        "x509", "-req", "-in", f"{csr_stem}.csr", "-CA", ca_pem.name, "-CAkey", ca_key.name,
        "-CAcreateserial", "-days", "2", "-extfile", f"{out_stem}.ext", "-out", f"{out_stem}.pem",
        cwd=d,
    )  # fmt: skip
    return d / f"{out_stem}.pem"


# --------------------------------------------------------------------------- the daemon side


class LoopStandIn:
    """A ~1 kHz stand-in for the control loop: drains commands, records them, offers samples."""

    def __init__(self, inbox: CommandInbox) -> None:
        self.inbox = inbox
        self.sink: ZenohTelemetry | None = None
        self.state = "disabled"
        self.cycle = 0
        self.applied: list[Verb] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="loop-stand-in", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)

    def applied_snapshot(self) -> list[Verb]:
        with self._lock:
            return list(self.applied)

    def status(self) -> dict[str, Any]:
        return {"state": self.state, "controller": "rbf_robust", "cycles": self.cycle, "stats": {}}

    def wait_cycles(self, n: int, timeout_s: float = 10.0) -> None:
        """Block until the loop has run n more cycles (it was alive and draining all along)."""
        target = self.cycle + n
        wait_until(lambda: self.cycle >= target, timeout_s, f"{n} loop cycles")

    def _run(self) -> None:
        zeros = np.zeros(len(JOINTS))
        weights = np.zeros((len(JOINTS), NODES))
        while not self._stop.wait(0.001):
            for pending in self.inbox.drain():
                verb = pending.command.verb
                with self._lock:
                    self.applied.append(verb)
                if verb is Verb.ESTOP:
                    self.state = "fault"
                elif verb is Verb.CLEAR:
                    self.state = "disabled"
                pending.reply(True)
            if self.sink is not None:
                t_s = self.cycle * 0.001
                q = np.full(len(JOINTS), np.sin(t_s))
                self.sink.offer(
                    CycleSample(
                        seq=self.cycle, t_s=t_s, q_d_rad=q, q_rad=q, e_rad=zeros, r_rad_s=zeros,
                        tau_cmd_nm=zeros, tau_est_nm=zeros, current_cmd_a=zeros, period_s=0.001,
                        compute_latency_s=1e-4, deadline_missed=False,
                        signals={"w_z": weights, "w_d": weights, "u_robust_nm": zeros},
                    )
                )  # fmt: skip
            self.cycle += 1


@dataclass
class Daemon:
    port: int
    pki: Pki
    passwords: dict[str, str]
    users_file: Path
    loop: LoopStandIn
    server: CommandServer
    telemetry: ZenohTelemetry
    session: zenoh.Session


def daemon_overrides(port: int, pki: Pki, users: Path, cert: Path | None = None) -> dict[str, Any]:
    """What a test replaces in secure-daemon.json5: port, certificate paths, credentials file."""
    return {
        "listen/endpoints": [f"tls/127.0.0.1:{port}"],
        "transport/link/tls/listen_certificate": str(cert or pki.daemon_pem),
        "transport/link/tls/listen_private_key": str(pki.daemon_key),
        "transport/auth/usrpwd/dictionary_file": str(users),
    }


@contextlib.contextmanager
def run_daemon(
    pki: Pki, passwords: dict[str, str], users: Path, *, extra: dict[str, Any] | None = None
) -> Iterator[Daemon]:
    """The daemon side from the shipped file: telemetry publisher + CommandServer + stand-in loop.

    `extra` overrides are only for the control experiments that weaken the shipped ACL on purpose.
    """
    port = free_port()
    overrides = daemon_overrides(port, pki, users) | (extra or {})
    session = open_session(SECURE_DAEMON, overrides=overrides)
    server = CommandServer(session, robot=ROBOT, limits=LIMITS, controllers=CONTROLLERS)
    loop = LoopStandIn(server.inbox)
    telemetry = ZenohTelemetry(
        SECURE_DAEMON, session=session, robot=ROBOT, joint_names=JOINTS, status_provider=loop.status
    )
    loop.sink = telemetry
    loop.start()
    try:
        yield Daemon(port, pki, passwords, users, loop, server, telemetry, session)
    finally:
        loop.stop()
        server.close()
        telemetry.close()
        close_session(session)


@pytest.fixture(scope="module")
def daemon(pki: Pki, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Daemon]:
    passwords = {"operator": secrets.token_urlsafe(16), "viewer": secrets.token_urlsafe(16)}
    users = tmp_path_factory.mktemp("creds") / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in passwords.items()))
    users.chmod(0o600)
    with run_daemon(pki, passwords, users) as d:
        yield d


def client_config(
    d: Daemon,
    shipped: Path,
    *,
    password: str | None = None,
    user: str | None = None,
    proto: str = "tls",
    ca: Path | None = None,
) -> zenoh.Config:
    """A shipped client file with this test's port, CA and (by default) the right password."""
    cfg = load_config(
        shipped,
        overrides={
            "connect/endpoints": [f"{proto}/127.0.0.1:{d.port}"],
            "transport/link/tls/root_ca_certificate": str(ca or d.pki.ca_pem),
        },
    )
    name = user or json.loads(cfg.get_json("transport/auth/usrpwd/user"))
    if user is not None:
        cfg.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
    cfg.insert_json5("transport/auth/usrpwd/password", json.dumps(password or d.passwords[name]))
    return cfg


@pytest.fixture
def viewer(daemon: Daemon) -> Iterator[zenoh.Session]:
    session = open_session(client_config(daemon, SECURE_VIEWER))
    yield session
    close_session(session)


@pytest.fixture
def operator(daemon: Daemon) -> Iterator[zenoh.Session]:
    session = open_session(client_config(daemon, SECURE_OPERATOR))
    yield session
    close_session(session)


def barrier(session: zenoh.Session) -> None:
    """An allowed round trip on the same link: the daemon has processed everything sent before it."""
    assert client.status_on(session, robot=ROBOT, timeout_s=5.0).robot == ROBOT


# --------------------------------------------------------------------------- shipped files


@pytest.mark.parametrize("path", [SECURE_DAEMON, SECURE_OPERATOR, SECURE_VIEWER], ids=lambda p: p.stem)
def test_shipped_secure_configs_pass_check_config_and_use_only_tls_on_loopback(path: Path) -> None:
    cfg = load_config(path)  # runs check_config: no multicast, loopback only, no opt-in flags
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    metadata = json.loads(cfg.get_json("metadata")) or {}
    assert "mrm_hil" not in metadata, "the shipped secure files must not opt out of loopback"
    key = "listen/endpoints" if path == SECURE_DAEMON else "connect/endpoints"
    endpoints = json.loads(cfg.get_json(key))
    assert endpoints and all(e.startswith("tls/") and is_loopback_endpoint(e) for e in endpoints)
    if path == SECURE_DAEMON:
        assert json.loads(cfg.get_json("connect/endpoints")) == []
        acl = json.loads(cfg.get_json("access_control"))
        assert acl["enabled"] is True and acl["default_permission"] == "deny"
        assert json.loads(cfg.get_json("transport/auth/usrpwd/dictionary_file"))
    else:
        assert json.loads(cfg.get_json("mode")) == "client"
        assert json.loads(cfg.get_json("transport/auth/usrpwd/user")) == path.stem.removeprefix("secure-")


def test_example_credentials_match_the_client_files_and_zenoh_accepts_them(
    daemon: Daemon, tmp_path: Path
) -> None:
    """The example dictionary parses in Zenoh and the shipped client placeholders log in with it."""
    lines = [ln for ln in CREDENTIALS_EXAMPLE.read_text().splitlines() if ln.strip()]
    pairs = dict(ln.split(":", 1) for ln in lines)
    assert set(pairs) == {"operator", "viewer"} and all(pw.startswith("CHANGE-ME") for pw in pairs.values())
    assert not any(ln.lstrip().startswith(("#", "//")) for ln in lines), "zenoh has no comment syntax"
    port = free_port()
    session = open_session(SECURE_DAEMON, overrides=daemon_overrides(port, daemon.pki, CREDENTIALS_EXAMPLE))
    try:
        for shipped in (SECURE_OPERATOR, SECURE_VIEWER):
            # Only endpoint and CA replaced: user and password are the shipped placeholders.
            cfg = load_config(
                shipped,
                overrides={
                    "connect/endpoints": [f"tls/127.0.0.1:{port}"],
                    "transport/link/tls/root_ca_certificate": str(daemon.pki.ca_pem),
                },
            )
            close_session(open_session(cfg))
    finally:
        close_session(session)


# --------------------------------------------------------------------------- (a) viewer


def test_viewer_receives_telemetry_events_alive_and_status(daemon: Daemon, viewer: zenoh.Session) -> None:
    events: list[schema.Event] = []
    event_sub = viewer.declare_subscriber(
        schema.events_key("*"), lambda s: events.append(schema.decode_event(s.payload.to_bytes()))
    )
    try:
        batches = []
        for batch in client.subscribe_telemetry(session=viewer, robot="*", idle_timeout_s=5.0, deadline_s=10):
            batches.append(batch)
            if len(batches) == 3:
                break
        assert len(batches) == 3 and {b.robot for b in batches} == {ROBOT}
        assert all(b.joint_names == JOINTS and b.n_samples >= 1 for b in batches)
        assert batches[0].seq_last < batches[1].seq_first < batches[2].seq_first

        barrier(viewer)  # the subscription is in place at the daemon
        daemon.telemetry.event("info", "security test event")
        wait_until(lambda: any(e.message == "security test event" for e in events), 5.0, "the event")

        replies = viewer.liveliness().get(schema.alive_key("*"), timeout=5.0)
        assert [str(r.ok.key_expr) for r in replies if r.ok is not None] == [schema.alive_key(ROBOT)]
        assert client.status_on(viewer, robot=ROBOT).state in schema.STATES
    finally:
        undeclare(event_sub)


@pytest.mark.parametrize("verb", schema.CMD_VERBS)
def test_viewer_commands_get_no_reply_and_the_loop_applies_nothing(
    daemon: Daemon, viewer: zenoh.Session, verb: str
) -> None:
    before = daemon.loop.applied_snapshot()
    rejected_before = daemon.server.rejected
    payload = {"name": "pd"} if verb == "controller" else None
    reply = client.ctl_on(viewer, verb, payload, robot=ROBOT, timeout_s=NO_REPLY_TIMEOUT_S)
    assert reply["ok"] is False and reply["error"].startswith("no reply"), reply
    barrier(viewer)  # had the ACL let the query in, it would now be in the CommandServer
    daemon.loop.wait_cycles(QUIET_CYCLES)  # ... and the live loop would have drained and applied it
    assert daemon.loop.applied_snapshot() == before
    assert daemon.server.rejected == rejected_before  # not even validated: it never arrived
    assert len(daemon.server.inbox) == 0


def _acl_with_broad_viewer_allow(*, keep_deny: bool) -> dict[str, Any]:
    """The shipped ACL plus a careless `allow query/reply on mrm/**` rule for viewers."""
    acl: dict[str, Any] = json.loads(load_config(SECURE_DAEMON).get_json("access_control"))
    acl["rules"].append(
        {"id": "too-broad", "permission": "allow", "messages": ["query", "reply"], "key_exprs": ["mrm/**"]}
    )
    (policy,) = [p for p in acl["policies"] if p["id"] == "viewer-policy"]
    policy["rules"].append("too-broad")
    if not keep_deny:
        policy["rules"].remove("deny-commands")
    return acl


@pytest.mark.parametrize(
    ("extra", "applied"),
    [
        ({"access_control/enabled": False}, True),  # control: the viewer tests can fail
        ({"access_control": _acl_with_broad_viewer_allow(keep_deny=False)}, True),  # control
        ({"access_control": _acl_with_broad_viewer_allow(keep_deny=True)}, False),  # deny beats allow
    ],
    ids=["acl-off", "broad-allow-without-deny", "broad-allow-with-deny"],
)
def test_viewer_estop_with_a_weakened_acl(daemon: Daemon, extra: dict[str, Any], applied: bool) -> None:
    """Only the ACL changes: off or over-broad, the viewer's estop goes through; the explicit deny
    rule on mrm/*/cmd/** still stops it when a broader allow rule has been added by mistake."""
    with run_daemon(daemon.pki, daemon.passwords, daemon.users_file, extra=extra) as weak:
        session = open_session(client_config(weak, SECURE_VIEWER))
        try:
            reply = client.ctl_on(session, "estop", robot=ROBOT, timeout_s=NO_REPLY_TIMEOUT_S)
            barrier(session)
            weak.loop.wait_cycles(QUIET_CYCLES)
        finally:
            close_session(session)
        if applied:
            assert reply == {"ok": True} and weak.loop.applied_snapshot() == [Verb.ESTOP]
        else:
            assert reply["ok"] is False and reply["error"].startswith("no reply")
            assert weak.loop.applied_snapshot() == []


@pytest.mark.parametrize(
    "selector", ["mrm/mrm2/cmd/*", "mrm/*/cmd/estop", "mrm/mrm2/cmd/**", "mrm/mrm2/**", "mrm/**", "**"]
)
def test_viewer_wildcard_queries_reach_no_command(
    daemon: Daemon, viewer: zenoh.Session, selector: str
) -> None:
    before = daemon.loop.applied_snapshot()
    replies = list(
        viewer.get(
            selector,
            timeout=NO_REPLY_TIMEOUT_S,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
        )
    )
    cmd_replies = [r for r in replies if r.ok is not None and "/cmd/" in str(r.ok.key_expr)]
    assert cmd_replies == []
    barrier(viewer)
    daemon.loop.wait_cycles(QUIET_CYCLES)
    assert daemon.loop.applied_snapshot() == before


def test_viewer_cannot_answer_commands_or_inject_telemetry(
    daemon: Daemon, viewer: zenoh.Session, operator: zenoh.Session
) -> None:
    """A viewer's fake cmd queryable and fake telemetry must never reach an operator."""
    fake = viewer.declare_queryable(
        schema.cmd_key(ROBOT, "estop"), lambda q: q.reply(q.key_expr, b'{"ok": false, "error": "fake"}')
    )
    seen: list[bytes] = []
    sub = operator.declare_subscriber(
        schema.telemetry_key(ROBOT), lambda s: seen.append(s.payload.to_bytes())
    )
    try:
        barrier(operator)
        for _ in range(5):
            viewer.put(schema.telemetry_key(ROBOT), b'{"schema": 1, "robot": "mrm2", "fake": true}')
        barrier(viewer)  # the daemon has processed the fake declaration and the fake puts
        replies = list(
            operator.get(
                schema.cmd_key(ROBOT, "estop"),
                timeout=5.0,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,  # a fake reply must not hide behind the real one
            )
        )
        assert [schema.decode_reply(r.ok.payload.to_bytes()) for r in replies if r.ok] == [{"ok": True}]
        wait_until(lambda: len(seen) >= 3, 5.0, "genuine telemetry at the operator")
        assert all(b'"fake"' not in p for p in seen)
        for p in seen:
            schema.decode_batch(p)  # every message is a real batch from the daemon
    finally:
        undeclare(sub)
        undeclare(fake)
        assert client.ctl_on(operator, "clear", robot=ROBOT) == {"ok": True}


# --------------------------------------------------------------------------- (b) operator


def test_operator_estop_is_answered_and_applied(daemon: Daemon, operator: zenoh.Session) -> None:
    n_before = len(daemon.loop.applied_snapshot())
    assert client.ctl_on(operator, "estop", robot=ROBOT, timeout_s=5.0) == {"ok": True}
    assert daemon.loop.applied_snapshot()[n_before:] == [Verb.ESTOP]
    assert client.status_on(operator, robot=ROBOT).state == "fault"
    assert client.ctl_on(operator, "clear", robot=ROBOT, timeout_s=5.0) == {"ok": True}
    assert daemon.loop.applied_snapshot()[n_before:] == [Verb.ESTOP, Verb.CLEAR]
    # The operator also follows telemetry like a viewer.
    batch = next(client.subscribe_telemetry(session=operator, robot=ROBOT, idle_timeout_s=5.0))
    assert batch.robot == ROBOT


# --------------------------------------------------------------------------- (c) credentials


@pytest.mark.parametrize(
    ("user", "password"),
    [("viewer", "wrong-password"), ("operator", "wrong-password"), ("intruder", "whatever")],
    ids=["viewer-wrong-password", "operator-wrong-password", "unknown-user"],
)
def test_bad_credentials_cannot_connect(daemon: Daemon, user: str, password: str) -> None:
    shipped = SECURE_VIEWER if user == "viewer" else SECURE_OPERATOR
    before = daemon.loop.applied_snapshot()
    with pytest.raises(zenoh.ZError):
        close_session(open_session(client_config(daemon, shipped, user=user, password=password)))
    reply = client.ctl(
        "estop", robot=ROBOT, zenoh_config=client_config(daemon, shipped, user=user, password=password)
    )
    assert reply["ok"] is False and reply["error"].startswith("no reply: cannot reach the daemon")
    assert daemon.loop.applied_snapshot() == before


def test_no_credentials_cannot_connect(daemon: Daemon) -> None:
    cfg = load_config(
        {
            "mode": "client",
            "scouting": {"multicast": {"enabled": False}},
            "connect": {"endpoints": [f"tls/127.0.0.1:{daemon.port}"]},
            "transport": {"link": {"tls": {"root_ca_certificate": str(daemon.pki.ca_pem)}}},
        }
    )
    with pytest.raises(zenoh.ZError):
        close_session(open_session(cfg))


# --------------------------------------------------------------------------- (d) transport


def test_plain_tcp_cannot_reach_the_tls_endpoint(daemon: Daemon) -> None:
    with pytest.raises(zenoh.ZError):
        close_session(open_session(client_config(daemon, SECURE_OPERATOR, proto="tcp")))


def test_a_client_trusting_another_ca_refuses_the_daemon(daemon: Daemon) -> None:
    with pytest.raises(zenoh.ZError):
        close_session(open_session(client_config(daemon, SECURE_OPERATOR, ca=daemon.pki.other_ca_pem)))


@pytest.mark.parametrize("cert", ["daemon", "elsewhere"])
def test_a_certificate_for_another_host_is_refused(daemon: Daemon, cert: str) -> None:
    """Signed by the right CA but not naming 127.0.0.1: refused ("daemon" is the control case)."""
    port = free_port()
    cert_pem = daemon.pki.ca_pem.parent / f"{cert}.pem"
    second = open_session(
        SECURE_DAEMON, overrides=daemon_overrides(port, daemon.pki, daemon.users_file, cert=cert_pem)
    )
    try:
        cfg = client_config(daemon, SECURE_OPERATOR)
        cfg.insert_json5("connect/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
        if cert == "daemon":
            close_session(open_session(cfg))
        else:
            with pytest.raises(zenoh.ZError):
                close_session(open_session(cfg))
    finally:
        close_session(second)

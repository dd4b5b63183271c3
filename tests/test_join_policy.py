"""Who may join the userspace bus (issue #11, item 4): the peer's uid, found for real.

The refusal is tested with a client that really runs as another user (`nobody`), which needs root
to set up; without root that test says so and is skipped, never passed.
"""

from __future__ import annotations

import os
import pwd
import socket
import subprocess
from collections.abc import Iterator

import pytest

from virtual_bus.hub import HubConfig, HubThread
from virtual_bus.peers import JoinPolicy, tcp_peer_uid, unix_peer_uid

NOBODY = pwd.getpwnam("nobody").pw_uid
CLIENT = """
import socket, sys
s = socket.create_connection(("127.0.0.1", int(sys.argv[1])))
s.settimeout(5)
print(s.recv(200).decode(), flush=True)
s.sendall(b"< open vcan0 >")
data = b""
try:
    while b"error" not in data and b"ok" not in data:
        chunk = s.recv(200)
        if not chunk:
            break
        data += chunk
except OSError:
    pass
print(data.decode(), flush=True)
"""


def test_policy_parsing_names_what_is_allowed() -> None:
    assert JoinPolicy.parse("user").kind == "user"
    assert JoinPolicy.parse("anyone").kind == "anyone"
    assert JoinPolicy.parse("group:root") == JoinPolicy("group", "root")
    for bad in ("everyone", "group:", "group:no-such-group-here"):
        with pytest.raises(ValueError, match=r"group|use user"):
            JoinPolicy.parse(bad)


def test_policy_decisions() -> None:
    me = os.getuid()
    assert JoinPolicy("user").allows(me, me)
    assert JoinPolicy("user").allows(0, me)  # root reaches any socket anyway
    assert not JoinPolicy("user").allows(NOBODY, me) or me == NOBODY
    assert not JoinPolicy("user").allows(None, me)  # owner unknown (a remote peer): refused
    assert JoinPolicy("anyone").allows(None, me)


def test_the_peer_uid_of_real_local_connections() -> None:
    a, b = socket.socketpair(socket.AF_UNIX)
    try:
        assert unix_peer_uid(a) == os.getuid()
    finally:
        a.close()
        b.close()
    server = socket.create_server(("127.0.0.1", 0))
    try:
        client = socket.create_connection(server.getsockname())
        accepted, _ = server.accept()
        try:
            assert tcp_peer_uid(accepted) == os.getuid()
        finally:
            accepted.close()
            client.close()
    finally:
        server.close()


@pytest.fixture
def hub() -> Iterator[HubThread]:
    with HubThread(HubConfig(port=0)) as h:
        yield h


def _as_nobody(port: int) -> str:
    if os.geteuid() != 0:
        pytest.skip("NOT TESTED: a client as another user needs root (CI runs as root)")
    python = next((p for p in ("/usr/bin/python3", "/usr/local/bin/python3") if os.access(p, os.X_OK)), None)
    if python is None:  # the venv may be unreadable for `nobody`; the client needs only the stdlib
        pytest.fail("no system python3 that user nobody can run")
    r = subprocess.run(
        [python, "-c", CLIENT, str(port)],
        capture_output=True,
        text=True,
        timeout=30,
        user=NOBODY,
        cwd="/",
    )
    return r.stdout


def test_another_users_process_is_refused_by_default(hub: HubThread) -> None:
    out = _as_nobody(hub.port)
    assert "access denied" in out, out
    assert hub.stats.refused_clients == 1


def test_anyone_lets_another_user_join() -> None:
    with HubThread(HubConfig(port=0, join=JoinPolicy("anyone"))) as h:
        out = _as_nobody(h.port)
        assert "< ok >" in out and "access denied" not in out, out
        assert h.stats.refused_clients == 0

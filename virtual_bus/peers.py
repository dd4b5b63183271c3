"""Who is on the other end of a local connection to the hub: its user ID, and whether it may join.

WHY: the userspace bus carries motor commands; any process that can connect can drive the arm.
By default only processes of the hub's own user may join (like a SocketCAN interface that only
its owner can open). A Unix socket names its peer (SO_PEERCRED); for a loopback TCP connection
the kernel's socket table (/proc/net/tcp, /proc/net/tcp6) gives the owner of the client's end.
"""

from __future__ import annotations

import grp
import os
import pwd
import socket
import struct
from dataclasses import dataclass
from pathlib import Path

_PROC_TCP = (Path("/proc/net/tcp"), Path("/proc/net/tcp6"))


def unix_peer_uid(sock: socket.socket) -> int | None:
    """The uid of the process at the other end of a connected AF_UNIX socket."""
    try:
        creds = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    except OSError:
        return None
    _, uid, _ = struct.unpack("3i", creds)
    return int(uid)


def _hex_addr(host: str, port: int, family: int) -> str:
    packed = socket.inet_pton(family, host)
    if family == socket.AF_INET:
        return f"{struct.unpack('<I', packed)[0]:08X}:{port:04X}"
    words = struct.unpack("<4I", packed)  # /proc/net/tcp6 prints each 32-bit word in host order
    return "".join(f"{w:08X}" for w in words) + f":{port:04X}"


def tcp_peer_uid(sock: socket.socket) -> int | None:
    """The uid owning the client end of a loopback TCP connection accepted as `sock` (None: not found,
    e.g. a remote peer, whose owner this host cannot know)."""
    try:
        peer_host, peer_port = sock.getpeername()[:2]
        local_host, local_port = sock.getsockname()[:2]
    except OSError:
        return None
    family = sock.family
    # the client's socket is the row whose local address is our peer and remote address is us
    want_local = _hex_addr(peer_host, peer_port, family)
    want_remote = _hex_addr(local_host, local_port, family)
    table = _PROC_TCP[0] if family == socket.AF_INET else _PROC_TCP[1]
    try:
        lines = table.read_text().splitlines()[1:]
    except OSError:
        return None
    for line in lines:
        fields = line.split()
        if len(fields) > 7 and fields[1] == want_local and fields[2] == want_remote:
            return int(fields[7])
    return None


@dataclass(frozen=True)
class JoinPolicy:
    """Who may join: `user` (the hub's own uid, the default), a `group`, or `anyone`."""

    kind: str = "user"  # user | group | anyone
    group: str = ""

    @classmethod
    def parse(cls, text: str) -> JoinPolicy:
        """`user`, `anyone` or `group:NAME`; ValueError naming what is allowed."""
        if text in ("user", "anyone"):
            return cls(text)
        if text.startswith("group:") and text[6:]:
            name = text[6:]
            try:
                grp.getgrnam(name)
            except KeyError:
                raise ValueError(f"no such group {name!r}") from None
            return cls("group", name)
        raise ValueError(f"join policy {text!r}: use user, anyone or group:NAME")

    def allows(self, uid: int | None, own_uid: int) -> bool:
        if self.kind == "anyone":
            return True
        if uid is None:
            return False
        if uid in (own_uid, 0):  # root can reach any socket anyway
            return True
        if self.kind == "group":
            try:
                entry = grp.getgrnam(self.group)
                name = pwd.getpwuid(uid).pw_name
            except KeyError:
                return False
            return name in entry.gr_mem or pwd.getpwuid(uid).pw_gid == entry.gr_gid
        return False

    def describe(self) -> str:
        return {"user": f"only processes of uid {os.getuid()}", "anyone": "anyone who can connect"}.get(
            self.kind, f"uid {os.getuid()} and members of group {self.group}"
        )

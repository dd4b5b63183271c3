"""Open Zenoh sessions from JSON5 files, refusing configurations that would leave loopback.

WHY: `zenoh.Config()` defaults listen on every interface and join UDP multicast 224.0.0.224:7446
for scouting. A robot daemon must not announce itself to a lab network by accident, so every
session in this project goes through `check_config`, which refuses:

- multicast scouting that is not *explicitly* disabled (``scouting/multicast/enabled: false``);
- listen endpoints that are not loopback (127.0.0.0/8, ::1, localhost, unix sockets) — including
  the implicit default of peer/router mode when ``listen/endpoints`` is absent (``tcp/[::]:0``);
- connect endpoints that are not loopback.

A file opts in to leaving loopback with documented flags inside Zenoh's free-form ``metadata``
section (Zenoh rejects unknown top-level keys, so the flags live there)::

    metadata: { mrm_hil: { allow_non_loopback: true,   // listen/connect on real interfaces
                           allow_multicast: false } }  // still no multicast scouting

See config/zenoh/router-tls.json5 for a multi-host setup that uses the first flag.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Final

import zenoh

CONFIG_DIR: Final = Path(__file__).resolve().parents[2] / "config" / "zenoh"
PEER_LOOPBACK: Final = CONFIG_DIR / "peer-loopback.json5"
CLIENT_LOOPBACK: Final = CONFIG_DIR / "client-loopback.json5"
ROUTER_TLS: Final = CONFIG_DIR / "router-tls.json5"

OPT_IN_SECTION: Final = "mrm_hil"
FLAG_NON_LOOPBACK: Final = "allow_non_loopback"
FLAG_MULTICAST: Final = "allow_multicast"

# Zenoh's own defaults when listen/endpoints is absent for a mode (zenoh 1.10).
_DEFAULT_LISTEN: Final[dict[str, list[str]]] = {
    "router": ["tcp/[::]:7447"],
    "peer": ["tcp/[::]:0"],
    "client": [],
}
_LOCAL_ONLY_PROTOCOLS: Final = frozenset({"unixsock-stream", "unixpipe"})

ZenohConfigSource = str | Path | Mapping[str, Any] | zenoh.Config


class UnsafeZenohConfig(ValueError):
    """The configuration would reach beyond loopback (or scout by multicast) without opting in."""


def _get(config: zenoh.Config, key: str) -> Any:
    raw = config.get_json(key)
    return json.loads(raw) if isinstance(raw, str) else raw


def _opt_in(config: zenoh.Config, flag: str) -> bool:
    metadata = _get(config, "metadata")
    if not isinstance(metadata, dict):
        return False
    section = metadata.get(OPT_IN_SECTION)
    return isinstance(section, dict) and section.get(flag) is True


def _endpoints_for_mode(value: Any, mode: str, default: list[str]) -> list[str]:
    # Zenoh accepts a plain list or a per-mode object {router: [...], peer: [...], client: [...]}.
    if value is None:
        return default
    if isinstance(value, dict):
        chosen = value.get(mode)
        return default if chosen is None else [str(e) for e in chosen]
    return [str(e) for e in value]


def is_loopback_endpoint(endpoint: str) -> bool:
    """True for `proto/host:port` on 127.0.0.0/8, ::1 or localhost, and for unix-socket endpoints."""
    locator = endpoint.split("#", 1)[0].split("?", 1)[0]
    proto, sep, address = locator.partition("/")
    if not sep:
        return False
    if proto in _LOCAL_ONLY_PROTOCOLS:
        return True
    host, colon, _port = address.rpartition(":")
    if not colon:
        return False
    host = host.strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a DNS name could resolve anywhere


def check_config(config: zenoh.Config) -> None:
    """Raise UnsafeZenohConfig unless the config stays on loopback without multicast (or opts in)."""
    mode = _get(config, "mode") or "peer"
    problems: list[str] = []
    if not _opt_in(config, FLAG_MULTICAST) and _get(config, "scouting/multicast/enabled") is not False:
        problems.append("scouting/multicast/enabled must be false (Zenoh's default joins UDP multicast)")
    if not _opt_in(config, FLAG_NON_LOOPBACK):
        listen = _endpoints_for_mode(_get(config, "listen/endpoints"), mode, _DEFAULT_LISTEN.get(mode, []))
        connect = _endpoints_for_mode(_get(config, "connect/endpoints"), mode, [])
        problems += [f"listen endpoint {e!r} is not loopback" for e in listen if not is_loopback_endpoint(e)]
        problems += [
            f"connect endpoint {e!r} is not loopback" for e in connect if not is_loopback_endpoint(e)
        ]
    if problems:
        hint = (
            f"; to allow it on purpose set metadata.{OPT_IN_SECTION}.{FLAG_NON_LOOPBACK} "
            f"(or .{FLAG_MULTICAST}) to true in the config file"
        )
        raise UnsafeZenohConfig("unsafe zenoh config: " + "; ".join(problems) + hint)


def load_config(source: ZenohConfigSource, *, overrides: Mapping[str, Any] | None = None) -> zenoh.Config:
    """A checked zenoh.Config from a JSON5 file path, a dict or a Config, with `key/path: value` overrides.

    Overrides use Zenoh's slash paths (e.g. {"listen/endpoints": ["tcp/127.0.0.1:7500"]}) and are
    applied before the safety check, so an override cannot sneak past it.
    """
    if isinstance(source, zenoh.Config):
        config = source
    elif isinstance(source, Mapping):
        config = zenoh.Config.from_json5(json.dumps(dict(source)))
    else:
        path = Path(source)
        if not path.is_file():
            raise FileNotFoundError(f"zenoh config file not found: {path}")
        config = zenoh.Config.from_file(str(path))
    for key, value in (overrides or {}).items():
        config.insert_json5(key, json.dumps(value))
    check_config(config)
    return config


def open_session(
    source: ZenohConfigSource,
    *,
    overrides: Mapping[str, Any] | None = None,
    retry_for_s: float = 0.0,
) -> zenoh.Session:
    """Open a session after `check_config`; `retry_for_s` > 0 retries a client whose router is not up yet."""
    deadline = time.monotonic() + retry_for_s
    while True:
        # A Config is consumed by zenoh.open, so build a fresh one per attempt.
        config = load_config(source, overrides=overrides)
        try:
            return zenoh.open(config)
        except zenoh.ZError:
            if time.monotonic() >= deadline:
                raise
            time.sleep(0.1)  # waiting for another process to start listening


def loopback_peer(listen_port: int, *, connect_ports: tuple[int, ...] = ()) -> dict[str, Any]:
    """A loopback peer config dict (what config/zenoh/peer-loopback.json5 holds, any port)."""
    return {
        "mode": "peer",
        "scouting": {"multicast": {"enabled": False}},
        "listen": {"endpoints": [f"tcp/127.0.0.1:{listen_port}"]},
        "connect": {"endpoints": [f"tcp/127.0.0.1:{p}" for p in connect_ports]},
    }


def loopback_connector(port: int, *, mode: str = "peer") -> dict[str, Any]:
    """A config that listens nowhere and connects to tcp/127.0.0.1:port.

    mode "peer" opens even when nothing listens yet and connects when it appears (subscribers,
    dashboards); mode "client" fails fast instead (ctl).
    """
    config: dict[str, Any] = {
        "mode": mode,
        "scouting": {"multicast": {"enabled": False}},
        "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
    }
    if mode != "client":
        config["listen"] = {"endpoints": []}
    return config


# zenoh's stubs leave close/undeclare/drop unannotated; these typed wrappers keep mypy strict happy
# and make shutdown tolerant of entities that are already gone.


def close_session(session: Any) -> None:
    """Close a zenoh.Session (idempotent)."""
    with contextlib.suppress(zenoh.ZError):
        session.close()


def undeclare(entity: Any) -> None:
    """Undeclare a publisher, subscriber, queryable or liveliness token (idempotent)."""
    with contextlib.suppress(zenoh.ZError):
        entity.undeclare()


def drop_query(query: Any) -> None:
    """Finalize a zenoh.Query after replying, so the querier is not left waiting for its timeout."""
    with contextlib.suppress(Exception):
        query.drop()

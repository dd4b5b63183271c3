"""The one place a python-can bus is opened.

Every bus in the project comes from `open_bus`, always with `ignore_config=True`
so a user's ~/can.conf never leaks into a run, and with one clear message when
the kernel has no SocketCAN (pointing at the userspace bus instead).
"""

from __future__ import annotations

import errno
import logging
import socket
import time
from dataclasses import dataclass, field
from typing import Any

import can

from drivers.socketcand import DEFAULT_PORT

USERSPACE_HINT = (
    "this kernel has no SocketCAN (no vcan/can0). Use the project's userspace bus instead: "
    f'start `mrm-hil bus` and set bus.interface = "mrm_socketcand" (host 127.0.0.1, port {DEFAULT_PORT}), '
    'or bus.interface = "virtual" for a single process'
)


SOCKETCAND_LEAN = "mrm_socketcand"  # drivers.socketcand: the project's batching socketcand client
SOCKETCAND_INTERFACES = ("socketcand", SOCKETCAND_LEAN)


class BusOpenError(RuntimeError):
    """A bus could not be opened; the message says why and what to do."""


@dataclass(frozen=True)
class BusConfig:
    """Where the joint modules are: any python-can interface, by name."""

    interface: str = "socketcand"  # socketcan | virtual | socketcand | pcan | kvaser | ...
    channel: str = "vcan0"
    host: str = "127.0.0.1"  # socketcand only
    port: int = DEFAULT_PORT  # socketcand only
    bitrate_bps: int = 1_000_000  # for bus-load figures; passed to interfaces that set it
    options: dict[str, Any] = field(default_factory=dict)  # extra keyword arguments for python-can
    connect_timeout_s: float = 2.0  # socketcand only: how long to wait for the hub to accept


def bus_kwargs(config: BusConfig) -> dict[str, Any]:
    """The keyword arguments `can.Bus` receives for this config (exposed for tests)."""
    kwargs: dict[str, Any] = {"interface": config.interface, "channel": config.channel, "ignore_config": True}
    if config.interface == "socketcand":
        kwargs.update(host=config.host, port=config.port, tcp_tune=True)
    elif config.interface == SOCKETCAND_LEAN:
        kwargs.update(host=config.host, port=config.port, connect_timeout_s=config.connect_timeout_s)
    elif config.interface not in ("socketcan", "virtual", "mrm_inproc"):
        kwargs["bitrate"] = config.bitrate_bps
    kwargs.update(config.options)
    kwargs["ignore_config"] = True
    return kwargs


def _probe_tcp(host: str, port: int, timeout_s: float) -> OSError | None:
    """python-can retries a socketcand connect for 10 s; fail fast with our own message instead."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection((host, port), timeout=0.25):
                return None
        except OSError as exc:
            if time.monotonic() >= deadline:
                return exc
            time.sleep(0.05)  # retry pacing while the hub starts, not synchronisation


def open_bus(config: BusConfig) -> can.BusABC:
    """Open the configured bus or raise BusOpenError with an actionable message."""
    kwargs = bus_kwargs(config)
    if config.interface == "socketcand":  # drivers.socketcand fails fast by itself
        # python-can logs every TCP read that splits a frame ("Got incomplete message"): harmless noise
        logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)
        err = _probe_tcp(config.host, config.port, config.connect_timeout_s)
        if err is not None:
            raise BusOpenError(
                f"cannot reach the userspace bus at {config.host}:{config.port} ({err.strerror or err}); "
                "is `mrm-hil bus` running?"
            )
    try:
        return can.Bus(**kwargs)
    except OSError as exc:
        if config.interface == "socketcan" and exc.errno in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT):
            raise BusOpenError(f"cannot open socketcan channel {config.channel!r}: {USERSPACE_HINT}") from exc
        if config.interface == "socketcan" and exc.errno == errno.ENODEV:
            raise BusOpenError(
                f"socketcan channel {config.channel!r} does not exist (create it with "
                f"`ip link add dev {config.channel} type vcan && ip link set up {config.channel}`)"
            ) from exc
        if config.interface in SOCKETCAND_INTERFACES:
            raise BusOpenError(
                f"cannot reach the userspace bus at {config.host}:{config.port} ({exc.strerror or exc}); "
                "is `mrm-hil bus` running?"
            ) from exc
        raise BusOpenError(f"cannot open {config.interface} bus {config.channel!r}: {exc}") from exc
    except (can.CanError, NotImplementedError, ImportError, ValueError, TypeError) as exc:
        raise BusOpenError(f"cannot open {config.interface} bus {config.channel!r}: {exc}") from exc

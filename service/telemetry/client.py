"""The remote side: send commands (`mrm-hil ctl`), query status, follow telemetry.

WHY a `get` per command: Zenoh query/reply is reliable and addressed, and a queryable that is
absent (daemon not running) or blocked by an ACL simply yields no reply, which becomes
{"ok": false, "error": "no reply ..."} after the timeout instead of hanging.
"""

from __future__ import annotations

import contextlib
import json
import queue
import time
from collections.abc import Iterator, Mapping
from typing import Any, Final

import zenoh

from service.telemetry import schema
from service.telemetry.session import (
    CLIENT_LOOPBACK,
    ZenohConfigSource,
    close_session,
    open_session,
    undeclare,
)

DEFAULT_TIMEOUT_S: Final = 2.0


def _query(session: zenoh.Session, key: str, payload: bytes | None, timeout_s: float) -> list[zenoh.Reply]:
    kwargs: dict[str, Any] = {"timeout": timeout_s, "target": zenoh.QueryTarget.ALL}
    if payload is not None:
        kwargs["payload"] = payload
        kwargs["encoding"] = zenoh.Encoding.APPLICATION_JSON
    return list(session.get(key, **kwargs))


def _bad_verb(verb: str) -> dict[str, Any] | None:
    if verb in schema.CMD_VERBS:
        return None
    return {"ok": False, "error": f"unknown verb {verb!r}; expected one of {', '.join(schema.CMD_VERBS)}"}


def ctl_on(
    session: zenoh.Session,
    verb: str,
    payload: Mapping[str, Any] | None = None,
    *,
    robot: str = "mrm2",
    timeout_s: float = DEFAULT_TIMEOUT_S,
) -> dict[str, Any]:
    """`ctl` on an already open session (tools sending many commands reuse one session)."""
    if (bad := _bad_verb(verb)) is not None:
        return bad
    key = schema.cmd_key(robot, verb)
    body = json.dumps(dict(payload)).encode() if payload is not None else None
    try:
        replies = _query(session, key, body, timeout_s)
    except zenoh.ZError as exc:
        return {"ok": False, "error": f"no reply from {key}: {exc}"}
    for reply in replies:
        if reply.ok is not None:
            return schema.decode_reply(reply.ok.payload.to_bytes())
        if reply.err is not None:
            return {"ok": False, "error": f"error reply: {reply.err.payload.to_string()}"}
    return {
        "ok": False,
        "error": f"no reply from {key} within {timeout_s} s "
        "(daemon not running, wrong robot name, or denied by ACL)",
    }


def ctl(
    verb: str,
    payload: Mapping[str, Any] | None = None,
    *,
    robot: str = "mrm2",
    zenoh_config: ZenohConfigSource = CLIENT_LOOPBACK,
    timeout_s: float = DEFAULT_TIMEOUT_S,
) -> dict[str, Any]:
    """Send one command and return the daemon's reply {"ok": bool[, "error": str]}; never raises for
    network trouble (a client that cannot connect reports "no reply")."""
    if (bad := _bad_verb(verb)) is not None:
        return bad
    try:
        session = open_session(zenoh_config)
    except zenoh.ZError as exc:
        return {"ok": False, "error": f"no reply: cannot reach the daemon ({exc})"}
    try:
        return ctl_on(session, verb, payload, robot=robot, timeout_s=timeout_s)
    finally:
        close_session(session)


def status_on(
    session: zenoh.Session, *, robot: str = "mrm2", timeout_s: float = DEFAULT_TIMEOUT_S
) -> schema.Status:
    """Query `mrm/<robot>/status`; raises TimeoutError when nobody answers."""
    key = schema.status_key(robot)
    for reply in _query(session, key, None, timeout_s):
        if reply.ok is not None:
            return schema.decode_status(reply.ok.payload.to_bytes())
        if reply.err is not None:
            raise RuntimeError(f"status error from {key}: {reply.err.payload.to_string()}")
    raise TimeoutError(f"no status reply from {key} within {timeout_s} s")


def status(
    *,
    robot: str = "mrm2",
    zenoh_config: ZenohConfigSource = CLIENT_LOOPBACK,
    timeout_s: float = DEFAULT_TIMEOUT_S,
) -> schema.Status:
    """One-shot status query with its own session."""
    session = open_session(zenoh_config)
    try:
        return status_on(session, robot=robot, timeout_s=timeout_s)
    finally:
        close_session(session)


def subscribe_telemetry(
    *,
    robot: str = "*",
    zenoh_config: ZenohConfigSource | None = None,
    session: zenoh.Session | None = None,
    idle_timeout_s: float = 5.0,
    deadline_s: float | None = None,
    open_retry_s: float = 0.0,
    capacity: int = 10_000,
) -> Iterator[schema.TelemetryBatch]:
    """Yield decoded batches from `mrm/<robot>/telemetry` (robot="*" for all robots).

    Stops after `idle_timeout_s` without data or at `deadline_s` (monotonic seconds from now);
    malformed messages are skipped. Decoding happens on the caller's thread; the Zenoh callback only
    enqueues bytes, so a slow consumer makes this queue grow instead of stalling Zenoh.
    """
    if session is None and zenoh_config is None:
        zenoh_config = CLIENT_LOOPBACK
    own = session is None
    sess = (
        session
        if session is not None
        else open_session(zenoh_config or CLIENT_LOOPBACK, retry_for_s=open_retry_s)
    )
    inbox: queue.Queue[bytes] = queue.Queue(maxsize=capacity)

    def on_sample(sample: zenoh.Sample) -> None:
        with contextlib.suppress(queue.Full):
            inbox.put_nowait(sample.payload.to_bytes())

    sub = sess.declare_subscriber(schema.telemetry_key(robot), on_sample)
    end = None if deadline_s is None else time.monotonic() + deadline_s
    try:
        while True:
            wait = idle_timeout_s if end is None else min(idle_timeout_s, end - time.monotonic())
            if wait <= 0:
                return
            try:
                payload = inbox.get(timeout=wait)
            except queue.Empty:
                return
            try:
                yield schema.decode_batch(payload)
            except schema.SchemaError:
                continue
    finally:
        undeclare(sub)
        if own:
            close_session(sess)

"""Remote commands over Zenoh queryables, validated before anything reaches the control loop.

WHY this split: parsing and range checks happen in the queryable callback (a Zenoh thread), so a
malformed request is answered with {"ok": false, "error": ...} and never touches the loop. Valid
requests become typed `Command`s in a `CommandInbox` that the loop drains once per cycle without
blocking; the loop applies its own state rules (e.g. controller change only while disabled) and
answers with `PendingCommand.reply(ok, error)`. The callback waits for that answer (bounded), so
the remote caller learns what the loop decided. A request the loop never took is withdrawn at the
timeout, so a late-starting loop cannot execute a stale command (e.g. an old "enable").

Draining every cycle means an ESTOP received during cycle k is applied in cycle k or k+1 — the
2-cycle bound of issue #5.

Keys: mrm/<robot>/cmd/{enable,disable,estop,clear,trajectory,controller}. Payloads (JSON object,
unknown fields are errors):
- enable, disable, estop, clear: empty payload or {}.
- trajectory: {"amplitude_deg": [A per joint], "omega_rad_s": [ω per joint],
  "offset_deg": [...] (optional), "phase_deg": [...] (optional)} — the TrajectoryParams fields,
  q_d = offset + A sin(ωt + phase), checked against `TrajectoryLimits`.
- controller: {"name": "<one of the allowed controller names>"}.
"""

from __future__ import annotations

import collections
import enum
import json
import logging
import math
import threading
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Final

import zenoh
from pydantic import ValidationError

from service.controllers.params import TrajectoryParams
from service.telemetry import schema
from service.telemetry.session import drop_query, undeclare

log = logging.getLogger(__name__)

DEFAULT_REPLY_TIMEOUT_S: Final = 1.0
_TAKEN_GRACE_S: Final = 1.0
MAX_PAYLOAD_BYTES: Final = 64 * 1024


class Verb(enum.StrEnum):
    ENABLE = "enable"
    DISABLE = "disable"
    ESTOP = "estop"
    CLEAR = "clear"
    TRAJECTORY = "trajectory"
    CONTROLLER = "controller"


assert tuple(v.value for v in Verb) == schema.CMD_VERBS


@dataclass(frozen=True, slots=True)
class ControllerArgs:
    name: str


@dataclass(frozen=True, slots=True)
class Command:
    """A validated request; the loop matches on it, e.g. `case Command(verb=Verb.ESTOP): ...`."""

    verb: Verb
    args: TrajectoryParams | ControllerArgs | None = None


@dataclass(frozen=True, slots=True)
class TrajectoryLimits:
    """What a remote trajectory may ask for; per-joint sequences or one value for all joints."""

    n_joints: int
    max_amplitude_deg: float | Sequence[float]
    max_omega_rad_s: float | Sequence[float]
    q_min_deg: Sequence[float] | None = None  # if given: offset ± amplitude must stay inside
    q_max_deg: Sequence[float] | None = None

    def per_joint(self, value: float | Sequence[float]) -> list[float]:
        values = (
            [float(value)] * self.n_joints if isinstance(value, (int, float)) else [float(v) for v in value]
        )
        if len(values) != self.n_joints:
            raise ValueError(f"limit has {len(values)} entries for {self.n_joints} joints")
        return values


class CommandError(ValueError):
    """A request that is refused before it reaches the loop; the message is the reply's error."""


class _State(enum.Enum):
    PENDING = 0
    TAKEN = 1
    REPLIED = 2
    WITHDRAWN = 3


class PendingCommand:
    """One command waiting for the loop's answer; `reply` is thread-safe and only the first counts."""

    __slots__ = ("_done", "_error", "_lock", "_ok", "_state", "command")

    def __init__(self, command: Command) -> None:
        self.command = command
        self._lock = threading.Lock()
        self._done = threading.Event()
        self._state = _State.PENDING
        self._ok = False
        self._error: str | None = None

    def reply(self, ok: bool, error: str | None = None) -> None:
        """The loop's verdict: ok, or refused with a reason (e.g. "controller change needs disabled")."""
        with self._lock:
            if self._state in (_State.REPLIED, _State.WITHDRAWN):
                return
            self._state = _State.REPLIED
            self._ok = bool(ok)
            self._error = None if ok else (error or "refused by the control loop")
        self._done.set()

    def _take(self) -> bool:
        with self._lock:
            if self._state is not _State.PENDING:
                return False
            self._state = _State.TAKEN
            return True

    def _withdraw(self) -> bool:
        """Withdraw if the loop has not taken it yet; False means the loop has it."""
        with self._lock:
            if self._state is _State.PENDING:
                self._state = _State.WITHDRAWN
                return True
            return False

    def wait(self, timeout_s: float) -> dict[str, Any] | None:
        """The reply dict once the loop answered, or None on timeout."""
        if not self._done.wait(timeout_s):
            return None
        return {"ok": True} if self._ok else {"ok": False, "error": self._error}


class CommandInbox:
    """Thread-safe FIFO between the queryable callbacks and the loop; `drain` never blocks."""

    _EMPTY: Final[tuple[PendingCommand, ...]] = ()

    def __init__(self, capacity: int = 64) -> None:
        self._capacity = capacity
        self._queue: collections.deque[PendingCommand] = collections.deque()
        self._lock = threading.Lock()

    def put(self, pending: PendingCommand) -> bool:
        with self._lock:
            if len(self._queue) >= self._capacity:
                return False
            self._queue.append(pending)
            return True

    def drain(self) -> Sequence[PendingCommand]:
        """All commands received since the last call, in arrival order (empty fast path: no lock)."""
        if not self._queue:
            return self._EMPTY
        with self._lock:
            items = list(self._queue)
            self._queue.clear()
        return [p for p in items if p._take()]

    def __len__(self) -> int:
        return len(self._queue)


# --------------------------------------------------------------------------- validation


def _reject_constant(name: str) -> float:
    raise CommandError(f"invalid JSON number {name}")


def parse_payload(raw: bytes) -> dict[str, Any]:
    """Request bytes -> JSON object ({} for an empty payload); CommandError otherwise."""
    if len(raw) > MAX_PAYLOAD_BYTES:
        raise CommandError(f"payload too large ({len(raw)} bytes > {MAX_PAYLOAD_BYTES})")
    if not raw.strip():
        return {}
    try:
        obj = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
    except CommandError:
        raise
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise CommandError(f"payload is not UTF-8 JSON: {exc}") from exc
    if not isinstance(obj, dict):
        raise CommandError(f"payload must be a JSON object, got {type(obj).__name__}")
    return obj


def _check_trajectory(params: TrajectoryParams, limits: TrajectoryLimits) -> None:
    n = limits.n_joints
    if len(params.amplitude_deg) != n:
        raise CommandError(f"trajectory has {len(params.amplitude_deg)} joints, the robot has {n}")
    max_a = limits.per_joint(limits.max_amplitude_deg)
    max_w = limits.per_joint(limits.max_omega_rad_s)
    offsets = params.offset_deg or [0.0] * n
    for j in range(n):
        a, w = params.amplitude_deg[j], params.omega_rad_s[j]
        if not (math.isfinite(a) and 0.0 <= a <= max_a[j]):
            raise CommandError(f"joint {j}: amplitude_deg {a} outside [0, {max_a[j]}]")
        if not (math.isfinite(w) and 0.0 < w <= max_w[j]):
            raise CommandError(f"joint {j}: omega_rad_s {w} outside (0, {max_w[j]}]")
        if limits.q_min_deg is not None and offsets[j] - a < limits.q_min_deg[j]:
            raise CommandError(
                f"joint {j}: offset - amplitude {offsets[j] - a} deg below {limits.q_min_deg[j]}"
            )
        if limits.q_max_deg is not None and offsets[j] + a > limits.q_max_deg[j]:
            raise CommandError(
                f"joint {j}: offset + amplitude {offsets[j] + a} deg above {limits.q_max_deg[j]}"
            )


def validate_command(
    verb: str, raw: bytes, *, limits: TrajectoryLimits, controllers: Iterable[str]
) -> Command:
    """Parse and check one request; raises CommandError with the reason to send back."""
    try:
        v = Verb(verb)
    except ValueError:
        raise CommandError(f"unknown verb {verb!r}") from None
    obj = parse_payload(raw)
    if v is Verb.TRAJECTORY:
        # TrajectoryParams has the paper's defaults; a remote request must say what it wants.
        missing = [k for k in ("amplitude_deg", "omega_rad_s") if k not in obj]
        if missing:
            raise CommandError(f"trajectory: missing required field(s) {missing}")
        try:
            params = TrajectoryParams.model_validate(obj, strict=True)
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(p) for p in first["loc"]) or "payload"
            raise CommandError(f"trajectory: {where}: {first['msg']}") from None
        _check_trajectory(params, limits)
        return Command(v, params)
    if v is Verb.CONTROLLER:
        unknown = set(obj) - {"name"}
        if unknown:
            raise CommandError(f"controller: unknown field(s) {sorted(unknown)}")
        name = obj.get("name")
        allowed = sorted(controllers)
        if not isinstance(name, str):
            raise CommandError(f'controller: "name" must be a string, one of {allowed}')
        if name not in allowed:
            raise CommandError(f"controller: unknown controller {name!r}, expected one of {allowed}")
        return Command(v, ControllerArgs(name))
    if obj:
        raise CommandError(f"{v.value}: takes no arguments, got field(s) {sorted(obj)}")
    return Command(v)


# --------------------------------------------------------------------------- zenoh side


class CommandServer:
    """Declares the six `cmd/<verb>` queryables on a session and feeds `inbox`."""

    def __init__(
        self,
        session: zenoh.Session,
        *,
        robot: str,
        limits: TrajectoryLimits,
        controllers: Iterable[str],
        reply_timeout_s: float = DEFAULT_REPLY_TIMEOUT_S,
        inbox: CommandInbox | None = None,
    ) -> None:
        self.robot = robot
        self.limits = limits
        self.controllers = frozenset(controllers)
        self.reply_timeout_s = reply_timeout_s
        self.inbox = inbox if inbox is not None else CommandInbox()
        self.rejected = 0  # requests refused by validation (never reached the loop)
        self._queryables: list[zenoh.Queryable[None]] = []
        try:
            for verb in Verb:
                # One queryable (and so one callback thread) per verb: an ESTOP never waits behind
                # an "enable" that is waiting for the loop.
                self._queryables.append(
                    session.declare_queryable(schema.cmd_key(robot, verb), self._handler(verb))
                )
        except BaseException:
            self.close()
            raise

    def _handler(self, verb: Verb) -> Callable[[zenoh.Query], None]:
        key = schema.cmd_key(self.robot, verb)

        def on_query(query: zenoh.Query) -> None:
            try:
                payload = query.payload
                reply = self.handle(verb, b"" if payload is None else payload.to_bytes())
                query.reply(key, json.dumps(reply).encode(), encoding=zenoh.Encoding.APPLICATION_JSON)
            except Exception:  # never let an exception kill the callback thread
                log.exception("command %s failed", verb.value)
            finally:
                drop_query(query)

        return on_query

    def handle(self, verb: str, raw: bytes) -> dict[str, Any]:
        """Validate, hand to the loop and wait for its answer; the reply dict to send back."""
        try:
            command = validate_command(verb, raw, limits=self.limits, controllers=self.controllers)
        except CommandError as exc:
            self.rejected += 1
            return {"ok": False, "error": str(exc)}
        pending = PendingCommand(command)
        if not self.inbox.put(pending):
            return {"ok": False, "error": "busy: command inbox full (loop not draining)"}
        reply = pending.wait(self.reply_timeout_s)
        if reply is not None:
            return reply
        if pending._withdraw():
            return {
                "ok": False,
                "error": f"timeout: loop not running (no answer within {self.reply_timeout_s} s)",
            }
        # The loop took it but has not answered yet: give it a little longer, then say so honestly.
        reply = pending.wait(_TAKEN_GRACE_S)
        if reply is not None:
            return reply
        return {"ok": False, "error": "timeout: the loop took the command but did not answer; state unknown"}

    def close(self) -> None:
        for q in self._queryables:
            undeclare(q)
        self._queryables.clear()

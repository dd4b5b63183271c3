"""Telemetry wire schema v2: the one place that owns key expressions and payload encoding.

WHY one module: the daemon, the dashboard and any non-Python reader must agree byte for byte, and
a schema version lets a reader refuse data it does not understand instead of misplotting it.
This module imports no zenoh, so `dashboards/` and tools can depend on it cheaply.

Encoding: UTF-8 JSON (readable from any language). Key expressions (robot = config robot name,
e.g. "mrm2"):

- ``mrm/<robot>/telemetry`` — one message per BATCH of consecutive cycle samples (batch every 50
  samples or 50 ms, whichever first; configurable). Columnar::

    {"schema": 2, "robot": "mrm2", "seq_first": 1000, "seq_last": 1049,
     "joint_names": ["joint1", "joint2"],
     "dropped_total": 0,            # samples the publisher dropped so far (queue full)
     "t_s": [...], "period_s": [...], "compute_latency_s": [...],
     "deadline_missed": [0, 1, ...], "enabled": [0, 1, ...],
     "joints": {"q_d_rad": [[...j1...], [...j2...]], "q_rad": ..., "e_rad": ..., "r_rad_s": ...,
                "tau_cmd_nm": ..., "tau_est_nm": ..., "current_cmd_a": ...,
                "u_robust_nm": ..., ...},       # + the law's per-joint signals, by name
     "weights": {"w_z": [[[node0 values...], ... nodes], ... per joint], ...},  # per-node signals
     "labels": {"u_robust_nm": "robust term (N·m)", ...}}  # legend text per signal (optional)

  The law's signals are whatever the running law declares (`Controller.SIGNALS`): rbf_robust
  sends u_robust_nm, u_adaptive_nm, u_nn_nm in "joints" and w_z, w_d in "weights"; pd sends
  none. A batch that spans a change of law carries every signal of either, null where absent.
  seq_first..seq_last are contiguous cycle counters (CycleSample.seq); a subscriber detects a gap
  when seq_first != previous seq_last + 1. Non-finite floats (NaN, ±inf) are encoded as JSON
  ``null`` (strict JSON has no NaN) and decode back to NaN.
- ``mrm/<robot>/events`` — {"schema": 2, "robot": ..., "t_wall_unix_s": float, "t_s": float,
  "kind": "fault"|"state"|"warning"|"info", "message": str, "fields": {...}}
- ``mrm/<robot>/status`` (queryable) — reply JSON {"schema": 2, "robot": ...,
  "state": "disabled"|"enabled"|"fault", "controller": str, "cycles": int, "stats": {...}}
- ``mrm/<robot>/alive`` — liveliness token.
- ``mrm/<robot>/cmd/<verb>`` (queryables), verbs enable, disable, estop, clear, trajectory,
  controller; request payload JSON (may be empty for the first four), reply JSON
  {"ok": bool, "error": str (only when not ok)}.

Readers ignore unknown top-level keys (additions within v2 stay compatible); a different
``schema`` number is refused with `SchemaError`. v1 had the paper's fixed set instead of named
signals (`u_robust_nm`, `u_adaptive_nm` always, `w_z`, `w_d` top level, zeros for pd).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from service.sample import CycleSample

SCHEMA_VERSION: Final = 2
KEY_PREFIX: Final = "mrm"

# Per-joint time series every batch carries in "joints", in wire order (names = CycleSample
# attributes); the law's per-joint signals follow them there.
JOINT_FIELDS: Final[tuple[str, ...]] = (
    "q_d_rad",
    "q_rad",
    "e_rad",
    "r_rad_s",
    "tau_cmd_nm",
    "tau_est_nm",
    "current_cmd_a",
)
EVENT_KINDS: Final[frozenset[str]] = frozenset({"fault", "state", "warning", "info"})
STATES: Final[frozenset[str]] = frozenset({"disabled", "enabled", "fault"})
CMD_VERBS: Final[tuple[str, ...]] = ("enable", "disable", "estop", "clear", "trajectory", "controller")

F64 = NDArray[np.float64]


class SchemaError(ValueError):
    """A payload is not valid schema-v2 telemetry (malformed, wrong shape or other version)."""


# --------------------------------------------------------------------------- key expressions


def _check_robot(robot: str) -> str:
    # "*" is the wildcard form; anything else must be one plain key chunk.
    if robot != "*" and (not robot or any(c in robot for c in "/*$?#")):
        raise ValueError(f"robot name {robot!r} is not a single zenoh key chunk")
    return robot


def telemetry_key(robot: str) -> str:
    """`mrm/<robot>/telemetry`; robot="*" gives the subscribe-to-all wildcard."""
    return f"{KEY_PREFIX}/{_check_robot(robot)}/telemetry"


def events_key(robot: str) -> str:
    """`mrm/<robot>/events`."""
    return f"{KEY_PREFIX}/{_check_robot(robot)}/events"


def status_key(robot: str) -> str:
    """`mrm/<robot>/status` (queryable)."""
    return f"{KEY_PREFIX}/{_check_robot(robot)}/status"


def alive_key(robot: str) -> str:
    """`mrm/<robot>/alive` (liveliness token)."""
    return f"{KEY_PREFIX}/{_check_robot(robot)}/alive"


def cmd_key(robot: str, verb: str) -> str:
    """`mrm/<robot>/cmd/<verb>`; verb="*" gives the wildcard over all verbs."""
    if verb != "*" and verb not in CMD_VERBS:
        raise ValueError(f"unknown command verb {verb!r}; expected one of {', '.join(CMD_VERBS)}")
    return f"{KEY_PREFIX}/{_check_robot(robot)}/cmd/{verb}"


def robot_from_key(key: str) -> str:
    """The robot chunk of any `mrm/<robot>/...` key (how a wildcard subscriber tells robots apart)."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != KEY_PREFIX or not parts[1]:
        raise SchemaError(f"key {key!r} is not of the form {KEY_PREFIX}/<robot>/...")
    return parts[1]


# --------------------------------------------------------------------------- JSON helpers


def _nan_to_null(arr: NDArray[Any]) -> Any:
    """Nested lists for JSON; non-finite values become None (the common all-finite case is one check)."""
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        obj = arr.astype(object)
        obj[~np.isfinite(arr)] = None
        return obj.tolist()
    return arr.tolist()


def json_default(obj: object) -> Any:
    # Event fields come from the loop: numpy scalars/arrays and tuples are common, anything else -> str.
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return _nan_to_null(obj)
    if isinstance(obj, (set, frozenset)):
        return sorted(obj, key=str)
    return str(obj)


def sanitize(obj: Any) -> Any:
    """Replace non-finite floats by None recursively (strict JSON), for small dicts like events/status."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): sanitize(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [sanitize(v) for v in obj]
    if isinstance(obj, np.generic):
        return sanitize(obj.item())
    if isinstance(obj, np.ndarray):
        return _nan_to_null(obj)
    return obj


def dumps(obj: Any) -> bytes:
    """Strict compact JSON (non-finite floats must already be None: see `sanitize`)."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False, default=json_default).encode("utf-8")


def _loads_object(payload: bytes | bytearray | memoryview | str) -> dict[str, Any]:
    try:
        text = payload if isinstance(payload, str) else bytes(payload).decode("utf-8")
        obj = json.loads(text)
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise SchemaError(f"payload is not UTF-8 JSON: {exc}") from exc
    if not isinstance(obj, dict):
        raise SchemaError(f"payload must be a JSON object, got {type(obj).__name__}")
    version = obj.get("schema")
    if version != SCHEMA_VERSION or isinstance(version, bool):
        raise SchemaError(f"schema version {version!r} is not supported (expected {SCHEMA_VERSION})")
    return obj


def _get(obj: Mapping[str, Any], key: str, typ: type | tuple[type, ...]) -> Any:
    if key not in obj:
        raise SchemaError(f"missing field {key!r}")
    value = obj[key]
    # bool is an int subclass in Python but not a number on the wire.
    if isinstance(value, bool) and bool not in (typ if isinstance(typ, tuple) else (typ,)):
        raise SchemaError(f"field {key!r} must be {typ}, got bool")
    if not isinstance(value, typ):
        raise SchemaError(f"field {key!r} has type {type(value).__name__}")
    return value


def _float_array(value: Any, shape: tuple[int, ...], name: str) -> F64:
    """Nested JSON lists -> float64 array of exactly `shape`; null -> NaN."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise SchemaError(f"field {name!r} is not a numeric array: {exc}") from exc
    if arr.size == 0 and math.prod(shape) == 0 and arr.ndim <= len(shape):
        return arr.reshape(shape)  # JSON cannot carry the trailing dims of an empty array
    if arr.shape != shape:
        raise SchemaError(f"field {name!r} has shape {arr.shape}, expected {shape}")
    return arr


def _flag_array(value: Any, n: int, name: str) -> NDArray[np.bool_]:
    if not isinstance(value, list) or len(value) != n:
        raise SchemaError(f"field {name!r} must be a list of {n} 0/1 flags")
    if any(isinstance(v, bool) or v not in (0, 1) for v in value):
        raise SchemaError(f"field {name!r} must contain only 0 or 1")
    return np.array(value, dtype=np.bool_)


# --------------------------------------------------------------------------- telemetry batches


@dataclass(frozen=True, slots=True)
class TelemetryBatch:
    """One decoded `mrm/<robot>/telemetry` message; N = seq_last - seq_first + 1 samples, J joints."""

    robot: str
    seq_first: int
    seq_last: int
    joint_names: tuple[str, ...]
    dropped_total: int
    t_s: F64  # (N,)
    period_s: F64  # (N,)
    compute_latency_s: F64  # (N,)
    deadline_missed: NDArray[np.bool_]  # (N,)
    enabled: NDArray[np.bool_]  # (N,)
    joints: dict[str, F64]  # JOINT_FIELDS, then the law's per-joint signals -> (J, N)
    weights: dict[str, F64]  # the law's per-node signals -> (J, nodes, N)
    labels: dict[str, str]  # signal name -> legend text with unit (may lack some names)

    @property
    def n_samples(self) -> int:
        return self.seq_last - self.seq_first + 1

    @property
    def signals(self) -> tuple[str, ...]:
        """The law's per-joint signals, in wire order."""
        return tuple(name for name in self.joints if name not in JOINT_FIELDS)

    @property
    def signal_layout(self) -> tuple[tuple[str, str, int], ...]:
        """(name, label, nodes) per law signal, nodes 0 for per-joint ones: what the dashboard lays out."""
        per_joint = ((n, self.labels.get(n, n), 0) for n in self.signals)
        per_node = ((n, self.labels.get(n, n), int(w.shape[1])) for n, w in self.weights.items())
        return (*per_joint, *per_node)


def _signal_names(samples: Sequence[CycleSample]) -> list[str]:
    """Every signal any sample of the batch carries, in order of first appearance."""
    names: dict[str, None] = {}
    for s in samples:
        names.update(dict.fromkeys(s.signals))
    return list(names)


def _signal_column(samples: Sequence[CycleSample], name: str) -> F64:
    """(N, *shape) of one law signal; NaN in the samples of a law that does not report it."""
    shape = next(np.shape(s.signals[name]) for s in samples if name in s.signals)
    nan = np.full(shape, math.nan)
    return np.array([s.signals.get(name, nan) for s in samples], dtype=np.float64)


def encode_batch(
    samples: Sequence[CycleSample],
    *,
    robot: str,
    joint_names: Sequence[str],
    dropped_total: int,
    labels: Mapping[str, str] | None = None,
) -> bytes:
    """Columnar JSON for consecutive samples; raises ValueError if empty, non-contiguous or misshaped.

    Contiguity is required because the receiver infers every seq from seq_first..seq_last; a
    publisher that dropped samples must split the batch at the gap.
    """
    if not samples:
        raise ValueError("cannot encode an empty batch")
    _check_robot(robot)
    if robot == "*":
        raise ValueError("a batch needs a concrete robot name, not '*'")
    n = len(samples)
    seq_first = int(samples[0].seq)
    seq_last = int(samples[-1].seq)
    if seq_last - seq_first + 1 != n or any(int(s.seq) != seq_first + i for i, s in enumerate(samples)):
        raise ValueError(f"samples are not contiguous: seq {seq_first}..{seq_last} with {n} samples")
    n_joints = len(joint_names)
    joints: dict[str, Any] = {}
    weights: dict[str, Any] = {}
    for name in JOINT_FIELDS:
        # (N, J) -> (J, N): one row per joint on the wire.
        arr = np.array([getattr(s, name) for s in samples], dtype=np.float64)
        if arr.shape != (n, n_joints):
            raise ValueError(f"{name}: shape {arr.shape[1:]} per sample, expected ({n_joints},)")
        joints[name] = _nan_to_null(arr.T)
    for name in _signal_names(samples):
        if name in JOINT_FIELDS:
            raise ValueError(f"law signal {name!r} reuses the name of a cycle field")
        try:
            arr = _signal_column(samples, name)
        except ValueError as exc:  # ragged: the shape changed within the batch
            raise ValueError(f"{name}: shapes differ between samples") from exc
        if arr.ndim == 2 and arr.shape[1] == n_joints:
            joints[name] = _nan_to_null(arr.T)
        elif arr.ndim == 3 and arr.shape[1] == n_joints:
            weights[name] = _nan_to_null(np.transpose(arr, (1, 2, 0)))  # (J, nodes, N)
        else:
            raise ValueError(
                f"{name}: shape {arr.shape[1:]} per sample, expected ({n_joints},) or ({n_joints}, nodes)"
            )
    scalars = np.array([(s.t_s, s.period_s, s.compute_latency_s) for s in samples], dtype=np.float64)
    msg = {
        "schema": SCHEMA_VERSION,
        "robot": robot,
        "seq_first": seq_first,
        "seq_last": seq_last,
        "joint_names": list(joint_names),
        "dropped_total": int(dropped_total),
        "t_s": _nan_to_null(scalars[:, 0]),
        "period_s": _nan_to_null(scalars[:, 1]),
        "compute_latency_s": _nan_to_null(scalars[:, 2]),
        "deadline_missed": [1 if s.deadline_missed else 0 for s in samples],
        "enabled": [1 if s.enabled else 0 for s in samples],
        "joints": joints,
        "weights": weights,
        "labels": {k: v for k, v in (labels or {}).items() if k in joints or k in weights},
    }
    return dumps(msg)


def decode_batch(payload: bytes | bytearray | memoryview | str) -> TelemetryBatch:
    """Parse and fully validate one telemetry message; raises SchemaError on anything unexpected."""
    obj = _loads_object(payload)
    robot = _get(obj, "robot", str)
    seq_first = _get(obj, "seq_first", int)
    seq_last = _get(obj, "seq_last", int)
    n = seq_last - seq_first + 1
    if seq_first < 0 or n < 1:
        raise SchemaError(f"bad sequence range {seq_first}..{seq_last}")
    names = _get(obj, "joint_names", list)
    if not all(isinstance(x, str) for x in names):
        raise SchemaError("joint_names must be strings")
    n_joints = len(names)
    dropped_total = _get(obj, "dropped_total", int)
    if dropped_total < 0:
        raise SchemaError("dropped_total must be >= 0")
    joints_obj = _get(obj, "joints", dict)
    joints = {name: _float_array(_get(joints_obj, name, list), (n_joints, n), name) for name in JOINT_FIELDS}
    for name, value in joints_obj.items():
        if name not in joints:
            joints[name] = _float_array(value, (n_joints, n), f"joints.{name}")
    weights = {}
    for name, value in _get(obj, "weights", dict).items():
        nodes = len(value[0]) if isinstance(value, list) and value and isinstance(value[0], list) else 0
        weights[name] = _float_array(value, (n_joints, nodes, n), f"weights.{name}")
    return TelemetryBatch(
        robot=robot,
        seq_first=seq_first,
        seq_last=seq_last,
        joint_names=tuple(names),
        dropped_total=dropped_total,
        t_s=_float_array(_get(obj, "t_s", list), (n,), "t_s"),
        period_s=_float_array(_get(obj, "period_s", list), (n,), "period_s"),
        compute_latency_s=_float_array(_get(obj, "compute_latency_s", list), (n,), "compute_latency_s"),
        deadline_missed=_flag_array(obj.get("deadline_missed"), n, "deadline_missed"),
        enabled=_flag_array(obj.get("enabled"), n, "enabled"),
        joints=joints,
        weights=weights,
        labels=_labels(obj.get("labels", {})),
    )


def _labels(value: Any) -> dict[str, str]:
    if not isinstance(value, dict) or not all(isinstance(v, str) for v in value.values()):
        raise SchemaError("labels must map signal names to strings")
    return dict(value)


# --------------------------------------------------------------------------- events


@dataclass(frozen=True, slots=True)
class Event:
    """One `mrm/<robot>/events` message."""

    robot: str
    t_wall_unix_s: float
    t_s: float  # controller (monotonic) time of the event
    kind: str  # one of EVENT_KINDS
    message: str
    fields: dict[str, Any] = field(default_factory=dict)


def encode_event(
    *,
    robot: str,
    kind: str,
    message: str,
    t_s: float,
    t_wall_unix_s: float | None = None,
    fields: Mapping[str, object] | None = None,
) -> bytes:
    """JSON for one event; fields must be JSON-like (numpy values are converted, others stringified)."""
    if kind not in EVENT_KINDS:
        raise ValueError(f"event kind {kind!r} not in {sorted(EVENT_KINDS)}")
    _check_robot(robot)
    msg = {
        "schema": SCHEMA_VERSION,
        "robot": robot,
        "t_wall_unix_s": time.time() if t_wall_unix_s is None else float(t_wall_unix_s),
        "t_s": float(t_s),
        "kind": kind,
        "message": str(message),
        "fields": sanitize(dict(fields or {})),
    }
    return dumps(sanitize(msg))


def decode_event(payload: bytes | bytearray | memoryview | str) -> Event:
    """Parse one event; raises SchemaError on bad input."""
    obj = _loads_object(payload)
    kind = _get(obj, "kind", str)
    if kind not in EVENT_KINDS:
        raise SchemaError(f"unknown event kind {kind!r}")
    t_wall = _get(obj, "t_wall_unix_s", (int, float, type(None)))
    t_s = _get(obj, "t_s", (int, float, type(None)))
    return Event(
        robot=_get(obj, "robot", str),
        t_wall_unix_s=math.nan if t_wall is None else float(t_wall),
        t_s=math.nan if t_s is None else float(t_s),
        kind=kind,
        message=_get(obj, "message", str),
        fields=dict(_get(obj, "fields", dict)),
    )


# --------------------------------------------------------------------------- status and command replies


@dataclass(frozen=True, slots=True)
class Status:
    """The `mrm/<robot>/status` reply."""

    robot: str
    state: str  # one of STATES
    controller: str
    cycles: int
    stats: dict[str, Any] = field(default_factory=dict)


def encode_status(*, robot: str, state: str, controller: str, cycles: int, stats: Mapping[str, Any]) -> bytes:
    """JSON for a status reply."""
    if state not in STATES:
        raise ValueError(f"state {state!r} not in {sorted(STATES)}")
    msg = {
        "schema": SCHEMA_VERSION,
        "robot": robot,
        "state": state,
        "controller": str(controller),
        "cycles": int(cycles),
        "stats": sanitize(dict(stats)),
    }
    return dumps(msg)


def decode_status(payload: bytes | bytearray | memoryview | str) -> Status:
    """Parse a status reply; raises SchemaError on bad input."""
    obj = _loads_object(payload)
    state = _get(obj, "state", str)
    if state not in STATES:
        raise SchemaError(f"unknown state {state!r}")
    return Status(
        robot=_get(obj, "robot", str),
        state=state,
        controller=_get(obj, "controller", str),
        cycles=_get(obj, "cycles", int),
        stats=dict(_get(obj, "stats", dict)),
    )


def encode_reply(ok: bool, error: str | None = None) -> bytes:
    """Command reply {"ok": bool, "error": str (only when not ok)}."""
    if ok:
        return dumps({"ok": True})
    return dumps({"ok": False, "error": error or "unspecified error"})


def decode_reply(payload: bytes | bytearray | memoryview | str) -> dict[str, Any]:
    """Parse a command reply into {"ok": bool[, "error": str]}; a malformed reply becomes ok=False."""
    try:
        text = payload if isinstance(payload, str) else bytes(payload).decode("utf-8")
        obj = json.loads(text)
    except (UnicodeDecodeError, ValueError) as exc:
        return {"ok": False, "error": f"malformed reply: {exc}"}
    if not isinstance(obj, dict) or not isinstance(obj.get("ok"), bool):
        return {"ok": False, "error": f"malformed reply: {text[:200]!r}"}
    if obj["ok"]:
        return {"ok": True}
    return {"ok": False, "error": str(obj.get("error", "unspecified error"))}

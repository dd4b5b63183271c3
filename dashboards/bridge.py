"""Zenoh telemetry -> Rerun, in batches: the live dashboard's data path.

WHY this shape: at 1 kHz, per-row `rr.log` costs ~45 µs a call, so samples are buffered and
written with one `send_columns` per entity per flush (default every 100 ms). Zenoh callbacks only
enqueue raw payloads; decoding and logging happen on the caller's thread in `pump()`/`flush()`,
so a slow viewer never stalls Zenoh. Sequence numbers are checked per robot: a gap or a daemon
restart (sequence going back) becomes an event in the log, never an exception.
"""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import zenoh
from numpy.typing import NDArray

from dashboards import blueprint as bp
from dashboards.arm3d import ArmModel, UrdfError
from service.telemetry.schema import (
    Event,
    SchemaError,
    TelemetryBatch,
    alive_key,
    decode_batch,
    decode_event,
    events_key,
    robot_from_key,
    telemetry_key,
)
from service.telemetry.session import check_config

F64 = NDArray[np.float64]
LEVELS = {"fault": "ERROR", "warning": "WARN", "state": "INFO"}
BRIDGE_ROBOT = "bridge"  # where problems that belong to no robot are logged


@dataclass(slots=True)
class _Run:
    """Per-robot state of the current daemon run as seen by the subscriber."""

    joint_names: tuple[str, ...]
    last_seq: int
    anchor_unix_s: float  # wall time of seq = 0 for this run
    period_s: float  # the loop's period: seq × period is the run's clock (t_s pauses while disabled)
    arm_stride: int
    misses: int = 0
    dropped_total: int = 0
    index: int = 0  # how many runs this robot has had before (restarts)


@dataclass(slots=True)
class _Segment:
    batch: TelemetryBatch
    wall_s: F64
    misses_cum: F64
    arm_stride: int


@dataclass(slots=True)
class _TextRow:
    wall_s: float
    t_s: float
    text: str
    level: str


@dataclass(slots=True)
class BridgeStats:
    samples: int = 0
    batches: int = 0
    events: int = 0
    gaps: int = 0
    missing_samples: int = 0
    restarts: int = 0
    bad_payloads: int = 0


@dataclass(slots=True)
class _Pending:
    segments: list[_Segment] = field(default_factory=list)
    texts: list[_TextRow] = field(default_factory=list)


def _deg(x: F64) -> F64:
    return np.degrees(x)


class Bridge:
    """Decoded telemetry in, Rerun columns out. No Zenoh here, so tests and replays can drive it."""

    def __init__(
        self,
        rec: rr.RecordingStream,
        *,
        urdf_path: Path | None = None,
        arm_hz: float = 30.0,
        live: bool = True,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.rec = rec
        self.urdf_path = urdf_path
        self.arm_hz = arm_hz
        self.live = live
        self.clock = clock
        self.stats = BridgeStats()
        self._runs: dict[str, _Run] = {}
        self._pending: dict[str, _Pending] = {}
        self._layout: dict[str, tuple[tuple[str, ...], bp.SignalLayout]] = {}
        self._styled: set[str] = set()
        self._arms: dict[tuple[str, ...], ArmModel | None] = {}
        self._last_wall: dict[str, float] = {}

    def switch_recording(self, rec: rr.RecordingStream) -> None:
        """Continue on another RecordingStream (a new .rrd segment): blueprint and styles go again."""
        self.flush()
        self.rec = rec
        self._styled.clear()
        if self._layout:
            rec.send_blueprint(bp.build_blueprint(self._layout, live=self.live))
            for robot, (joint_names, signals) in self._layout.items():
                self._log_styles(robot, joint_names, signals)

    # ------------------------------------------------------------------ input

    def on_telemetry(self, key: str, payload: bytes, recv_unix_s: float | None = None) -> None:
        """One raw `mrm/<robot>/telemetry` payload; bad payloads become a warning event."""
        recv = self.clock() if recv_unix_s is None else recv_unix_s
        try:
            batch = decode_batch(payload)
        except SchemaError as exc:
            self._bad_payload(key, f"bad telemetry payload on {key}: {exc}", recv)
            return
        self.ingest(batch, recv)

    def on_event(self, key: str, payload: bytes, recv_unix_s: float | None = None) -> None:
        """One raw `mrm/<robot>/events` payload."""
        recv = self.clock() if recv_unix_s is None else recv_unix_s
        try:
            ev = decode_event(payload)
        except SchemaError as exc:
            self._bad_payload(key, f"bad event payload on {key}: {exc}", recv)
            return
        self.ingest_event(ev, recv)

    def on_alive(self, key: str, present: bool, recv_unix_s: float | None = None) -> None:
        """Liveliness of a daemon: shown in its event log, so a restart is visible as gone/alive."""
        recv = self.clock() if recv_unix_s is None else recv_unix_s
        robot = self._robot_or_bridge(key)
        text = f"[bridge] daemon {robot} is {'alive' if present else 'gone (liveliness token lost)'}"
        self._text(robot, recv, math.nan, text, "INFO" if present else "WARN")

    def _robot_or_bridge(self, key: str) -> str:
        try:
            return robot_from_key(key)
        except SchemaError:
            return BRIDGE_ROBOT

    def _bad_payload(self, key: str, text: str, recv: float) -> None:
        self.stats.bad_payloads += 1
        self._text(self._robot_or_bridge(key), recv, math.nan, f"[bridge] {text}", "WARN")

    def _text(self, robot: str, wall_s: float, t_s: float, text: str, level: str) -> None:
        self.stats.events += 1
        self._pending.setdefault(robot, _Pending()).texts.append(_TextRow(wall_s, t_s, text, level))

    def ingest_event(self, ev: Event, recv_unix_s: float) -> None:
        wall = ev.t_wall_unix_s if math.isfinite(ev.t_wall_unix_s) else recv_unix_s
        extra = f" {json.dumps(ev.fields, sort_keys=True, default=str)}" if ev.fields else ""
        level = LEVELS.get(ev.kind, "INFO")
        self._text(ev.robot, wall, ev.t_s, f"[{ev.kind}] {ev.message}{extra}", level)

    def ingest(self, batch: TelemetryBatch, recv_unix_s: float) -> None:
        """Check continuity, place the batch on the wall timeline, queue it for the next flush."""
        robot = batch.robot
        n = batch.n_samples
        t_first = float(batch.t_s[0])
        run = self._runs.get(robot)
        # Only seq says "new daemon": t_s is controller time and restarts at 0 on every enable.
        restart = run is not None and (
            batch.seq_first <= run.last_seq or batch.joint_names != run.joint_names
        )  # a change of law (other signals) is the same run: the blueprint follows it
        if run is None or restart:
            if run is not None:
                self.stats.restarts += 1
                self._text(
                    robot,
                    recv_unix_s,
                    t_first,
                    f"[bridge] daemon restarted: seq {batch.seq_first} follows {run.last_seq} "
                    f"(run {run.index + 1})",
                    "WARN",
                )
            else:
                self._text(
                    robot,
                    recv_unix_s,
                    t_first,
                    f"[bridge] telemetry from {robot} from seq {batch.seq_first}",
                    "INFO",
                )
            period = float(np.nanmedian(batch.period_s)) if np.isfinite(batch.period_s).any() else 1e-3
            period = period if period > 0 else 1e-3
            anchor = recv_unix_s - batch.seq_last * period
            prev_wall = self._last_wall.get(robot, -math.inf)
            if anchor + batch.seq_first * period <= prev_wall:  # monotonic across restarts
                anchor = prev_wall + 1e-3 - batch.seq_first * period
            stride = max(1, round(1.0 / (self.arm_hz * period))) if self.arm_hz > 0 and period > 0 else 0
            run = _Run(
                joint_names=batch.joint_names,
                last_seq=batch.seq_first - 1,
                anchor_unix_s=anchor,
                period_s=period,
                arm_stride=stride,
                dropped_total=batch.dropped_total,
                index=0 if run is None else run.index + 1,
            )
            self._runs[robot] = run
            self._ensure_layout(robot, batch)
        elif batch.seq_first != run.last_seq + 1:
            missing = batch.seq_first - run.last_seq - 1
            self.stats.gaps += 1
            self.stats.missing_samples += missing
            self._text(
                robot,
                recv_unix_s,
                t_first,
                f"[bridge] gap: {missing} samples missing (seq {run.last_seq + 1}..{batch.seq_first - 1})",
                "WARN",
            )
        if batch.dropped_total > run.dropped_total:
            self._text(
                robot,
                recv_unix_s,
                t_first,
                f"[bridge] publisher dropped {batch.dropped_total - run.dropped_total} samples "
                f"(total {batch.dropped_total})",
                "WARN",
            )
        run.dropped_total = batch.dropped_total
        misses_cum = run.misses + np.cumsum(batch.deadline_missed).astype(np.float64)
        run.misses = int(misses_cum[-1])
        run.last_seq = batch.seq_last
        seq = np.arange(batch.seq_first, batch.seq_last + 1, dtype=np.float64)
        wall = run.anchor_unix_s + seq * run.period_s
        self._last_wall[robot] = float(np.nanmax(wall)) if np.isfinite(wall).any() else recv_unix_s
        self._pending.setdefault(robot, _Pending()).segments.append(
            _Segment(batch, wall, misses_cum, run.arm_stride)
        )
        self.stats.samples += n
        self.stats.batches += 1

    # ------------------------------------------------------------------ layout

    def _arm_for(self, joint_names: tuple[str, ...]) -> ArmModel | None:
        if joint_names not in self._arms:
            model: ArmModel | None = None
            if self.urdf_path is not None:
                try:
                    model = ArmModel.from_file(self.urdf_path, joint_names)
                except (OSError, UrdfError) as exc:
                    self._text(BRIDGE_ROBOT, self.clock(), math.nan, f"[bridge] no 3D arm: {exc}", "WARN")
            self._arms[joint_names] = model
        return self._arms[joint_names]

    def _ensure_layout(self, robot: str, batch: TelemetryBatch) -> None:
        layout = (batch.joint_names, batch.signal_layout)
        if self._layout.get(robot) != layout:  # new robot, or the law changed: its panels change
            self._layout[robot] = layout
            self.rec.send_blueprint(bp.build_blueprint(self._layout, live=self.live))
        self._log_styles(robot, batch.joint_names, batch.signal_layout)

    def _log_styles(self, robot: str, joint_names: tuple[str, ...], signals: bp.SignalLayout) -> None:
        """Series colours and names (static), once per recording, robot and signal layout."""
        for j in joint_names:
            base = bp.joint_path(robot, j)
            key = f"{base}#{signals}"
            if key in self._styled:
                continue
            self._styled.add(key)
            for s in bp.joint_series(signals).values():
                self.rec.log(f"{base}/{s.suffix}", bp.series_style(s), static=True)
        if robot not in self._styled:
            self._styled.add(robot)
            for s in bp.LOOP_SERIES.values():
                self.rec.log(f"{bp.loop_path(robot)}/{s.suffix}", bp.series_style(s), static=True)
            self.rec.log(bp.arm_path(robot), rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    # ------------------------------------------------------------------ output

    def flush(self) -> None:
        """Write everything queued since the last flush: one send_columns per entity and run."""
        pending, self._pending = self._pending, {}
        for robot, p in pending.items():
            for group in _group_segments(p.segments):
                self._send_group(robot, group)
            if p.texts:
                self._send_texts(robot, p.texts)

    def _send_group(self, robot: str, segs: list[_Segment]) -> None:
        b0 = segs[0].batch
        wall = np.concatenate([s.wall_s for s in segs])
        t_s = np.concatenate([s.batch.t_s for s in segs])
        seq = np.concatenate([np.arange(s.batch.seq_first, s.batch.seq_last + 1) for s in segs])
        idx = [
            rr.TimeColumn(bp.TIMELINE_WALL, timestamp=wall),
            rr.TimeColumn(bp.TIMELINE_T, duration=t_s),
            rr.TimeColumn(bp.TIMELINE_SEQ, sequence=seq),
        ]

        def cat(get: Callable[[TelemetryBatch], F64]) -> F64:
            return np.concatenate([get(s.batch) for s in segs], axis=-1)

        jf = {name: cat(lambda b, name=name: b.joints[name]) for name in b0.joints}  # type: ignore[misc]
        nets = {name: cat(lambda b, name=name: b.weights[name]) for name in b0.weights}  # type: ignore[misc]
        sers = bp.joint_series(b0.signal_layout)
        send = self.rec.send_columns
        for j, name in enumerate(b0.joint_names):
            base = bp.joint_path(robot, name)
            cols: dict[str, F64] = {
                "angle": np.column_stack([_deg(jf["q_d_rad"][j]), _deg(jf["q_rad"][j])]),
                "error": _deg(jf["e_rad"][j]),
                "torque_motor": np.column_stack([jf["tau_cmd_nm"][j], *(jf[n][j] for n in b0.signals)]),
                "torque_link": jf["tau_est_nm"][j],
                "current": jf["current_cmd_a"][j],
                **{name: w[j].T for name, w in nets.items()},
            }
            for role, values in cols.items():
                send(f"{base}/{sers[role].suffix}", indexes=idx, columns=rr.Scalars.columns(scalars=values))
        loop = bp.loop_path(robot)
        ls = bp.LOOP_SERIES
        loop_cols: dict[str, F64] = {
            "period": cat(lambda b: b.period_s) * 1e3,
            "latency": cat(lambda b: b.compute_latency_s) * 1e3,
            "misses": np.concatenate([s.misses_cum for s in segs]),
            "enabled": cat(lambda b: b.enabled.astype(np.float64)),
        }
        for role, values in loop_cols.items():
            send(f"{loop}/{ls[role].suffix}", indexes=idx, columns=rr.Scalars.columns(scalars=values))
        # Drops change per batch, not per sample: one row at each batch's last sample.
        last = np.cumsum([s.batch.n_samples for s in segs]) - 1
        send(
            f"{loop}/{ls['dropped'].suffix}",
            indexes=[
                rr.TimeColumn(bp.TIMELINE_WALL, timestamp=wall[last]),
                rr.TimeColumn(bp.TIMELINE_T, duration=t_s[last]),
                rr.TimeColumn(bp.TIMELINE_SEQ, sequence=seq[last]),
            ],
            columns=rr.Scalars.columns(scalars=np.array([s.batch.dropped_total for s in segs], dtype=float)),
        )
        self._send_arm(robot, b0.joint_names, segs[0].arm_stride, seq, wall, t_s, jf["q_rad"])

    def _send_arm(
        self,
        robot: str,
        names: tuple[str, ...],
        stride: int,
        seq: NDArray[np.int64],
        wall: F64,
        t_s: F64,
        q_rad: F64,
    ) -> None:
        model = self._arm_for(names)
        if model is None or stride <= 0:
            return
        pick = np.flatnonzero(seq % stride == 0)
        if pick.size == 0:
            return
        pts = model.points(q_rad[:, pick].T)  # (M, P, 3)
        m, p = pts.shape[0], pts.shape[1]
        self.rec.send_columns(
            bp.arm_path(robot),
            indexes=[
                rr.TimeColumn(bp.TIMELINE_WALL, timestamp=wall[pick]),
                rr.TimeColumn(bp.TIMELINE_T, duration=t_s[pick]),
                rr.TimeColumn(bp.TIMELINE_SEQ, sequence=seq[pick]),
            ],
            columns=[
                *rr.LineStrips3D.columns(
                    strips=list(pts), radii=np.full(m, 0.012), colors=np.tile(bp.LINK, (m, 1))
                ).partition([1] * m),
                *rr.Points3D.columns(
                    positions=pts.reshape(-1, 3),
                    radii=np.full(m * p, 0.025),
                    colors=np.tile(bp.DESIRED, (m * p, 1)),
                ).partition([p] * m),
            ],
        )

    def _send_texts(self, robot: str, rows: list[_TextRow]) -> None:
        self.rec.send_columns(
            bp.events_path(robot),
            indexes=[
                rr.TimeColumn(bp.TIMELINE_WALL, timestamp=[r.wall_s for r in rows]),
            ],
            columns=rr.TextLog.columns(text=[r.text for r in rows], level=[r.level for r in rows]),
        )


def _group_segments(segs: list[_Segment]) -> list[list[_Segment]]:
    """Consecutive segments with the same joints and law signals can share one send_columns."""
    groups: list[list[_Segment]] = []
    for s in segs:
        b = s.batch
        if groups:
            g0 = groups[-1][0]
            if (
                g0.batch.joint_names == b.joint_names
                and g0.batch.signal_layout == b.signal_layout
                and g0.arm_stride == s.arm_stride
            ):
                groups[-1].append(s)
                continue
        groups.append([s])
    return groups


# ---------------------------------------------------------------------- Zenoh side


def zenoh_config(connect: Sequence[str], *, config_file: Path | None = None) -> zenoh.Config:
    """A loopback-safe subscriber config: peer, no multicast scouting, no listening, fast reconnects.

    With a file, its settings are kept except that multicast scouting is always forced off.
    """
    conf = zenoh.Config.from_file(str(config_file)) if config_file is not None else zenoh.Config()
    if config_file is None:
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("listen/endpoints", "[]")
        # Reconnect quickly after the daemon restarts (defaults back off to 4 s).
        conf.insert_json5(
            "connect/retry",
            json.dumps({"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}),
        )
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    check_config(conf)  # the same loopback rule as the daemon's: no listening beyond this machine
    return conf


class ZenohFeed:
    """Subscribes to telemetry, events and liveliness (robot may be "*") and queues raw payloads."""

    def __init__(self, session: zenoh.Session, robot: str = "*") -> None:
        self._q: queue.SimpleQueue[tuple[str, str, bytes | bool, float]] = queue.SimpleQueue()
        self._subs: list[Any] = []
        now = time.time

        def tele(s: zenoh.Sample) -> None:
            self._q.put(("t", str(s.key_expr), s.payload.to_bytes(), now()))

        def ev(s: zenoh.Sample) -> None:
            self._q.put(("e", str(s.key_expr), s.payload.to_bytes(), now()))

        def alive(s: zenoh.Sample) -> None:
            self._q.put(("a", str(s.key_expr), s.kind == zenoh.SampleKind.PUT, now()))

        self._subs.append(session.declare_subscriber(telemetry_key(robot), tele))
        self._subs.append(session.declare_subscriber(events_key(robot), ev))
        self._subs.append(session.liveliness().declare_subscriber(alive_key(robot), alive, history=True))

    def pump(self, bridge: Bridge) -> int:
        """Hand everything queued so far to the bridge; returns how many messages."""
        n = 0
        while True:
            try:
                kind, key, data, recv = self._q.get_nowait()
            except queue.Empty:
                return n
            n += 1
            if kind == "t":
                assert isinstance(data, bytes)
                bridge.on_telemetry(key, data, recv)
            elif kind == "e":
                assert isinstance(data, bytes)
                bridge.on_event(key, data, recv)
            else:
                bridge.on_alive(key, bool(data), recv)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._subs.clear()


def run_loop(
    bridge: Bridge,
    feed: ZenohFeed,
    stop: threading.Event,
    *,
    flush_period_s: float = 0.1,
    on_flush: Callable[[BridgeStats], None] | None = None,
) -> None:
    """Pump and flush every flush_period_s until stop is set; the tail is flushed before returning."""
    while not stop.wait(flush_period_s):
        feed.pump(bridge)
        bridge.flush()
        if on_flush is not None:
            on_flush(bridge.stats)
    feed.pump(bridge)
    bridge.flush()
    if on_flush is not None:
        on_flush(bridge.stats)

"""Offline replay of a bus traffic log through the estimator and a controller.

Why: a recorded run (drivers.traffic_log) holds everything the daemon saw, so its FEEDBACK
stream can be fed again through the same estimator and the same (or another) control law,
with no robot. Replaying the recorded law and config reproduces the recorded CURRENT_CMD
to the wire's 1e-4 A; another law answers "what would it have commanded here".

How a log becomes cycles (the daemon's own rules; each one then runs the loop's step,
service/cycle.py):
- each SYNC starts a cycle; the first FEEDBACK of each configured node carrying its seq, and
  logged before the cycle's first CURRENT_CMD, belongs to it (later ones arrived after the
  daemon's deadline, others answer an earlier SYNC; duplicates are ignored) — counts are
  unwrapped per node as JointBus does;
- the estimator runs on every complete cycle with τ_w = the previous motor-torque output
  (zero while disabled); an incomplete cycle runs on the previous SYNC's set when late replies,
  logged after that cycle's commands or before this one's, completed it (a delayed sample,
  drivers.joint_bus), else holds the previous output;
- the controller steps only while ENABLED: from the SYNC after an NMT ENABLE (controller
  reset, controller time 0, +dt per cycle) until an NMT DISABLE/ESTOP. The same Safety
  clamps currents and applies the missing-FEEDBACK and limit rules. A cycle whose only
  CURRENT_CMD set is followed by a DISABLE is a fault the daemon raised (e.g. a module
  fault, which the log alone cannot re-derive): its output is zero, as on the wire.
- the recorded current of a cycle is the first CURRENT_CMD per node with the SYNC's seq.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from drivers.codec import CurrentCmd, Feedback, Nmt, ProtocolError, Sync, decode_frame
from drivers.joint_bus import CycleReadout, PreviousSet
from drivers.protocol import CURRENT_SCALE_A, NmtCommand
from drivers.traffic_log import read_frames
from drivers.unwrap import Unwrapper
from service.config import MrmConfig
from service.controllers.base import Controller
from service.daemon import build_core
from service.safety import Cause, Violation

__all__ = ["ReplayResult", "ReplaySummary", "replay"]

F64 = NDArray[np.float64]
LogPaths = str | Path | Sequence[str | Path]


@dataclass(frozen=True)
class ReplaySummary:
    controller: str
    frames: int
    cycles: int
    enabled_cycles: int
    enables: int  # NMT ENABLE frames followed by a cycle
    missing_feedback_cycles: int  # cycles where at least one configured node sent no FEEDBACK
    delayed_sample_cycles: int  # ... of which ran on the previous SYNC's set, completed late
    late_feedback: int  # FEEDBACK after the cycle's first CURRENT_CMD, or a duplicate
    daemon_faults: int  # cycles where the log shows the daemon zeroing the output and disabling
    compared_cycles: int  # enabled cycles with a recorded CURRENT_CMD for every node
    max_abs_current_diff_a: float  # over compared cycles; NaN if none
    malformed_frames: int
    other_frames: int  # STATUS/EMCY/ANNOUNCE, foreign identifiers, unconfigured nodes

    def lines(self) -> list[str]:
        diff = self.max_abs_current_diff_a
        diff_s = (
            "n/a"
            if math.isnan(diff)
            else f"{diff:.6f} A ({diff / CURRENT_SCALE_A:.2f} × the wire's 1e-4 A step)"
        )
        return [
            f"controller {self.controller}: {self.frames} frames, {self.cycles} cycles "
            f"({self.enabled_cycles} enabled, {self.enables} enables)",
            f"missing FEEDBACK in {self.missing_feedback_cycles} cycles "
            f"({self.delayed_sample_cycles} on the previous SYNC's), {self.late_feedback} late/duplicate",
            f"daemon faults seen: {self.daemon_faults}; malformed frames {self.malformed_frames}, "
            f"other frames {self.other_frames}",
            f"recorded vs replayed current: max |diff| {diff_s} over {self.compared_cycles} cycles",
        ]


@dataclass
class ReplayResult:
    """Per cycle (one row per SYNC); per-joint arrays are (cycles, joints)."""

    names: list[str]
    nodes: list[int]
    t_s: F64  # controller time (since the last ENABLE); NaN while disabled
    log_time_s: F64  # SYNC timestamp relative to the first frame of the log
    seq: NDArray[np.int64]
    enabled: NDArray[np.bool_]  # the controller stepped (or would have) this cycle
    complete: NDArray[np.bool_]  # FEEDBACK from every configured node
    q_rad: F64  # NaN in incomplete cycles
    tau_est_nm: F64  # NaN in incomplete cycles
    current_recorded_a: F64  # NaN where no CURRENT_CMD with the cycle's seq was logged
    current_replayed_a: F64  # what the replayed controller commands (0 while disabled)
    summary: ReplaySummary
    files: list[str] = field(default_factory=list)

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            path,
            t_s=self.t_s,
            log_time_s=self.log_time_s,
            seq=self.seq,
            enabled=self.enabled,
            complete=self.complete,
            q_rad=self.q_rad,
            tau_est_nm=self.tau_est_nm,
            current_recorded_a=self.current_recorded_a,
            current_replayed_a=self.current_replayed_a,
            names=np.array(self.names),
            nodes=np.array(self.nodes),
            summary_json=np.array(json.dumps(asdict(self.summary))),
        )


@dataclass(slots=True)
class _Cycle:
    seq: int
    time_s: float
    motor: list[int | None]
    link: list[int | None]
    recorded: list[float | None]
    commands_seen: bool = False  # a CURRENT_CMD of this cycle passed: the read window is over
    cmd_sets_before_disable: int = 0  # CURRENT_CMD frames for the first node before the first DISABLE
    readout: CycleReadout | None = (
        None  # made when its window closed (its first CURRENT_CMD, or the next SYNC)
    )
    disabled_by: NmtCommand | None = None
    nmts: list[Nmt] = field(default_factory=list)


class _Replayer:
    def __init__(self, cfg: MrmConfig, controller: str | Controller | None) -> None:
        self.cfg = cfg
        self.core = build_core(cfg, controller)
        self.controller = self.core.controller
        self.nodes = [m.node for m in cfg.modules]
        self.index = {node: i for i, node in enumerate(self.nodes)}
        self.n = len(self.nodes)
        self.unwrap_motor = [Unwrapper() for _ in self.nodes]
        self.unwrap_link = [Unwrapper() for _ in self.nodes]
        self.enabled = False
        self.pending_enable = False
        self.first_time_s: float | None = None
        # counters
        self.frames = 0
        self.enables = 0
        self.late_feedback = 0
        self.heard_now = [False] * self.n  # a late FEEDBACK per node, for this cycle's silence rule
        self.heard_next = [False] * self.n  # ... and for the next cycle's
        self.prev = PreviousSet(self.n)  # what late replies may complete, as JointBus keeps it
        self.daemon_faults = 0
        self.delayed = 0
        self.malformed = 0
        self.other = 0
        # per-cycle output rows
        self.rows_t: list[float] = []
        self.rows_time: list[float] = []
        self.rows_seq: list[int] = []
        self.rows_enabled: list[bool] = []
        self.rows_complete: list[bool] = []
        self.rows_q: list[F64] = []
        self.rows_tau: list[F64] = []
        self.rows_rec: list[list[float]] = []
        self.rows_rep: list[F64] = []

    # -- frames ----------------------------------------------------------------------------
    def feed(self, arbitration_id: int, data: bytes, time_s: float, cycle: _Cycle | None) -> _Cycle | None:
        """One frame; returns the cycle now being collected."""
        if self.first_time_s is None:
            self.first_time_s = time_s
        try:
            frame = decode_frame(arbitration_id, data)
        except ProtocolError:
            self.malformed += 1
            return cycle
        if isinstance(frame, Sync):
            if cycle is not None:
                self.finish(cycle)
            return self.start(frame.seq, time_s)
        if isinstance(frame, Nmt):
            if frame.target != 0 and frame.target not in self.index:
                self.other += 1
            elif cycle is None:
                self.apply_nmt(frame)
            else:
                if cycle.disabled_by is None and frame.command in (NmtCommand.DISABLE, NmtCommand.ESTOP):
                    cycle.disabled_by = frame.command
                cycle.nmts.append(frame)
            return cycle
        if isinstance(frame, Feedback) and frame.node in self.index:
            i = self.index[frame.node]
            if cycle is None or cycle.commands_seen or cycle.motor[i] is not None or frame.seq != cycle.seq:
                self.late_feedback += 1
                # the module is there: the daemon saw this frame in this cycle's collect, or (after
                # the commands) in the next cycle's (a drain before its SYNC, in logs before 74b58a4)
                (self.heard_next if cycle is None or cycle.commands_seen else self.heard_now)[i] = True
                if self.prev.wants(i, frame.seq):  # unwrapped now, as the daemon does
                    motor = self.unwrap_motor[i].update(frame.motor_count)
                    self.prev.fill(i, motor, self.unwrap_link[i].update(frame.link_count))
                return cycle
            cycle.motor[i] = self.unwrap_motor[i].update(frame.motor_count)
            cycle.link[i] = self.unwrap_link[i].update(frame.link_count)
            return cycle
        if isinstance(frame, CurrentCmd) and frame.node in self.index:
            if cycle is not None:
                if not cycle.commands_seen:  # the daemon's window closed before its commands
                    self.close_window(cycle)
                cycle.commands_seen = True
                i = self.index[frame.node]
                if frame.seq == cycle.seq and cycle.recorded[i] is None:
                    cycle.recorded[i] = frame.current_a
                if i == 0 and cycle.disabled_by is None:
                    cycle.cmd_sets_before_disable += 1
            return cycle
        self.other += 1
        return cycle

    def apply_nmt(self, nmt: Nmt) -> None:
        if nmt.command is NmtCommand.ENABLE:
            self.pending_enable = True
        elif nmt.command in (NmtCommand.DISABLE, NmtCommand.ESTOP):
            self.enabled = False
            self.pending_enable = False
        elif nmt.command is NmtCommand.CLEAR_FAULT:
            self.core.safety.reset()

    def start(self, seq: int, time_s: float) -> _Cycle:
        if self.pending_enable:
            self.pending_enable = False
            if not self.enabled:  # the daemon sends ENABLE only while disabled
                self.enabled = True
                self.enables += 1
                self.core.on_enable()
        none_i: list[int | None] = [None] * self.n
        none_f: list[float | None] = [None] * self.n
        return _Cycle(seq, time_s, list(none_i), list(none_i), none_f)

    def close_window(self, cycle: _Cycle) -> None:
        """Its readout, as JointBus.collect makes it when the window closes: the FEEDBACK of its
        SYNC, the nodes not heard at all, and a delayed sample if late replies completed the
        previous SYNC's set."""
        missing = tuple(node for node, c in zip(self.nodes, cycle.motor, strict=True) if c is None)
        silent = tuple(
            node
            for node, c, heard in zip(self.nodes, cycle.motor, self.heard_now, strict=True)
            if c is None and not heard
        )
        cycle.readout = CycleReadout(cycle.seq, cycle.time_s, cycle.motor, cycle.link, missing, [], silent)
        if self.prev.close(cycle.readout):
            self.delayed += 1

    # -- one cycle: the loop's own step (service.cycle) --------------------------------------
    def finish(self, cycle: _Cycle) -> None:
        if cycle.readout is None:  # no command (disabled): the window closed by the next SYNC at the latest
            self.close_window(cycle)
        readout = cycle.readout
        assert readout is not None
        missing = readout.missing_nodes
        self.heard_now, self.heard_next = self.heard_next, [False] * self.n
        # The daemon zeroed its output and disabled inside this cycle (fault()): exactly one
        # CURRENT_CMD set (the zeros) and then DISABLE. A requested disable/shutdown sends the
        # cycle's real set first, then zeros, then DISABLE. The log cannot say why (a module's
        # report, say), only that it happened: the step then runs no law, as in the loop.
        daemon_fault = (
            self.enabled and cycle.disabled_by is NmtCommand.DISABLE and cycle.cmd_sets_before_disable == 1
        )
        enabled = self.enabled
        plan = self.core.plan(cycle.seq, enabled)
        logged = [Violation(0, Cause.MODULE_FAULT, "the daemon faulted here (log)")] if daemon_fault else []
        result = self.core.step(readout, plan, enabled, logged)
        if enabled and result.violations:
            self.enabled = False
            self.daemon_faults += int(daemon_fault)
        _, current = self.core.commit(result, plan, self.enabled)
        for nmt in cycle.nmts:
            self.apply_nmt(nmt)

        est = result.est if readout.has_sample else None
        nan = np.full(self.n, math.nan)
        self.rows_t.append(plan.t_s if enabled else math.nan)
        self.rows_time.append(cycle.time_s - (self.first_time_s or 0.0))
        self.rows_seq.append(cycle.seq)
        self.rows_enabled.append(enabled)
        self.rows_complete.append(not missing)
        self.rows_q.append(est.q_rad if est is not None else nan)
        self.rows_tau.append(est.tau_fc_nm if est is not None else nan)
        self.rows_rec.append([math.nan if c is None else c for c in cycle.recorded])
        self.rows_rep.append(np.array(current, dtype=float))

    def result(self, files: list[str]) -> ReplayResult:
        n = self.n
        enabled = np.array(self.rows_enabled, dtype=bool)
        rec = np.array(self.rows_rec, dtype=float).reshape(-1, n)
        rep = np.array(self.rows_rep, dtype=float).reshape(-1, n)
        compared = enabled & np.all(np.isfinite(rec), axis=1)
        diff = float(np.max(np.abs(rec[compared] - rep[compared]))) if compared.any() else math.nan
        complete = np.array(self.rows_complete, dtype=bool)
        summary = ReplaySummary(
            controller=self.controller.name,
            frames=self.frames,
            cycles=len(self.rows_seq),
            enabled_cycles=int(enabled.sum()),
            enables=self.enables,
            missing_feedback_cycles=int((~complete).sum()),
            delayed_sample_cycles=self.delayed,
            late_feedback=self.late_feedback,
            daemon_faults=self.daemon_faults,
            compared_cycles=int(compared.sum()),
            max_abs_current_diff_a=diff,
            malformed_frames=self.malformed,
            other_frames=self.other,
        )
        return ReplayResult(
            names=[m.name for m in self.cfg.modules],
            nodes=list(self.nodes),
            t_s=np.array(self.rows_t, dtype=float),
            log_time_s=np.array(self.rows_time, dtype=float),
            seq=np.array(self.rows_seq, dtype=np.int64),
            enabled=enabled,
            complete=complete,
            q_rad=np.array(self.rows_q, dtype=float).reshape(-1, n),
            tau_est_nm=np.array(self.rows_tau, dtype=float).reshape(-1, n),
            current_recorded_a=rec,
            current_replayed_a=rep,
            summary=summary,
            files=files,
        )


def replay(
    log_path: LogPaths,
    cfg: MrmConfig,
    controller: str | Controller | None = None,
) -> ReplayResult:
    """Replay a traffic log (one file, or a rotated set oldest first) offline.

    `cfg` must describe the recorded robot (modules, rate, estimator, trajectory, limits);
    `controller` is a law name (parameters from `cfg`), a ready Controller, or None for
    `cfg.controller.name`. Time comes from the SYNC sequences (the host's period index), so a
    real-time log and a lockstep log replay alike. Nothing touches a bus.
    """
    paths = [log_path] if isinstance(log_path, str | Path) else list(log_path)
    r = _Replayer(cfg, controller)
    cycle: _Cycle | None = None
    for msg in read_frames(paths):
        r.frames += 1
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            r.other += 1
            continue
        cycle = r.feed(msg.arbitration_id, bytes(msg.data), msg.timestamp, cycle)
    if cycle is not None:
        r.finish(cycle)
    return r.result([str(p) for p in paths])

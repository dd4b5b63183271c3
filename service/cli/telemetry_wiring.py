"""Zenoh telemetry + command API for a running loop (imported only when telemetry is on)."""

from __future__ import annotations

import threading
from typing import Any

from service.config import MrmConfig
from service.daemon import make_configured_controller
from service.loop import ControlLoop
from service.remote import RemoteCommands
from service.telemetry.commands import CommandServer, TrajectoryLimits
from service.telemetry.publisher import ZenohTelemetry


class _Status:
    """Thread-safe snapshot for the `status` queryable (called on a Zenoh thread)."""

    def __init__(self) -> None:
        self.loop: ControlLoop | None = None
        self._lock = threading.Lock()

    def __call__(self) -> dict[str, Any]:
        loop = self.loop
        if loop is None:
            return {"state": "starting"}
        with self._lock:
            return {
                "state": loop.state.value,
                "controller": loop.controller.name,
                "cycles": loop.cycle,
                "stats": {**loop.stats.summary(loop.period_s), "fault": loop.fault_cause},
            }


class Telemetry:
    """The daemon's Zenoh side: publisher (the loop's sink), status and commands."""

    def __init__(self, cfg: MrmConfig) -> None:
        self.cfg = cfg
        self.status = _Status()
        self.sink = ZenohTelemetry(
            cfg.path(cfg.telemetry.zenoh_config),
            robot=cfg.robot,
            joint_names=[m.name for m in cfg.modules],
            status_provider=self.status,
            batch_samples=cfg.telemetry.batch_samples,
            batch_period_s=cfg.telemetry.batch_period_s,
            queue_samples=cfg.telemetry.queue_samples,
        )
        self.server: CommandServer | None = None

    def attach(self, loop: ControlLoop) -> None:
        """Serve status and the cmd/* verbs for `loop`; commands are applied in its cycle."""
        cfg = self.cfg
        self.status.loop = loop
        limits = TrajectoryLimits(
            n_joints=len(cfg.modules),
            max_amplitude_deg=cfg.telemetry.max_amplitude_deg,
            max_omega_rad_s=cfg.telemetry.max_omega_rad_s,
            q_min_deg=[m.q_min_deg for m in cfg.modules],
            q_max_deg=[m.q_max_deg for m in cfg.modules],
        )
        self.server = CommandServer(
            self.sink.session, robot=cfg.robot, limits=limits, controllers=("rbf_robust", "robust", "pd")
        )
        loop.commands = RemoteCommands(self.server.inbox, lambda name: make_configured_controller(cfg, name))

    def close(self) -> None:
        if self.server is not None:
            self.server.close()
        self.sink.close()

"""Telemetry + command API for a running loop: the publisher process and its link.

The loop's process never imports zenoh: `TelemetryLink` spawns `service.telemetry.worker`,
which owns the session, publishes, answers `status` and forwards validated commands.
"""

from __future__ import annotations

from collections.abc import Callable

from service.config import MrmConfig
from service.controllers import NAMES, signal_labels
from service.daemon import make_configured_controller, signal_shapes
from service.loop import ControlLoop
from service.remote import RemoteCommands
from service.rtsched import chain_cpus
from service.telemetry.link import TelemetryLink, WorkerSpec


def worker_spec(cfg: MrmConfig) -> WorkerSpec:
    tel = cfg.telemetry
    return WorkerSpec(
        robot=cfg.robot,
        joint_names=[m.name for m in cfg.modules],
        nodes=[m.node for m in cfg.modules],
        signals=signal_shapes(cfg),
        signal_labels=signal_labels(),
        zenoh_config=str(cfg.path(tel.zenoh_config).resolve()),
        batch_samples=tel.batch_samples,
        batch_period_s=tel.batch_period_s,
        queue_samples=tel.queue_samples,
        max_amplitude_deg=tel.max_amplitude_deg,
        max_omega_rad_s=tel.max_omega_rad_s,
        q_min_deg=[m.q_min_deg for m in cfg.modules],
        q_max_deg=[m.q_max_deg for m in cfg.modules],
        controllers=list(NAMES),
        period_s=cfg.loop.period_s,
        avoid_cpus=sorted(cpus) if (cpus := chain_cpus(cfg.realtime.chain_cpu)) else None,
    )


class Telemetry:
    """The daemon's Zenoh side, in its own process: `sink` for the loop, `attach` for commands."""

    def __init__(self, cfg: MrmConfig, *, lockstep: bool = False) -> None:
        self.cfg = cfg
        self.sink = TelemetryLink(worker_spec(cfg), lockstep=lockstep).start()

    def commands(self) -> Callable[[ControlLoop], None]:
        """The cmd/* verbs for the loop (`build_loop(commands=…)`), applied at its cycle boundaries."""
        return RemoteCommands(self.sink, lambda name: make_configured_controller(self.cfg, name))

    def close(self) -> None:
        self.sink.close()

"""Build the control loop from a validated config and run it until told to stop.

Used by `mrm-hil run` (any bus) and, with a pumped in-process bus, by `sim` and
`experiment`. Start-up order: open bus → discover (IDENTIFY → ANNOUNCE) → check
identities → loop disabled; enabling needs an explicit request.
"""

from __future__ import annotations

import math
import signal
import threading
from collections.abc import Callable
from dataclasses import dataclass
from types import FrameType

import can
import numpy as np

from drivers.joint_bus import JointBus
from service.clock import Clock, LockstepClock, RealtimeClock
from service.config import MrmConfig
from service.controllers import NAMES, make_controller
from service.controllers.base import Controller, PlantModel
from service.cycle import CycleCore
from service.estimator import Estimator
from service.loop import ControlLoop, LoopEvent, LoopSettings
from service.safety import JointLimits, Safety
from service.sample import TelemetrySink
from service.trajectory import SineTrajectory


def plant_model(cfg: MrmConfig) -> PlantModel:
    return PlantModel(
        gear_ratio=np.array([m.gear_ratio for m in cfg.modules]),
        rotor_inertia_kgm2=np.array([m.rotor_inertia_kgm2 for m in cfg.modules]),
    )


def make_configured_controller(
    cfg: MrmConfig, name: str | None = None, *, compiled: bool = False
) -> Controller:
    """The law `name` (default: the configured one) with its configured parameters; `compiled`:
    its compiled step where it has one (the simulations')."""
    name = name or cfg.controller.name
    params = cfg.controller.params(name)
    return make_controller(name, params, plant_model(cfg), compiled=compiled)


def signal_shapes(cfg: MrmConfig) -> dict[str, list[int]]:
    """name → shape of every signal any registered law reports with this config.

    WHY every law: the law can change while the loop runs (cmd/controller), and the telemetry
    ring's rows are laid out once. Shapes come from the laws as configured (a network's node
    count is a parameter); ValueError when two laws report one name with different shapes.
    """
    shapes: dict[str, list[int]] = {}
    owner: dict[str, str] = {}
    for name in NAMES:
        for key, values in make_configured_controller(cfg, name).internals.signals.items():
            shape = list(np.shape(values))
            if shapes.setdefault(key, shape) != shape:
                raise ValueError(
                    f"signal {key!r}: law {name!r} reports shape {shape}, "
                    f"law {owner[key]!r} {shapes[key]}: one name, one shape"
                )
            owner.setdefault(key, name)
    return shapes


def joint_limits(cfg: MrmConfig) -> list[JointLimits]:
    return [
        JointLimits(
            m.name,
            m.node,
            m.current_limit_a,
            math.radians(m.q_min_deg),
            math.radians(m.q_max_deg),
            m.dq_max_rad_s,
            motor_rad_per_count=2 * math.pi / m.motor_counts_per_rev / m.gear_ratio,
            link_rad_per_count=2 * math.pi / (1 << m.link_bits),
            # four times what the velocity limit allows, plus two motor counts
            max_jump_rad_s=4 * m.dq_max_rad_s,
            jump_slack_rad=4 * math.pi / m.motor_counts_per_rev / m.gear_ratio,
            max_torsion_rad=m.max_torsion_mrad * 1e-3,
        )
        for m in cfg.modules
    ]


def build_core(cfg: MrmConfig, controller: str | Controller | None = None) -> CycleCore:
    """The cycle step for `cfg`: what `run` and `replay` both compute each cycle."""
    law = (
        make_configured_controller(cfg, controller)
        if controller is None or isinstance(controller, str)
        else controller
    )
    estimator = Estimator(
        cfg.estimator,
        plant_model(cfg),
        [m.motor_counts_per_rev for m in cfg.modules],
        [m.link_bits for m in cfg.modules],
    )
    loop = cfg.loop
    return CycleCore(
        law,
        estimator,
        SineTrajectory.from_params(cfg.trajectory),
        Safety(
            joint_limits(cfg),
            loop.missing_cycles_limit,
            loop.period_s,
            loop.late_cycles_limit,
            loop.delayed_cycles_limit,
        ),
        torque_constant_nm_per_a=[m.torque_constant_nm_per_a for m in cfg.modules],
        period_s=loop.period_s,
        approach_threshold_rad=math.radians(loop.approach_threshold_deg),
        approach_speed_rad_s=loop.approach_speed_rad_s,
    )


def loop_settings(cfg: MrmConfig, *, realtime: bool) -> LoopSettings:
    """`[loop]` as the supervisor's settings; GC/GIL control and the warm-up only in real time."""
    loop = cfg.loop
    return LoopSettings(
        send_error_limit=loop.send_error_limit,
        feedback_deadline_fraction=loop.feedback_deadline_fraction,
        enable_confirm_cycles=max(1, math.ceil(loop.enable_confirm_s / loop.period_s)),
        enable_warmup_cycles=round(loop.enable_warmup_s / loop.period_s) if realtime else 0,
        bus_guard=loop.bus_guard,
        gc_control=realtime,
        gil_switch_interval_s=loop.gil_switch_interval_s if realtime else None,
        defer_when_behind=loop.defer_when_behind and realtime,
    )


def build_loop(
    cfg: MrmConfig,
    bus: can.BusABC,
    *,
    pump: Callable[[], object] | None = None,
    clock: Clock | None = None,
    sink: TelemetrySink | None = None,
    controller: str | Controller | None = None,
    on_event: Callable[[LoopEvent], None] | None = None,
    reopen_bus: Callable[[], can.BusABC] | None = None,
    commands: Callable[[ControlLoop], None] | None = None,
) -> ControlLoop:
    period = cfg.loop.period_s
    if clock is None:
        clock = (
            LockstepClock(period) if cfg.loop.clock == "lockstep" else RealtimeClock(period, cfg.loop.spin_s)
        )
    return ControlLoop(
        JointBus(bus, [m.spec() for m in cfg.modules], pump=pump),
        build_core(cfg, controller),
        clock,
        loop_settings(cfg, realtime=isinstance(clock, RealtimeClock)),
        sink=sink,
        on_event=on_event,
        reopen_bus=reopen_bus,
        commands=commands,
    )


def check_modules(loop: ControlLoop, timeout_s: float = 1.0) -> None:
    """Discovery and identity check; raises LookupError / IdentityMismatch naming node and field."""
    announces = loop.bus.discover(timeout_s)
    loop.announces.update(announces)
    loop.bus.check_identities(announces)
    # A restarted daemon starts from what the modules say: latched FAULTs make the robot FAULT
    # (enable refused until cleared); a module already ENABLED has another master.
    loop.adopt_module_reports([*announces.values(), *loop.bus.pending_events])


@dataclass
class StopOnSignal:
    """SIGINT/SIGTERM → loop.stop(); the caller then runs loop.shutdown() (zero + DISABLE)."""

    loop: ControlLoop
    signals: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)

    def __enter__(self) -> StopOnSignal:
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._handle) for s in self.signals}
        else:
            self._old = {}
        return self

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.loop.stop()

    def __exit__(self, *exc: object) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)

"""Emulator and daemon in one process, on an in-process bus: what `sim`, `experiment`, sweeps
and most tests run.

Lockstep (default): the daemon's JointBus pumps the emulator after every send, so each SYNC
advances the arm exactly one period and a run is bit-reproducible, with every frame still
encoded, carried by a python-can bus and decoded. Real time: the emulator follows the wall
clock in a thread and the daemon runs its real-time clock.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import threading
from typing import Any

from drivers.bus import BusConfig, open_bus
from drivers.protocol import TimeSource
from drivers.tomlconf import ConfigError
from service.clock import Clock, LockstepClock, RealtimeClock
from service.config import MrmConfig
from service.daemon import build_loop, check_modules, make_configured_controller
from service.loop import ControlLoop
from service.sample import TelemetrySink
from virtual_bus.arm import Arm, load_truth
from virtual_bus.emulator import EmulatedModule, Emulator
from virtual_bus.faults import Fault, parse_fault

_channels = itertools.count()


def make_emulator(
    cfg: MrmConfig, bus: Any, *, time_source: TimeSource | None = None, record_frames: bool = False
) -> Emulator:
    faults = configured_faults(cfg)  # before pybullet starts: a bad entry starts nothing
    truth = load_truth(cfg.path(cfg.emulator.truth))
    arm = Arm(truth, seed=cfg.emulator.seed, urdf_path=None)
    arm.advance(
        [0.0] * arm.n_joints, cfg.emulator.settle_s
    )  # the powered-off arm takes its load on the brakes
    nodes = cfg.emulator.nodes or [m.node for m in cfg.modules]
    modules = [
        EmulatedModule(m.node, i, m.identity(), m.current_limit_a)
        for i, m in enumerate(cfg.modules)
        if m.node in nodes
    ]
    emulator = Emulator(
        bus,
        arm,
        modules,
        period_s=cfg.loop.period_s,
        time_source=time_source or cfg.emulator.time_source,
        watchdog_s=cfg.emulator.watchdog_ms / 1e3,
        status_every=cfg.loop.status_every,
        record_frames=record_frames,
    )
    for fault in faults:
        emulator.faults.add(fault)
    return emulator


def configured_faults(cfg: MrmConfig) -> list[Fault]:
    """`emulator.faults` (and `--fault`) parsed; a bad entry is a ConfigError naming it (exit 2).

    Their `at` counts from the emulator's boot; the arm's clock has already run `settle_s` then.
    """
    out = []
    emulated = set(cfg.emulator.nodes or [m.node for m in cfg.modules])
    for i, text in enumerate(cfg.emulator.faults):
        try:
            fault = parse_fault(text)
        except ValueError as exc:
            raise ConfigError(f"emulator.faults[{i}]: {exc}") from None
        if fault.node not in emulated:
            raise ConfigError(
                f"emulator.faults[{i}]: node {fault.node} is not emulated here ({sorted(emulated)})"
            )
        out.append(dataclasses.replace(fault, at_s=fault.at_s + cfg.emulator.settle_s))
    return out


class Sim:
    """One robot, emulated, with its daemon; close() releases buses and pybullet."""

    def __init__(
        self,
        cfg: MrmConfig,
        *,
        controller: str | None = None,
        sink: TelemetrySink | None = None,
        realtime: bool = False,
        record_frames: bool = False,
    ) -> None:
        channel = f"mrm-sim-{os.getpid()}-{next(_channels)}"
        self.cfg = cfg
        self.channel = channel  # the in-process bus: tests may open a third endpoint on it
        self.realtime = realtime
        # lockstep: the in-process bus (no copies, no polling); real time: python-can's thread-safe virtual
        interface = "virtual" if realtime else "mrm_inproc"
        self.interface = interface  # tests may open a third endpoint: can.Bus(interface=sim.interface, ...)
        self._emu_bus = open_bus(BusConfig(interface, channel))
        self._host_bus = open_bus(BusConfig(interface, channel))
        self.emulator = make_emulator(
            cfg,
            self._emu_bus,
            time_source=TimeSource.WALL if realtime else TimeSource.SYNC,
            record_frames=record_frames,
        )
        clock: Clock = (
            RealtimeClock(cfg.loop.period_s, cfg.loop.spin_s)
            if realtime
            else LockstepClock(cfg.loop.period_s)
        )
        self.loop: ControlLoop = build_loop(
            cfg,
            self._host_bus,
            pump=None if realtime else self.emulator.poll,
            clock=clock,
            sink=sink,
            # the law's compiled step where it has one: bit for bit its Python step, a lockstep cycle faster
            controller=make_configured_controller(cfg, controller, compiled=True),
        )
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.emulator.boot()
        if realtime:
            self._thread = threading.Thread(target=self.emulator.run, args=(self._stop,), daemon=True)
            self._thread.start()
        check_modules(self.loop, timeout_s=1.0)

    def run(self, duration_s: float, *, enable: bool = True) -> None:
        if enable:
            self.loop.request_enable()
        # one cycle to enable, then duration_s of enabled cycles
        self.loop.run(duration_s + self.cfg.loop.period_s)

    def close(self) -> None:
        self.loop.shutdown()
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.emulator.arm.close()
        self._host_bus.shutdown()
        self._emu_bus.shutdown()

    def __enter__(self) -> Sim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

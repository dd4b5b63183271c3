"""The daemon's typed configuration, validated once at start-up.

Numbers live in config/*.toml, never in code; these models only say what is
allowed. `load_config` applies defaults < file (with `extends`) < --set overrides.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    ValidationError,
    field_validator,
    model_validator,
)

from drivers.bus import BusConfig
from drivers.busload import cycle_time_s
from drivers.identity import ModuleIdentity
from drivers.joint_bus import ModuleSpec
from drivers.protocol import CURRENT_SCALE_A, MAX_NODE_ID, STATUS_EVERY_SYNCS, TimeSource
from drivers.socketcand import DEFAULT_PORT
from drivers.tomlconf import ConfigError, apply_overrides, extends_root, format_validation_error, load_toml
from service.controllers import NAMES, PARAMS
from service.controllers.params import (
    EstimatorParams,
    TrajectoryParams,
)

MAX_WIRE_CURRENT_A = 32767 * CURRENT_SCALE_A


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=False)


class BusSection(Strict):
    interface: str = Field(
        "mrm_socketcand",
        description="python-can interface: mrm_socketcand | socketcand | virtual | socketcan | …",
    )
    channel: str = "vcan0"
    host: str = "127.0.0.1"
    port: int = Field(DEFAULT_PORT, ge=1, le=65535)
    bitrate_bps: int = Field(1_000_000, ge=10_000, le=1_000_000, description="classical CAN, bit/s")
    options: dict[str, Any] = Field(default_factory=dict)

    def to_bus_config(self) -> BusConfig:
        return BusConfig(
            self.interface, self.channel, self.host, self.port, self.bitrate_bps, dict(self.options)
        )


class ModuleSection(Strict):
    name: str
    node: int = Field(ge=1, le=MAX_NODE_ID)
    gear_ratio: float = Field(101.0, gt=1.0, le=655.35)
    motor_counts_per_rev: int = Field(2000, ge=4, le=65535)
    link_bits: int = Field(17, ge=8, le=30)
    torque_constant_nm_per_a: float = Field(0.321, gt=0.0, le=6.5535)
    rotor_inertia_kgm2: float = Field(1.08e-5, gt=0.0, le=1.0, description="controller's nominal I_m")
    current_limit_a: float = Field(1.5, gt=0.0, le=MAX_WIRE_CURRENT_A)
    q_min_deg: float = Field(-90.0, ge=-360.0, le=360.0)
    q_max_deg: float = Field(90.0, ge=-360.0, le=360.0)
    dq_max_rad_s: float = Field(3.0, gt=0.0, le=100.0)
    max_torsion_mrad: float = Field(
        3.0, gt=0.0, le=100.0, description="larger |q_link − θ_m/γ| = encoder fault"
    )

    @model_validator(mode="after")
    def _limits_ordered(self) -> ModuleSection:
        if self.q_min_deg >= self.q_max_deg:
            raise ValueError(f"q_min_deg ({self.q_min_deg}) must be below q_max_deg ({self.q_max_deg})")
        return self

    def identity(self) -> ModuleIdentity:
        return ModuleIdentity(
            self.gear_ratio, self.motor_counts_per_rev, self.link_bits, self.torque_constant_nm_per_a
        )

    def spec(self) -> ModuleSpec:
        return ModuleSpec(self.node, self.name, self.identity())


class LoopSection(Strict):
    rate_hz: float = Field(1000.0, gt=0.0, le=10_000.0)
    clock: Literal["realtime", "lockstep"] = "realtime"
    spin_s: float = Field(
        2e-4, ge=0.0, le=0.01, description="busy-wait the end of each period (normal scheduler only)"
    )
    feedback_deadline_fraction: float = Field(
        0.75,
        gt=0.0,
        lt=1.0,
        description="FEEDBACK is awaited until this fraction of the period; the rest is for compute",
    )
    missing_cycles_limit: int = Field(
        3, ge=1, le=100, description="consecutive cycles without any FEEDBACK from a node → fault"
    )
    late_cycles_limit: int = Field(
        10,
        ge=1,
        le=100,
        description="consecutive cycles whose FEEDBACK came only after the window (held currents) → fault; "
        "10 = half the modules' 20 ms watchdog; a period deferred after such a cycle counts too",
    )
    delayed_cycles_limit: int = Field(
        50,
        ge=1,
        le=1000,
        description="consecutive cycles run on the previous SYNC's FEEDBACK → fault",
    )
    defer_when_behind: StrictBool = Field(
        True,
        description="real time: after a cycle with nothing to control from (no fresh FEEDBACK set, no "
        "delayed one), the next SYNC waits a period, so a chain that fell behind catches up",
    )
    send_error_limit: int = Field(10, ge=1, le=10_000, description="consecutive send errors → fault")
    status_every: int = Field(
        STATUS_EVERY_SYNCS,
        ge=1,
        le=1000,
        description="modules send STATUS every N SYNCs: the emulated ones do, the bus load assumes it",
    )
    approach_threshold_deg: float = Field(
        0.5, ge=0.0, le=180.0, description="blend into the trajectory on enable when farther away"
    )
    approach_speed_rad_s: float = Field(0.5, gt=0.0, le=10.0, description="peak speed the blend adds")
    gil_switch_interval_s: float = Field(
        2e-4, gt=0.0, le=0.1, description="Python's GIL switch interval while the real-time loop runs"
    )
    enable_confirm_s: float = Field(
        0.05,
        gt=0.0,
        le=1.0,
        description="every module must report ENABLED this soon after ENABLE, else module_not_enabled",
    )
    enable_warmup_s: float = Field(
        0.5,
        ge=0.0,
        le=10.0,
        description="real time only: cycles run disabled this long before an enable takes effect "
        "(the first cycles of every process of the chain are slow: cold caches, first calls)",
    )
    bus_guard: Literal["stop", "warn"] = Field(
        "stop",
        description="another master's frames (NMT/SYNC/CURRENT_CMD) or a module ENABLED while the robot "
        "is not: stop = ESTOP on the wire and FAULT; warn = an event only (benches sharing a bus on purpose)",
    )

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


class RealtimeSection(Strict):
    """SCHED_FIFO priorities of the 1 kHz chain, taken by default where the OS allows it."""

    daemon_priority: int = Field(80, ge=0, le=99, description="`mrm-hil run`'s loop thread; 0 = normal")
    bus_priority: int = Field(75, ge=0, le=99, description="`mrm-hil bus`")
    emulator_priority: int = Field(70, ge=0, le=99, description="`mrm-hil emulate`")
    lock_memory: StrictBool = Field(True, description="mlockall: no page faults in the loop")
    chain_cpu: int | Literal["auto", "host", "off"] = Field(
        "host",
        description=(
            "under SCHED_FIFO, where the chain's processes run. 'host' = the host's side (run, bus) "
            "on the last CPU when there are two or more, emulate free, so each side keeps its caches "
            "warm; 'auto' = every real-time process of the chain (bus, emulate, run) on the last "
            "CPU, so a stall of that CPU freezes the whole chain at once instead of silencing the "
            "modules while the daemon runs, and the daemon's telemetry publisher keeps off it; a "
            "number = that CPU, as 'auto'; 'off' = wherever the kernel puts them (docs/realtime.md)"
        ),
    )

    emulator_understudy: StrictBool = Field(
        True,
        description=(
            "under SCHED_FIFO with chain_cpu 'host': a second thread of `mrm-hil emulate` on the "
            "host's CPU serves the modules while the vCPU of the thread that usually does is held "
            "by the hypervisor (virtual_bus/wall_serve.py)"
        ),
    )

    keep_cpus_awake: Literal["auto", "on", "off"] = Field(
        "auto",
        description=(
            "while the daemon runs: 'auto' = under SCHED_FIFO, a PM QoS request of 0 µs and, "
            "where there is no cpuidle driver to honour it (a VM halts idle vCPUs), one "
            "idle-class process spinning per CPU the chain may run on (with chain_cpu 'auto' or a "
            "number, that CPU only), so no hop of the chain waits for a CPU to wake "
            "(service/keep_awake.py); 'on' = both, always; 'off' = neither"
        ),
    )

    @field_validator("chain_cpu")
    @classmethod
    def _cpu_exists(cls, v: int | str) -> int | str:
        if isinstance(v, int) and v not in os.sched_getaffinity(0):
            allowed = ",".join(map(str, sorted(os.sched_getaffinity(0))))
            raise ValueError(f"CPU {v} is not one this process may run on ({allowed})")
        return v


class ControllerSection(Strict):
    """The law that runs (`name`) and one `[controller.<law>]` table per registered law.

    The tables are not fields written here: they come from the registry (service.controllers),
    each validated by its law's parameter model, so a law registered later has its table too.
    A table for no registered law is an error, as any unknown key is.
    """

    model_config = ConfigDict(extra="allow", frozen=True, allow_inf_nan=False, strict=False)

    name: str = NAMES[0]

    @model_validator(mode="before")
    @classmethod
    def _tables(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        errors: list[Any] = [
            {"type": "extra_forbidden", "loc": (k,), "input": data[k]}
            for k in data
            if k != "name" and k not in PARAMS
        ]
        tables: dict[str, BaseModel] = {}
        for law, params in PARAMS.items():
            try:
                tables[law] = params.model_validate(data.get(law, {}))
            except ValidationError as exc:  # reported under the table's own path
                errors += [
                    {"type": e["type"], "loc": (law, *e["loc"]), "input": e["input"], "ctx": e.get("ctx", {})}
                    for e in exc.errors()
                ]
        if errors:
            raise ValidationError.from_exception_data(cls.__name__, errors)
        return {**data, **tables}

    @field_validator("name")
    @classmethod
    def _registered_name(cls, name: str) -> str:
        if name not in NAMES:
            raise ValueError(f"choose one of {', '.join(NAMES)}")
        return name

    def params(self, law: str) -> BaseModel:
        """The `[controller.<law>]` table of a registered law."""
        extra = self.__pydantic_extra__ or {}
        if law not in extra:
            raise KeyError(f"no registered law {law!r}; registered: {', '.join(NAMES)}")
        table: BaseModel = extra[law]
        return table

    if TYPE_CHECKING:  # `cfg.controller.rbf_robust`: a registered law's table

        def __getattr__(self, law: str) -> Any: ...


class TelemetrySection(Strict):
    enabled: StrictBool = False
    zenoh_config: str = "zenoh/peer-loopback.json5"
    batch_samples: int = Field(50, ge=1, le=10_000)
    batch_period_s: float = Field(0.05, gt=0.0, le=5.0)
    queue_samples: int = Field(20_000, ge=10, le=10_000_000)
    max_amplitude_deg: float = Field(
        45.0, ge=0.0, le=180.0, description="largest remote trajectory amplitude"
    )
    max_omega_rad_s: float = Field(2.0, gt=0.0, le=100.0, description="fastest remote trajectory frequency")


class EmulatorSection(Strict):
    truth: str = "mrm2-emulator.toml"
    time_source: TimeSource = TimeSource.SYNC
    seed: int = Field(1, ge=0, le=2**32 - 1)
    nodes: list[int] | None = Field(
        None, min_length=1, description="emulate only these node IDs (default: all modules; [] is an error)"
    )
    watchdog_ms: float = Field(20.0, gt=0.0, le=10_000.0)
    settle_s: float = Field(1.0, ge=0.0, le=60.0, description="arm rests on its brakes this long before boot")
    faults: list[str] = Field(
        default_factory=list,
        description="injected faults (the emulator parses them), e.g. unplug:node=2,at=1.0,duration=0.5",
    )


class MrmConfig(Strict):
    robot: str = Field("mrm2", pattern=r"^[A-Za-z0-9_-]+$")
    bus: BusSection = Field(default_factory=BusSection)  # type: ignore[arg-type]
    modules: list[ModuleSection] = Field(min_length=1)
    loop: LoopSection = Field(default_factory=LoopSection)  # type: ignore[arg-type]
    realtime: RealtimeSection = Field(default_factory=RealtimeSection)  # type: ignore[arg-type]
    trajectory: TrajectoryParams = Field(default_factory=TrajectoryParams)
    estimator: EstimatorParams = Field(default_factory=EstimatorParams)
    controller: ControllerSection = Field(default_factory=ControllerSection)
    telemetry: TelemetrySection = Field(default_factory=TelemetrySection)  # type: ignore[arg-type]
    emulator: EmulatorSection = Field(default_factory=EmulatorSection)  # type: ignore[arg-type]
    base_dir: str = Field(
        ".",
        description="set by the loader: the root config's directory, where unset relative paths live",
    )

    @model_validator(mode="after")
    def _consistent(self) -> MrmConfig:
        nodes = [m.node for m in self.modules]
        if len(set(nodes)) != len(nodes):
            raise ValueError(f"modules: node IDs must be unique (got {nodes})")
        names = [m.name for m in self.modules]
        if len(set(names)) != len(names):
            raise ValueError(f"modules: names must be unique (got {names})")
        if self.emulator.nodes is not None and not set(self.emulator.nodes) <= set(nodes):
            raise ValueError(f"emulator.nodes {self.emulator.nodes} must be among the module nodes {nodes}")
        n_traj = len(self.trajectory.amplitude_deg)
        if n_traj != len(self.modules):
            raise ValueError(f"trajectory has {n_traj} joints but there are {len(self.modules)} modules")
        return self

    def path(self, relative: str) -> Path:
        p = Path(relative)
        return p if p.is_absolute() else Path(self.base_dir) / p

    def bus_utilisation(self) -> float:
        """Worst-case share of the bus one control cycle needs at the configured rate."""
        cycle = cycle_time_s(len(self.modules), self.bus.bitrate_bps, status_every=self.loop.status_every)
        return cycle * self.loop.rate_hz


# Keys that name files: relative to the file that sets them (an overlay's, or the config it
# extends); defaults relative to the root config's directory (base_dir).
PATH_KEYS: Final = ("telemetry.zenoh_config", "emulator.truth")

# Keys renamed to the one unit-suffix style (a quotient is `_per_`: `k_f0_nm_per_rad`, N·m/rad),
# so an older config gets the new name in its error instead of "unknown key".
RENAMED_KEYS: Final = {
    "b_f_nms_rad": "b_f_nms_per_rad",
    "f_tau_s2_rad2": "f_tau_s2_per_rad2",
    "f_tau_min_s2_rad2": "f_tau_min_s2_per_rad2",
    "eta_nm_rad": "eta_nm_per_rad",
    "k_f0_nm_rad": "k_f0_nm_per_rad",
    "k_w0_nm_rad": "k_w0_nm_per_rad",
    "c_f_1_nm": "c_f_per_nm",
    "c_w_1_nm": "c_w_per_nm",
    "sigma_1_s": "sigma_per_s",
}


def load_config(path: Path, overrides: Iterable[str] = ()) -> MrmConfig:
    """Load, layer and validate; raise ConfigError with one readable message."""
    data = load_toml(path, path_keys=PATH_KEYS)
    data = apply_overrides(data, overrides)
    data.setdefault("base_dir", str(extends_root(path).parent))  # paths are the root config's
    try:
        cfg = MrmConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, str(path), RENAMED_KEYS)) from None
    check_bus_capacity(cfg)
    return cfg


def check_bus_capacity(cfg: MrmConfig) -> float:
    """Refuse a loop rate the bus cannot carry (>100 %); the caller warns above 70 %."""
    load = cfg.bus_utilisation()
    if not math.isfinite(load) or load > 1.0:
        raise ConfigError(
            f"loop.rate_hz = {cfg.loop.rate_hz:g} needs {load:.0%} of a "
            f"{cfg.bus.bitrate_bps / 1e6:g} Mbit/s bus "
            f"for {len(cfg.modules)} modules (allowed: ≤ 100 %); lower loop.rate_hz or the number of modules"
        )
    return load

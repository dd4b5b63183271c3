"""Controller registry: one spec per law, the single source of its name, parameters and factory.

Everything that lists the laws derives from the registry: the CLI's `--controller` choices, the
config's `[controller.<name>]` tables and `controller.name` check, the experiment, the demo, the
telemetry's command validation. `NAMES` and `PARAMS` are live views, so a law registered later
(`register`, e.g. from a plug-in or a test) appears everywhere without touching another file.
Adding a law to the project is its module, one `ControllerSpec` line here and its tests
(docs/guide.md).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel

from service.controllers.base import (
    F64,
    Controller,
    ControllerInternals,
    JointStates,
    PlantModel,
    Reference,
    Signal,
)
from service.controllers.params import PdParams, RbfRobustParams, RobustParams
from service.controllers.pd import PdController
from service.controllers.rbf_robust import RbfRobustController
from service.controllers.robust import RobustController

__all__ = [
    "F64",
    "NAMES",
    "PARAMS",
    "REGISTRY",
    "Controller",
    "ControllerInternals",
    "ControllerSpec",
    "JointStates",
    "PlantModel",
    "Reference",
    "Signal",
    "make_controller",
    "register",
    "signal_labels",
]


@dataclass(frozen=True)
class ControllerSpec:
    name: str  # the config's `controller.name`, the CLI's `--controller`, the telemetry's `controller`
    params: type[BaseModel]  # its `[controller.<name>]` table
    factory: Callable[[Any, PlantModel], Controller]  # (params of `params`' type, plant) → law
    summary: str  # one line for --help and the guide
    signals: tuple[Signal, ...] = ()  # what its `internals.signals` holds; default: the factory's SIGNALS
    # the same law with a compiled step, bit for bit the factory's (None: it has none)
    compiled_factory: Callable[[Any, PlantModel], Controller] | None = None

    def __post_init__(self) -> None:
        if not self.signals:  # said once, on the law's class, where the law computes them
            object.__setattr__(self, "signals", tuple(getattr(self.factory, "SIGNALS", ())))


REGISTRY: list[ControllerSpec] = [
    ControllerSpec(
        "rbf_robust",
        RbfRobustParams,
        RbfRobustController,
        "the paper's law: model + robust + two RBF networks",
        compiled_factory=RbfRobustController.compiled_where_possible,
    ),
    ControllerSpec(
        "robust",
        RobustParams,
        RobustController,
        "the conventional robust baseline (switching bound)",
    ),
    ControllerSpec(
        "pd", PdParams, PdController, "sliding-variable PD with model compensation, no robust terms"
    ),
]
SPECS: dict[str, ControllerSpec] = {spec.name: spec for spec in REGISTRY}


def register(spec: ControllerSpec) -> None:
    """Add a law; ValueError if its name is taken. Configs loaded from now on accept its table."""
    if spec.name in SPECS:
        raise ValueError(f"controller {spec.name!r} is already registered")
    if not spec.name.isidentifier():
        raise ValueError(f"controller name {spec.name!r}: a Python identifier (it names a config table)")
    known = {s.name: s for other in REGISTRY for s in other.signals}
    for signal in spec.signals:
        if signal.name in known and known[signal.name].per_node != signal.per_node:
            raise ValueError(
                f"signal {signal.name!r}: another law reports it per {'joint' if signal.per_node else 'node'}"
            )
    REGISTRY.append(spec)
    SPECS[spec.name] = spec


class _Names(Sequence[str]):
    """The registered names, in registration order, as they are now."""

    def __getitem__(self, i: int) -> str:  # type: ignore[override]
        return tuple(spec.name for spec in REGISTRY)[i]

    def __len__(self) -> int:
        return len(REGISTRY)

    def __repr__(self) -> str:
        return repr(tuple(self))


class _Params(Mapping[str, type[BaseModel]]):
    """name → parameter model of every registered law, as they are now."""

    def __getitem__(self, name: str) -> type[BaseModel]:
        return SPECS[name].params

    def __iter__(self) -> Iterator[str]:
        return iter(SPECS)

    def __len__(self) -> int:
        return len(SPECS)


NAMES: Sequence[str] = _Names()
PARAMS: Mapping[str, type[BaseModel]] = _Params()


def signal_labels() -> dict[str, str]:
    """Legend text of every registered law's signals, by name (the first law's, if two share one)."""
    labels: dict[str, str] = {}
    for spec in REGISTRY:
        for signal in spec.signals:
            labels.setdefault(signal.name, signal.label)
    return labels


def make_controller(
    name: str, params: BaseModel | None, plant: PlantModel, *, compiled: bool = False
) -> Controller:
    """Build the registered law `name`; `params=None` takes its defaults. `compiled`: its compiled
    step where it has one (simulations: the harness asks for it; the daemon does not, see
    RbfRobustController.compiled_where_possible).

    Raises ValueError for an unknown name and TypeError for parameters of another law.
    """
    spec = SPECS.get(name)
    if spec is None:
        raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(NAMES)}")
    if params is None:
        params = spec.params()
    elif type(params) is not spec.params:
        raise TypeError(f"controller {name!r} needs {spec.params.__name__}, got {type(params).__name__}")
    factory = spec.compiled_factory if compiled and spec.compiled_factory is not None else spec.factory
    return factory(params, plant)

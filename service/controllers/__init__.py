"""Controller registry: one spec per law, the single source of its name, parameters and factory.

Everything that lists the laws derives from `REGISTRY`: the CLI's `--controller` choices, the
config's `controller.name` check, the experiment, the demo, the telemetry's command validation.
Adding a law is its module, one `ControllerSpec` line here, its section in the config model
(`service/config.py: ControllerSection`, a test checks they agree) and its tests (docs/guide.md).
"""

from __future__ import annotations

from collections.abc import Callable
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
    "make_controller",
]


@dataclass(frozen=True)
class ControllerSpec:
    name: str  # the config's `controller.name`, the CLI's `--controller`, the telemetry's `controller`
    params: type[BaseModel]  # its `[controller.<name>]` table
    factory: Callable[[Any, PlantModel], Controller]  # (params of `params`' type, plant) → law
    summary: str  # one line for --help and the guide


REGISTRY: tuple[ControllerSpec, ...] = (
    ControllerSpec(
        "rbf_robust",
        RbfRobustParams,
        RbfRobustController,
        "the paper's law: model + robust + two RBF networks",
    ),
    ControllerSpec(
        "robust", RobustParams, RobustController, "the conventional robust baseline (switching bound)"
    ),
    ControllerSpec(
        "pd", PdParams, PdController, "sliding-variable PD with model compensation, no robust terms"
    ),
)
SPECS: dict[str, ControllerSpec] = {spec.name: spec for spec in REGISTRY}
NAMES: tuple[str, ...] = tuple(SPECS)
PARAMS: dict[str, type[BaseModel]] = {spec.name: spec.params for spec in REGISTRY}


def make_controller(name: str, params: BaseModel | None, plant: PlantModel) -> Controller:
    """Build the registered law `name`; `params=None` takes its defaults.

    Raises ValueError for an unknown name and TypeError for parameters of another law.
    """
    spec = SPECS.get(name)
    if spec is None:
        raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(NAMES)}")
    if params is None:
        params = spec.params()
    elif type(params) is not spec.params:
        raise TypeError(f"controller {name!r} needs {spec.params.__name__}, got {type(params).__name__}")
    return spec.factory(params, plant)

"""Controller registry: one name per law, its parameter model, and a factory.

The config layer picks the parameter model by name (`PARAMS[name]`), validates the user's table
with it, and hands the result to `make_controller`.
"""

from __future__ import annotations

from collections.abc import Callable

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
    "Controller",
    "ControllerInternals",
    "JointStates",
    "PlantModel",
    "Reference",
    "make_controller",
]

PARAMS: dict[str, type[BaseModel]] = {
    "rbf_robust": RbfRobustParams,
    "robust": RobustParams,
    "pd": PdParams,
}
NAMES: tuple[str, ...] = tuple(PARAMS)


def _rbf(p: BaseModel, plant: PlantModel) -> Controller:
    assert isinstance(p, RbfRobustParams)
    return RbfRobustController(p, plant)


def _robust(p: BaseModel, plant: PlantModel) -> Controller:
    assert isinstance(p, RobustParams)
    return RobustController(p, plant)


def _pd(p: BaseModel, plant: PlantModel) -> Controller:
    assert isinstance(p, PdParams)
    return PdController(p, plant)


_FACTORIES: dict[str, Callable[[BaseModel, PlantModel], Controller]] = {
    "rbf_robust": _rbf,
    "robust": _robust,
    "pd": _pd,
}


def make_controller(name: str, params: BaseModel | None, plant: PlantModel) -> Controller:
    """Build the law `name` ("rbf_robust" | "robust" | "pd"); `params=None` takes the defaults.

    Raises ValueError for an unknown name and TypeError for parameters of another law.
    """
    if name not in _FACTORIES:
        raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(NAMES)}")
    expected = PARAMS[name]
    if params is None:
        params = expected()
    elif type(params) is not expected:
        raise TypeError(f"controller {name!r} needs {expected.__name__}, got {type(params).__name__}")
    return _FACTORIES[name](params, plant)

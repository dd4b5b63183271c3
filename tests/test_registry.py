"""A law registered from outside the project (here, this test module) appears in the CLI's
choices, the config model and the loop's telemetry samples without touching any other file."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from pydantic import BaseModel, ConfigDict, Field
from support import CONFIG, lockstep_sim

from drivers.tomlconf import ConfigError
from service.cli import build_parser
from service.cli.telemetry_wiring import worker_spec
from service.config import load_config
from service.controllers import NAMES, REGISTRY, SPECS, ControllerSpec, register
from service.controllers.base import ControllerInternals, JointStates, PlantModel, Reference
from service.recording import RecordingSink


class ToyParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    torque_nm: float = Field(0.01, ge=0.0, le=0.1)  # motor side, the same on every joint


class ToyController:
    """Holds a constant motor torque: enough to see where its output goes."""

    name = "toy"

    def __init__(self, params: ToyParams, plant: PlantModel) -> None:
        self.torque_nm = params.torque_nm
        self.n = plant.joints

    def reset(self) -> None:
        pass

    def step(self, t_s: float, dt_s: float, state: JointStates, ref: Reference) -> np.ndarray:
        return np.full(self.n, self.torque_nm)

    @property
    def internals(self) -> ControllerInternals:
        z, w = np.zeros(self.n), np.zeros((self.n, 5))
        return ControllerInternals(z, z, w, w, z, z, z)


@pytest.fixture
def toy() -> Iterator[ControllerSpec]:
    spec = ControllerSpec("toy", ToyParams, ToyController, "a constant torque")
    register(spec)
    try:
        yield spec
    finally:  # the registry is process-wide: leave it as the other tests expect it
        REGISTRY.remove(spec)
        del SPECS["toy"]


def test_a_registered_law_is_a_cli_choice(toy: ControllerSpec) -> None:
    assert "toy" in NAMES
    args = build_parser().parse_args(["sim", "--controller", "toy"])
    assert args.controller == "toy"


def test_a_registered_law_has_its_config_table(toy: ControllerSpec) -> None:
    cfg = load_config(CONFIG, ['controller.name="toy"', "controller.toy.torque_nm=0.02"])
    assert cfg.controller.name == "toy"
    assert cfg.controller.toy == ToyParams(torque_nm=0.02)
    assert cfg.model_dump()["controller"]["toy"] == {"torque_nm": 0.02}
    assert load_config(CONFIG).controller.toy == ToyParams.model_validate({})  # no table: the defaults
    with pytest.raises(ConfigError, match=r"controller\.toy\.torque_nm"):
        load_config(CONFIG, ["controller.toy.torque_nm=5"])
    assert "toy" in worker_spec(cfg).controllers  # the command API accepts it as a law to switch to


def test_a_registered_law_drives_the_loop_and_its_output_reaches_the_samples(toy: ControllerSpec) -> None:
    sink = RecordingSink(1000, 2)
    with lockstep_sim(
        'controller.name="toy"', "controller.toy.torque_nm=0.02", controller="toy", sink=sink
    ) as sim:
        sim.run(0.2)
    kt = load_config(CONFIG).modules[0].torque_constant_nm_per_a
    on = sink.enabled[: sink.n]
    current = sink.trace()["current_cmd_a"][on]
    assert len(current) > 150
    np.testing.assert_allclose(current, 0.02 / kt, rtol=1e-12)


def test_a_name_is_registered_once(toy: ControllerSpec) -> None:
    with pytest.raises(ValueError, match="already registered"):
        register(ControllerSpec("toy", ToyParams, ToyController, "again"))

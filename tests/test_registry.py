"""A law registered from outside the project (here, this test module) appears in the CLI's
choices, the config model, the loop's telemetry samples and its signals' telemetry rows, wire
batches, recordings and dashboard panels without touching any other file."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from pydantic import BaseModel, ConfigDict, Field
from support import CONFIG, lockstep_sim

from dashboards import blueprint
from drivers.tomlconf import ConfigError
from service.cli import build_parser
from service.cli.telemetry_wiring import worker_spec
from service.config import load_config
from service.controllers import NAMES, REGISTRY, SPECS, ControllerSpec, register
from service.controllers.base import ControllerInternals, JointStates, PlantModel, Reference, Signal
from service.recording import RecordingSink
from service.telemetry import schema
from service.telemetry.rows import SampleWriter, sample_layout, samples_from_rows

HOLD = Signal("hold_nm", "held torque (N·m)")
BANK = Signal("bank", "a bank of three", per_node=True)


class ToyParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    torque_nm: float = Field(0.01, ge=0.0, le=0.1)  # motor side, the same on every joint


class ToyController:
    """Holds a constant motor torque: enough to see where its output goes."""

    name = "toy"
    SIGNALS = (HOLD, BANK)

    def __init__(self, params: ToyParams, plant: PlantModel) -> None:
        self.torque_nm = params.torque_nm
        self.n = plant.joints

    def reset(self) -> None:
        pass

    def step(self, t_s: float, dt_s: float, state: JointStates, ref: Reference) -> np.ndarray:
        return np.full(self.n, self.torque_nm)

    @property
    def internals(self) -> ControllerInternals:
        z = np.zeros(self.n)
        bank = np.arange(3.0 * self.n).reshape(self.n, 3)
        return ControllerInternals(z, z, {"hold_nm": np.full(self.n, self.torque_nm), "bank": bank})


@pytest.fixture
def toy() -> Iterator[ControllerSpec]:
    spec = ControllerSpec("toy", ToyParams, ToyController, "a constant torque")  # SIGNALS from the class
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


def test_a_registered_laws_signals_reach_rows_wire_recording_and_panels(toy: ControllerSpec) -> None:
    cfg = load_config(CONFIG, ['controller.name="toy"', "controller.toy.torque_nm=0.02"])
    spec = worker_spec(cfg)
    assert spec.signals["hold_nm"] == [2] and spec.signals["bank"] == [2, 3]
    assert spec.signals["w_z"] == [2, cfg.controller.rbf_robust.nodes]  # the other laws' too
    assert spec.signal_labels["hold_nm"] == "held torque (N·m)"
    sink = RecordingSink(1000, 2)
    with lockstep_sim(
        'controller.name="toy"', "controller.toy.torque_nm=0.02", controller="toy", sink=sink
    ) as sim:
        sim.loop.request_enable()
        samples = [sim.loop.run_once() for _ in range(5)]
    assert set(samples[-1].signals) == {"hold_nm", "bank"}
    np.testing.assert_array_equal(sink.trace(enabled_only=False)["bank"][0], np.arange(6.0).reshape(2, 3))
    assert "w_z" not in sink.trace()  # nothing recorded for a law that was not running

    layout = sample_layout(2, spec.signals)
    rows = np.zeros((len(samples), layout.width))
    writer = SampleWriter(layout, [1, 2])
    for row, sample in zip(rows, samples, strict=True):
        writer.fill(row, sample)
    back = samples_from_rows(layout, rows, [1, 2])
    assert set(back[-1].signals) == {"hold_nm", "bank"}  # not rbf_robust's, though the row has room

    batch = schema.decode_batch(
        schema.encode_batch(
            back, robot="r", joint_names=["a", "b"], dropped_total=0, labels=spec.signal_labels
        )
    )
    assert batch.signal_layout == (("hold_nm", "held torque (N·m)", 0), ("bank", "a bank of three", 3))
    series = blueprint.joint_series(batch.signal_layout)
    assert series["torque_motor"].names == ("τ command (N·m)", "held torque (N·m)")
    assert series["bank"].names == ("bank node 1", "bank node 2", "bank node 3")


def test_a_signal_name_means_one_thing(toy: ControllerSpec) -> None:
    twisted = ControllerSpec("twisted", ToyParams, ToyController, "w_z per joint", (Signal("w_z", "?"),))
    with pytest.raises(ValueError, match=r"'w_z'.*per node"):
        register(twisted)

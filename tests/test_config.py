"""Configuration: layering, overrides, and one clear message (exit 2) for every bad input."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from drivers.tomlconf import ConfigError, apply_overrides, parse_value
from service.config import load_config

ROOT = Path(__file__).resolve().parents[1]
MRM2 = ROOT / "config" / "mrm2.toml"


def test_shipped_configs_load() -> None:
    base = load_config(MRM2)
    paper = load_config(ROOT / "config" / "mrm2-paperlike.toml")
    assert [m.node for m in base.modules] == [1, 2]
    assert base.controller.rbf_robust.lambda_ == 100.0
    assert paper.controller.rbf_robust.rho_f_nm == 12.0 and paper.controller.rbf_robust.eta_nm_per_rad == 0.5
    # the paper-like baseline switches ≈ 16 link-N·m in total
    r = paper.controller.robust
    total = r.rho_f_nm + r.bound_gain * (r.rho_u_nm + r.rho_v_nm + r.rho_dh_nm + r.rho_ds_nm)
    assert total == pytest.approx(16.0, abs=0.05)
    assert paper.modules == base.modules  # extends keeps what it does not change


def test_overrides_win_over_file() -> None:
    cfg = load_config(MRM2, ["controller.rbf_robust.lambda_=305", 'controller.name="pd"', "modules.1.node=5"])
    assert cfg.controller.rbf_robust.lambda_ == 305.0
    assert cfg.controller.name == "pd"
    assert cfg.modules[1].node == 5


def test_parse_value_types() -> None:
    assert parse_value("1") == 1 and parse_value("0.5") == 0.5 and parse_value("true") is True
    assert parse_value("[1, 2]") == [1, 2] and parse_value("socketcand") == "socketcand"


@pytest.mark.parametrize(
    ("override", "expect"),
    [
        ("controller.rbf_robust.lambda_=-1", "controller.rbf_robust.lambda_"),
        ("controller.rbf_robust.lamda=1", "unknown key"),
        ("controller.rbf_robust.eta_nm_rad=1", "eta_nm_rad: renamed to 'eta_nm_per_rad'"),  # older spelling
        ("estimator.k_f0_nm_rad=1", "renamed to 'k_f0_nm_per_rad'"),
        ("modules.0.gear_ratio=0", "modules.0.gear_ratio"),
        ("modules.0.node=200", "modules.0.node"),
        ('loop.rate_hz="fast"', "loop.rate_hz"),
        ("loop.rate_hz=5000", "needs"),  # above the bus capacity
        ("modules.1.node=1", "unique"),
        ("trajectory.amplitude_deg=[20.0]", "amplitude_deg has 1"),
    ],
)
def test_bad_values_name_the_key(override: str, expect: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(MRM2, [override])
    assert expect in str(info.value)


def test_bad_override_syntax() -> None:
    with pytest.raises(ConfigError, match=r"dotted\.key=value"):
        apply_overrides({}, ["novalue"])
    with pytest.raises(ConfigError, match="index"):
        apply_overrides({"modules": [{}]}, ["modules.3.node=1"])


def test_malformed_toml(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("robot = \n[bus\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_extends_loop(tmp_path: Path) -> None:
    (tmp_path / "a.toml").write_text('extends = "b.toml"\n')
    (tmp_path / "b.toml").write_text('extends = "a.toml"\n')
    with pytest.raises(ConfigError, match="loops"):
        load_config(tmp_path / "a.toml")


@pytest.mark.parametrize("command", ["run", "sim", "experiment", "emulate"])
def test_cli_exits_2_with_one_message(command: str) -> None:
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "service.cli",
            command,
            "--config",
            str(MRM2),
            "--set",
            "modules.0.gear_ratio=0",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert res.returncode == 2, res.stderr
    assert "modules.0.gear_ratio" in res.stderr and "greater than 1" in res.stderr
    assert "Traceback" not in res.stderr


def test_an_overlay_elsewhere_keeps_the_paths_of_the_config_it_extends(tmp_path: Path) -> None:
    """`calibrate --out /tmp/x.toml` writes such an overlay: numbers only, the files stay put."""
    overlay = tmp_path / "overlay.toml"
    overlay.write_text(f'extends = "{MRM2}"\n[estimator]\ntorsion_zero_rad = [1e-4, 2e-4]\n')
    cfg, base = load_config(overlay), load_config(MRM2)
    assert cfg.estimator.torsion_zero_rad == [1e-4, 2e-4]
    assert cfg.path(cfg.telemetry.zenoh_config) == base.path(base.telemetry.zenoh_config)
    assert cfg.path(cfg.telemetry.zenoh_config).is_file()
    # ... and its own relative paths are its own (a deployed daemon's Zenoh config beside its TOML)
    (tmp_path / "zenoh").mkdir()
    (tmp_path / "zenoh" / "mine.json5").write_text("{}")
    overlay.write_text(f'extends = "{MRM2}"\n[telemetry]\nzenoh_config = "zenoh/mine.json5"\n')
    mine = load_config(overlay)
    assert mine.path(mine.telemetry.zenoh_config) == tmp_path / "zenoh" / "mine.json5"
    assert mine.path(mine.emulator.truth) == base.path(base.emulator.truth)
    loop = tmp_path / "a.toml"
    loop.write_text('extends = "b.toml"\n')
    (tmp_path / "b.toml").write_text('extends = "a.toml"\n')
    with pytest.raises(ConfigError, match="loops back"):
        load_config(loop)

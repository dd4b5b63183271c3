"""The emulator's TRUE physical parameters (what the real arm "is"), validated.

These are deliberately kept apart from the controller's estimates in config/mrm2.toml:
the difference between the two is the model uncertainty the controller must handle.
Defaults are the values of shared/design/model-decisions.md; the shipped
config/mrm2-emulator.toml mirrors them key for key (a test checks it). SI units,
link-side unless a name says motor side.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from drivers.tomlconf import ConfigError, deep_merge, format_validation_error, load_toml

I32_MIN = -(1 << 31)
I32_MAX = (1 << 31) - 1


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class MotorTruth(_Strict):
    """Current-commanded DC motor (amplifier + rotor)."""

    rotor_inertia_kg_m2: float = Field(
        default=1.08e-5, gt=0.0, le=1e-2, description="rotor + wave generator about the motor axis"
    )
    torque_constant_nm_per_a: float = Field(default=0.321, gt=0.0, le=10.0)
    peak_current_a: float = Field(default=1.5, gt=0.0, le=100.0, description="amplifier limit")
    current_loop_tau_s: float = Field(
        default=50e-6, ge=0.0, le=1e-2, description="first-order current loop; 0 = ideal"
    )
    current_sensor_noise_a: float = Field(
        default=2e-3, ge=0.0, le=1.0, description="std of the measured (reported) current"
    )


class KinematicErrorTruth(_Strict):
    """Eq. 9 coefficients: wave-generator (motor angle) and flexspline (joint angle) harmonics, rad."""

    omega_w: float = Field(default=2.0, ge=0.0, le=100.0, description="per wave-generator radian")
    a_w0: float = Field(default=0.0, ge=-1e-2, le=1e-2)
    a_w1: float = Field(default=6e-5, ge=-1e-2, le=1e-2)
    b_w1: float = Field(default=4e-5, ge=-1e-2, le=1e-2)
    a_w2: float = Field(default=1.5e-5, ge=-1e-2, le=1e-2)
    b_w2: float = Field(default=-1e-5, ge=-1e-2, le=1e-2)
    omega_f: float = Field(default=1.0, ge=0.0, le=100.0, description="per joint radian")
    a_f0: float = Field(default=3e-5, ge=-1e-2, le=1e-2)
    a_f1: float = Field(default=8e-5, ge=-1e-2, le=1e-2)
    b_f1: float = Field(default=5e-5, ge=-1e-2, le=1e-2)


class HarmonicDriveTruth(_Strict):
    """Eqs. 11-14 compliance (flexspline on link-side torque, wave generator on motor-side torque)."""

    gear_ratio: float = Field(default=101.0, gt=1.0, le=1000.0)
    k_f0_nm_per_rad: float = Field(default=8.3e3, gt=0.0, le=1e7)
    c_f_per_nm: float = Field(default=0.089, gt=0.0, le=10.0)
    k_w0_nm_per_rad: float = Field(default=1.33, gt=0.0, le=1e5, description="motor side")
    c_w_per_nm: float = Field(default=90.0, gt=0.0, le=1e4, description="on the motor-side torque")
    linear_above_nm: float = Field(
        default=60.0,
        gt=1.0,
        le=1e4,
        description="eq. 12 is continued with its stiffness at this torque beyond it "
        "(the arctan law has a finite torsion limit; keeps the ODE non-singular)",
    )
    structural_damping_nms_per_rad: float = Field(
        default=4.0, ge=0.0, le=1e3, description="on the gear torsion"
    )
    output_bearing_viscous_nms_per_rad: float = Field(default=0.02, ge=0.0, le=1e2, description="on the link")
    kinematic_error: KinematicErrorTruth = KinematicErrorTruth()


class FrictionTruth(_Strict):
    """Eq. 19, link side, acting at the rotor (it enters eq. 18 divided by the gear ratio).

    true parameter = nominal + constant offset (uniform within offset_fraction·ρ)
    + slow sinusoid (amplitude variation_fraction·ρ, random period and phase), so with the
    default fractions (sum 1) the total error stays within ρ_F (Property 2, eq. 33).
    f_q: Coulomb-magnitude harmonics in the wave-generator angle and the joint angle.
    """

    enabled: bool = True
    b_f_nms_per_rad: float = Field(default=1.2, ge=0.0, le=100.0)
    f_c_nm: float = Field(default=3.0, ge=0.0, le=100.0)
    f_s_nm: float = Field(default=4.0, ge=0.0, le=100.0)
    f_tau_s2_per_rad2: float = Field(default=80.0, ge=0.0, le=1e4, description="on link velocity")
    rho: tuple[float, float, float, float] = Field(
        default=(0.045, 0.072, 0.085, 55.0), description="ρ_F bounds for (b_f, f_c, f_s, f_tau)"
    )
    offset_fraction: float = Field(default=0.6, ge=0.0, le=1.0)
    variation_fraction: float = Field(default=0.4, ge=0.0, le=1.0)
    variation_period_s: tuple[float, float] = Field(default=(20.0, 60.0), description="min, max period")
    variation_update_s: float = Field(
        default=1e-2, gt=0.0, le=1.0, description="slow variation is re-evaluated at this sim-time interval"
    )
    fq_wave_amplitude_nm: float = Field(default=0.08, ge=0.0, le=10.0)
    fq_wave_harmonic: float = Field(default=2.0, ge=0.0, le=100.0, description="per wave-generator radian")
    fq_joint_amplitude_nm: float = Field(default=0.06, ge=0.0, le=10.0)
    fq_joint_harmonic: float = Field(default=1.0, ge=0.0, le=100.0, description="per joint radian")

    @model_validator(mode="after")
    def _check(self) -> FrictionTruth:
        if any(r < 0.0 for r in self.rho):
            raise ValueError("rho entries must be >= 0")
        lo, hi = self.variation_period_s
        if not 0.0 < lo <= hi:
            raise ValueError("variation_period_s must be (min, max) with 0 < min <= max")
        return self


class EncoderTruth(_Strict):
    """Motor incremental encoder (count 0 at theta_m = 0, the index homing) and link encoder."""

    motor_counts_per_rev: int = Field(default=2000, ge=4, le=1 << 20)
    link_bits: int = Field(default=17, ge=8, le=30)
    link_eccentricity_rad: float = Field(default=2e-5, ge=0.0, le=1e-2, description="1/rev mounting error")
    link_eccentricity_phase_rad: float = Field(default=0.7, ge=-10.0, le=10.0)
    motor_count_offset: int = Field(
        default=0, ge=I32_MIN, le=I32_MAX, description="lets tests start near the wrap"
    )
    link_count_offset: int = Field(default=0, ge=I32_MIN, le=I32_MAX)


class BrakeTruth(_Strict):
    """Spring-applied holding brake on the rotor, engaged while the module is not ENABLED."""

    holding_torque_nm: float = Field(default=0.6, ge=0.0, le=100.0, description="motor side")


class ModuleTruth(_Strict):
    name: str
    joint: str = Field(description="URDF joint of the link")
    rotor_joint: str = Field(description="URDF joint of the motor rotor (axis parallel to the joint)")
    initial_q_rad: float = Field(default=0.0, ge=-7.0, le=7.0)
    motor: MotorTruth = MotorTruth()
    drive: HarmonicDriveTruth = HarmonicDriveTruth()
    friction: FrictionTruth = FrictionTruth()
    encoder: EncoderTruth = EncoderTruth()
    brake: BrakeTruth = BrakeTruth()


class PhysicsTruth(_Strict):
    step_s: float = Field(default=0.25e-3, ge=1e-5, le=1e-3, description="fixed physics step")
    gravity_m_s2: float = Field(default=9.81, ge=0.0, le=30.0, description="along -z")
    solver_iterations: int = Field(default=50, ge=1, le=1000, description="pybullet constraint solver")
    max_joint_velocity_rad_s: float = Field(
        default=1e4,
        gt=100.0,
        le=1e6,
        description="pybullet clamps at 100 rad/s by default: too low for rotors",
    )
    urdf: str = Field(default="urdf/mrm2.urdf", description="relative to the config directory")


def _default_modules() -> list[ModuleTruth]:
    joint2_kin = KinematicErrorTruth(
        a_w1=5.5e-5, b_w1=4.5e-5, a_w2=1.2e-5, b_w2=-1.3e-5, a_f0=2.5e-5, a_f1=7e-5, b_f1=6e-5
    )
    return [
        ModuleTruth(name="joint1", joint="joint1", rotor_joint="rotor1_joint"),
        ModuleTruth(
            name="joint2",
            joint="joint2",
            rotor_joint="rotor2_joint",
            drive=HarmonicDriveTruth(kinematic_error=joint2_kin),
        ),
    ]


class ArmTruth(_Strict):
    physics: PhysicsTruth = PhysicsTruth()
    modules: list[ModuleTruth] = Field(default_factory=_default_modules, min_length=1)

    @model_validator(mode="after")
    def _unique(self) -> ArmTruth:
        names = [m.name for m in self.modules]
        joints = [j for m in self.modules for j in (m.joint, m.rotor_joint)]
        if len(set(names)) != len(names) or len(set(joints)) != len(joints):
            raise ValueError("module names and URDF joint names must be unique")
        return self


CONFIG_DIR = Path(__file__).resolve().parents[1] / "config"
DEFAULT_TRUTH_PATH = CONFIG_DIR / "mrm2-emulator.toml"


def truth_from_dict(data: Mapping[str, Any], *, source: str = "<dict>") -> ArmTruth:
    """Validate a plain mapping (tests and overrides); a bad key raises ConfigError naming it."""
    try:
        return ArmTruth.model_validate(dict(data))
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, source)) from None


def merge_truth(truth: ArmTruth, overrides: Mapping[str, Any]) -> ArmTruth:
    """Deep-merge overrides into a truth. `modules` may be a mapping {index | "all": {...}}."""
    data = truth.model_dump()
    over = dict(overrides)
    mods = over.pop("modules", None)
    data = deep_merge(data, over)
    if isinstance(mods, Mapping):
        for key, sub in mods.items():
            idx = range(len(data["modules"])) if key == "all" else [int(key)]
            for i in idx:
                data["modules"][i] = deep_merge(data["modules"][i], sub)
    elif mods is not None:
        data["modules"] = mods
    return truth_from_dict(data, source="overrides")


def load_truth(path: Path = DEFAULT_TRUTH_PATH) -> ArmTruth:
    """TOML -> validated truth; a relative URDF path is resolved against the file's directory."""
    data = load_toml(path)
    truth = truth_from_dict(data, source=str(path))
    urdf = Path(truth.physics.urdf)
    if not urdf.is_absolute():
        urdf = (path.resolve().parent / urdf).resolve()
        truth = merge_truth(truth, {"physics": {"urdf": str(urdf)}})
    if not urdf.is_file():
        raise ConfigError(f"{path}: physics.urdf names {urdf}, which is not a file")
    return truth


def resolve_urdf(truth: ArmTruth) -> Path:
    urdf = Path(truth.physics.urdf)
    return urdf if urdf.is_absolute() else CONFIG_DIR / urdf

"""Validated parameters of the estimator, the controllers and the reference trajectory.

Defaults are the paper's Table 1 as resolved in `design/model-decisions.md`: friction
nominals and bounds are LINK-side values (the laws divide them by the gear ratio γ),
λ = 100 instead of 305 (305 pumps the joint's spring mode with one sample of delay),
and the unassigned Table 1 gains are k = 100, η = 0.05, φ = 0.01, ε = 0.1.
Every model forbids unknown keys so a typo in a config file is an error, not a silent default.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=False)


class FrictionNominal(_Strict):
    """Nominal friction f̂ = b̂_f v + (f̂_c + f̂_s e^{−f̂_τ v²}) sgn v, link side (eq 19)."""

    b_f_nms_per_rad: float = Field(default=1.2, ge=0.0, le=1e3, description="viscous b̂_f [link N·m·s/rad]")
    f_c_nm: float = Field(default=3.0, ge=0.0, le=1e3, description="Coulomb f̂_c [link N·m]")
    f_s_nm: float = Field(default=4.0, ge=0.0, le=1e3, description="Stribeck excess f̂_s [link N·m]")
    f_tau_s2_per_rad2: float = Field(
        default=80.0, gt=0.0, le=1e6, description="Stribeck shape f̂_τ on link velocity [s²/rad²]"
    )


class FrictionBound(_Strict):
    """ρ_F: bound of the time-varying friction error F̃_v per regressor entry (eq 33), link side."""

    b_f_nms_per_rad: float = Field(default=0.045, ge=0.0, le=1e3, description="ρ_F1 [link N·m·s/rad]")
    f_c_nm: float = Field(default=0.072, ge=0.0, le=1e3, description="ρ_F2 [link N·m]")
    f_s_nm: float = Field(default=0.085, ge=0.0, le=1e3, description="ρ_F3 [link N·m]")
    f_tau_s2_per_rad2: float = Field(default=55.0, ge=0.0, le=1e6, description="ρ_F4 [s²/rad²]")


class CommonParams(_Strict):
    """What every law shares: the filtered error and the nominal friction compensation."""

    lambda_: float = Field(
        default=100.0,
        gt=0.0,
        le=2000.0,
        description=(
            "λ in r = ė + λe and a = q̈_d − 2λė − λ²e [1/s]. Table 1 says 305, but with one "
            "sample of delay the torque feed-forward destabilises the joint's spring mode above "
            "≈ 120, hence 100"
        ),
    )
    friction: FrictionNominal = Field(default=FrictionNominal(), description="nominal friction f̂ (link side)")
    friction_velocity: Literal["measured", "desired"] = Field(
        default="desired",
        description=(
            "velocity fed to the friction compensation and regressor Y: 'desired' q̇_d (no "
            "dither bias, no stick-slip at reversals) or 'measured' q̇ (the paper)"
        ),
    )


class AdaptiveFrictionParams(CommonParams):
    """Friction terms shared by the two robust laws: u_u, u_pv and the adaptive u_pc (eqs 34-37)."""

    rho_f_nm: float = Field(default=0.3, ge=0.0, le=1e3, description="ρ_f, gain of u_u [link N·m]")
    rho_friction: FrictionBound = Field(default=FrictionBound(), description="ρ_F, bound of F̃_v (eq 33)")
    k_adapt: float = Field(
        default=100.0,
        ge=0.0,
        le=1e6,
        description="k of u_pc = −k∫Yᵀr dt [link friction-parameter units per (Y·rad/s·s)]",
    )
    f_tau_min_s2_per_rad2: float = Field(
        default=1.0,
        gt=0.0,
        le=1e6,
        description="projection floor of f̂_τ + u_pc,4 (keeps the Stribeck shape positive) [s²/rad²]",
    )


class RbfRobustParams(AdaptiveFrictionParams):
    """The paper's learning-based robust law (eq 47) with boundary layers and two RBF networks."""

    epsilon_rad_s: float = Field(
        default=0.1, gt=0.0, le=1e3, description="ε, boundary layer of u_u on r [rad/s]"
    )
    phi_zeta: float = Field(
        default=0.01, gt=0.0, le=1e3, description="φ, boundary layer of u_pv on ζ_n = Y_n r [units of ζ_n]"
    )
    eta_nm_per_rad: float = Field(
        default=0.05,
        ge=0.0,
        le=1e3,
        description="η of Ŵ̇ = −ηΦr − σŴ; weights are motor-side N·m, so η is [motor N·m/rad]",
    )
    sigma_per_s: float = Field(
        default=0.05, ge=0.0, le=1e3, description="σ, weight leakage [1/s]; 0 = pure law"
    )
    nodes: int = Field(default=5, ge=1, le=64, description="Gaussian nodes per network")
    z_centre_max_rad_s: float = Field(
        default=0.4, ge=0.0, le=1e3, description="Z-net centres evenly on 0…this, input |r| [rad/s]"
    )
    z_width_rad_s: float = Field(default=0.1, gt=0.0, le=1e3, description="Z-net Gaussian width b [rad/s]")
    d_centre_max_deg: float = Field(
        default=20.0, ge=0.0, le=360.0, description="d-net centres evenly on −this…this, input q [deg]"
    )
    d_width_deg: float = Field(default=10.0, gt=0.0, le=360.0, description="d-net Gaussian width b [deg]")


class RobustParams(AdaptiveFrictionParams):
    """The conventional baseline: no networks, hard sign switching, switching on the Table 1 bounds."""

    rho_u_nm: float = Field(default=3.0, ge=0.0, le=1e3, description="ρ_U, coupling bound U [link N·m]")
    rho_v_nm: float = Field(default=2.5, ge=0.0, le=1e3, description="ρ_V, coupling bound V [link N·m]")
    rho_dh_nm: float = Field(default=10.0, ge=0.0, le=1e3, description="ρ_dh, disturbance bound [link N·m]")
    rho_ds_nm: float = Field(default=12.0, ge=0.0, le=1e3, description="ρ_ds, disturbance bound [link N·m]")
    bound_gain: float = Field(
        default=1.0,
        ge=0.0,
        le=100.0,
        description="multiplies ρ_U+ρ_V+ρ_dh+ρ_ds in the hard switching term [-]; 0 = plain sign switching",
    )


class PdParams(CommonParams):
    """PD + feed-forward baseline: τ_fc/γ + u_ic1, nothing robust or learned."""

    damping_per_cycle: float = Field(
        default=0.0,
        ge=0.0,
        lt=1.0,
        description=(
            "velocity feedback beyond the PD's 2λI_mγ², as the share of the rotor's velocity error "
            "one cycle's torque removes: K_d = g·I_mγ²/dt at the link [-]; 0 = the paper's PD. "
            "`calibrate` raises it so a joint's Stribeck slope cannot make it stick-slip"
        ),
    )


class EstimatorParams(_Strict):
    """Harmonic-drive compliance (eqs 11-17) and the motor-encoder velocity filter."""

    k_f0_nm_per_rad: float = Field(
        default=8.3e3, gt=0.0, le=1e7, description="flexspline k_f0 [link N·m/rad]"
    )
    c_f_per_nm: float = Field(default=0.089, gt=0.0, le=1e3, description="flexspline c_f [1/(link N·m)]")
    k_w0_nm_per_rad: float = Field(
        default=1.33, gt=0.0, le=1e6, description="wave generator k_w0 [motor N·m/rad]"
    )
    c_w_per_nm: float = Field(default=90.0, gt=0.0, le=1e4, description="wave generator c_w [1/(motor N·m)]")
    tau_fc_max_nm: float = Field(
        default=100.0,
        gt=0.0,
        le=1e4,
        description="|τ_fc| clamp; keeps the tan argument of eq 17 below π/2 [link N·m]",
    )
    torsion_zero_rad: list[Annotated[float, Field(ge=-0.01, le=0.01)]] = Field(
        default_factory=list,
        description=(
            "per joint: the dual-encoder torsion θ_m/γ − q read with the gear unloaded at the "
            "homing pose, subtracted before eq 17 (commissioning calibration) [link rad]; empty = "
            "zeros. Without it the kinematic error at the homing pose (≈ 1.7e-4 rad, 0.6 arcmin) "
            "reads as torsion; through eq 17's stiffening (dτ/dw = k_f0(1 + c_f²τ²)) the estimate "
            "then rises ≈ 1.2-1.7× faster than the true torque at 10-30 N·m, the τ_fc/γ "
            "feed-forward over-compensates the gear load, and joint 1 limit-cycles"
        ),
    )

    def torsion_zeros_rad(self, joints: int) -> list[float]:
        """`torsion_zero_rad` for `joints` joints (empty = zeros); ValueError on another count."""
        zero = list(self.torsion_zero_rad) or [0.0] * joints
        if len(zero) != joints:
            raise ValueError(f"{joints} joints but {len(zero)} torsion_zero_rad entries")
        return zero

    velocity_cutoff_hz: float = Field(
        default=200.0,
        gt=0.0,
        le=1e5,
        description=(
            "first-order low-pass on the motor-encoder backward difference [Hz]. Lower cuts the "
            "0.031 rad/s count noise but adds lag at joint 1's ~39 Hz spring mode: at λ = 100 "
            "(linear model, one-sample delay) its pole radius is 0.9970 unfiltered, 0.9976 at "
            "200 Hz, 0.9987 at 100 Hz and unstable (1.0009) at 50 Hz"
        ),
    )


_Amplitude = Annotated[float, Field(ge=0.0, le=90.0)]
_Omega = Annotated[float, Field(gt=0.0, le=100.0)]
_Angle = Annotated[float, Field(ge=-180.0, le=180.0)]


class TrajectoryParams(_Strict):
    """q_d = offset + A sin(ωt + phase) per joint; defaults are the paper's eqs (63)-(64)."""

    amplitude_deg: list[_Amplitude] = Field(default_factory=lambda: [20.0, 20.0], description="A [deg]")
    omega_rad_s: list[_Omega] = Field(
        default_factory=lambda: [math.pi / 18.0, math.pi / 10.0], description="ω [rad/s]"
    )
    offset_deg: list[_Angle] | None = Field(default=None, description="offset [deg], default 0")
    phase_deg: list[_Angle] | None = Field(default=None, description="phase [deg], default 0")

    @model_validator(mode="after")
    def _same_length(self) -> TrajectoryParams:
        n = len(self.amplitude_deg)
        if n == 0:
            raise ValueError("amplitude_deg must list at least one joint")
        for key in ("omega_rad_s", "offset_deg", "phase_deg"):
            value = getattr(self, key)
            if value is not None and len(value) != n:
                raise ValueError(f"{key} has {len(value)} entries, amplitude_deg has {n}")
        return self

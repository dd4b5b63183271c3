"""Types every controller shares, and the scalar helpers of the laws (eqs 15, 22, 30, 35, 37).

The helpers work on Python floats, one joint at a time: for two joints that is several
times faster than numpy on length-2 arrays, and the step budget is 20 µs per joint.
Angles and rates are link side (rad, rad/s); controller outputs are motor-shaft N·m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np
from numpy.typing import NDArray

from service.controllers.params import CommonParams, FrictionNominal

F64 = NDArray[np.float64]


@dataclass(slots=True)
class JointStates:
    """What the estimator knows about each joint at one sample."""

    q_rad: F64  # link angle from the motor encoder, θ_m/γ
    dq_rad_s: F64  # its filtered rate
    tau_fc_nm: F64  # link-side joint torque from torsion (eq 17, deterministic part)


@dataclass(slots=True)
class Reference:
    q_rad: F64
    dq_rad_s: F64
    ddq_rad_s2: F64


@dataclass(frozen=True)
class PlantModel:
    """The controller's nominal knowledge of each joint module."""

    gear_ratio: F64  # γ [-]
    rotor_inertia_kgm2: F64  # I_m [kg·m²]; M = I_m γ multiplies the link acceleration

    @property
    def joints(self) -> int:
        return len(self.gear_ratio)


@dataclass(frozen=True, slots=True)
class Signal:
    """One internal signal a law reports, by name.

    WHY by name: telemetry, recordings and the dashboard carry whatever the law declares, so a
    new law reports its own terms without a field anywhere else (and pd reports no weights).
    """

    name: str  # its key on the wire and in recordings, unit-suffixed where it has a unit
    label: str  # legend text, with the unit
    per_node: bool = False  # (joints, nodes): network weights; else one value per joint


U_ROBUST = Signal("u_robust_nm", "robust term (N·m)")  # u_u + Y u_pv/γ (+ switching for `robust`)
U_ADAPTIVE = Signal("u_adaptive_nm", "adaptive term (N·m)")  # Y u_pc/γ


@dataclass(slots=True)
class ControllerInternals:
    """Per-joint internal state for telemetry; arrays are fresh copies, safe to keep."""

    e_rad: F64
    r_rad_s: F64
    signals: dict[str, F64]  # the law's SIGNALS by name: (joints,) or (joints, nodes), motor side


class Controller(Protocol):
    name: str

    def reset(self) -> None:
        """Forget all adaptive state (weights, u_pc), as at start-up."""

    def step(self, t_s: float, dt_s: float, state: JointStates, ref: Reference) -> F64:
        """Motor-shaft torque per joint [N·m]; `dt_s` integrates the adaptive states."""
        ...

    @property
    def internals(self) -> ControllerInternals: ...


def sgn(x: float) -> float:
    """Eq (15): sgn(0) = 0."""
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return 0.0


def sat(x: float) -> float:
    """Unit saturation: the boundary-layer replacement of sgn in eqs (35) and (37)."""
    if x > 1.0:
        return 1.0
    if x < -1.0:
        return -1.0
    return x


def friction_regressor(
    v_rad_s: float, f_s_nm: float, f_tau_s2_per_rad2: float
) -> tuple[float, float, float, float]:
    """Eq (22): Y(v) = [v, sgn v, e^{−f̂_τ v²} sgn v, −f̂_s v² e^{−f̂_τ v²} sgn v].

    The linearisation point is the nominal f̂_s, f̂_τ, so Y is known without adaptation.
    """
    s = sgn(v_rad_s)
    v2 = v_rad_s * v_rad_s
    ex = math.exp(-f_tau_s2_per_rad2 * v2)
    return (v_rad_s, s, ex * s, -f_s_nm * v2 * ex * s)


def nominal_friction_nm(v_rad_s: float, f: FrictionNominal) -> float:
    """Link-side nominal friction b̂_f v + (f̂_c + f̂_s e^{−f̂_τ v²}) sgn v (eq 19 without f_q)."""
    return f.b_f_nms_per_rad * v_rad_s + (
        f.f_c_nm + f.f_s_nm * math.exp(-f.f_tau_s2_per_rad2 * v_rad_s * v_rad_s)
    ) * sgn(v_rad_s)


def tracking_errors(
    q: float, dq: float, q_d: float, dq_d: float, ddq_d: float, lam: float
) -> tuple[float, float, float]:
    """Eq (30): e = q − q_d, r = ė + λe, a = q̈_d − 2λė − λ²e; returns (e, r, a)."""
    e = q - q_d
    de = dq - dq_d
    return e, de + lam * e, ddq_d - 2.0 * lam * de - lam * lam * e


def rbf_centres(lo: float, hi: float, nodes: int) -> tuple[float, ...]:
    """Evenly spaced centres on [lo, hi]; one node sits at the middle."""
    if nodes == 1:
        return ((lo + hi) / 2.0,)
    step = (hi - lo) / (nodes - 1)
    return tuple(lo + i * step for i in range(nodes))


def gaussian_features(x: float, centres: tuple[float, ...], width: float) -> list[float]:
    """Φ_j(x) = exp(−(x − c_j)² / (2 b²)), the usual Gaussian RBF of adaptive-control texts."""
    k = -0.5 / (width * width)
    return [math.exp(k * (x - c) * (x - c)) for c in centres]


def check_joint_count(plant: PlantModel) -> int:
    n = len(plant.gear_ratio)
    if n == 0 or len(plant.rotor_inertia_kgm2) != n:
        raise ValueError(
            f"plant has {n} gear ratios and {len(plant.rotor_inertia_kgm2)} rotor inertias; "
            "need the same non-zero count"
        )
    if any(g <= 0.0 for g in plant.gear_ratio) or any(i <= 0.0 for i in plant.rotor_inertia_kgm2):
        raise ValueError("gear ratios and rotor inertias must be positive")
    return n


def u_pc_floors(f: FrictionNominal, f_tau_min_s2_per_rad2: float) -> tuple[float, float, float, float]:
    """Lowest u_pc keeping F̂ + u_pc admissible: b_f, f_c, f_s ≥ 0 and f_τ ≥ the floor > 0."""
    return (-f.b_f_nms_per_rad, -f.f_c_nm, -f.f_s_nm, f_tau_min_s2_per_rad2 - f.f_tau_s2_per_rad2)


def integrate_u_pc(
    u_pc: list[float],
    y: tuple[float, float, float, float],
    r_rad_s: float,
    k: float,
    dt_s: float,
    floors: tuple[float, float, float, float],
) -> None:
    """One explicit-Euler step of u̇_pc = −k Yᵀ r (eq 36), then projection, in place.

    The admissible set is a box and the gain a scalar, so clamping each entry to its floor is
    the Euclidean projection: the estimate cannot drift into negative friction.
    """
    g = -k * r_rad_s * dt_s
    for n in range(4):
        u = u_pc[n] + g * y[n]
        u_pc[n] = u if u > floors[n] else floors[n]


class LawBase:
    """Per-joint bookkeeping the three laws share: plant constants as floats, internals cache."""

    name = "base"
    SIGNALS: ClassVar[tuple[Signal, ...]] = ()  # what `internals.signals` holds, in this order

    def __init__(self, params: CommonParams, plant: PlantModel) -> None:
        self.joints = check_joint_count(plant)
        self._gamma = [float(g) for g in plant.gear_ratio]
        self._inv_gamma = [1.0 / g for g in self._gamma]
        self._m = [float(i) * g for i, g in zip(plant.rotor_inertia_kgm2, self._gamma, strict=True)]
        self._lam = params.lambda_
        self._fric = params.friction
        self._desired_v = params.friction_velocity == "desired"
        self._clear_outputs()

    def _signal_values(self) -> dict[str, F64]:
        """The current values of SIGNALS (fresh arrays)."""
        return {}

    def _clear_outputs(self) -> None:
        n = self.joints
        # per joint; a compiled law leaves views of its output rows here instead
        self._e: list[float] | F64 = [0.0] * n
        self._r: list[float] | F64 = [0.0] * n
        self._u_rob: list[float] | F64 = [0.0] * n
        self._u_ad: list[float] | F64 = [0.0] * n
        self._u_nn: list[float] | F64 = [0.0] * n
        self._cache: ControllerInternals | None = None

    @property
    def internals(self) -> ControllerInternals:
        """Built on first access after a step, so a loop that skips telemetry pays nothing."""
        if self._cache is None:
            self._cache = ControllerInternals(
                e_rad=np.array(self._e), r_rad_s=np.array(self._r), signals=self._signal_values()
            )
        return self._cache

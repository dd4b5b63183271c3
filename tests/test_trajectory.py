"""The paper's sine references (eqs 63-64) and their validated parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from service.controllers.params import TrajectoryParams
from service.trajectory import Approach, SineTrajectory


def test_defaults_are_eqs_63_64() -> None:
    traj = SineTrajectory.from_params(TrajectoryParams())
    for t in (0.0, 1.3, 9.0, 36.0):
        ref = traj.sample(t)
        a = 20 * math.pi / 180
        assert ref.q_rad.tolist() == pytest.approx(
            [a * math.sin(math.pi / 18 * t), a * math.sin(math.pi / 10 * t)], abs=1e-15
        )
        assert ref.dq_rad_s.tolist() == pytest.approx(
            [a * math.pi / 18 * math.cos(math.pi / 18 * t), a * math.pi / 10 * math.cos(math.pi / 10 * t)]
        )
        assert ref.ddq_rad_s2.tolist() == pytest.approx(
            [
                -a * (math.pi / 18) ** 2 * math.sin(math.pi / 18 * t),
                -a * (math.pi / 10) ** 2 * math.sin(math.pi / 10 * t),
            ],
            abs=1e-15,
        )


def test_offset_phase_and_derivatives_agree_with_finite_differences() -> None:
    traj = SineTrajectory.from_params(
        TrajectoryParams(amplitude_deg=[10.0], omega_rad_s=[2.0], offset_deg=[30.0], phase_deg=[90.0])
    )
    ref = traj.sample(0.0)
    assert ref.q_rad[0] == pytest.approx(math.radians(40.0))  # sin(90°) = 1
    assert ref.dq_rad_s[0] == pytest.approx(0.0, abs=1e-15)
    h = 1e-5
    for t in (0.3, 1.7):
        qp, qm = traj.sample(t + h), traj.sample(t - h)
        mid = traj.sample(t)
        assert mid.dq_rad_s[0] == pytest.approx((qp.q_rad[0] - qm.q_rad[0]) / (2 * h), rel=1e-7)
        assert mid.ddq_rad_s2[0] == pytest.approx((qp.dq_rad_s[0] - qm.dq_rad_s[0]) / (2 * h), rel=1e-6)


def test_constructor_checks_lengths() -> None:
    with pytest.raises(ValueError, match="one entry per joint"):
        SineTrajectory(np.array([0.1, 0.2]), np.array([1.0]))


def test_params_validation() -> None:
    with pytest.raises(ValidationError, match="omega_rad_s has 1 entries"):
        TrajectoryParams(amplitude_deg=[20.0, 20.0], omega_rad_s=[1.0])
    with pytest.raises(ValidationError, match="amplitude_deg"):
        TrajectoryParams.model_validate({"amplitude_deg": [200.0, 20.0]})
    with pytest.raises(ValidationError, match="omega_rad_s"):
        TrajectoryParams.model_validate({"omega_rad_s": [0.0, 1.0]})
    with pytest.raises(ValidationError, match="period"):
        TrajectoryParams.model_validate({"period": 3})


def test_approach_blends_from_the_offset_to_the_trajectory_with_exact_derivatives() -> None:
    traj = SineTrajectory.from_params(TrajectoryParams())
    offset = np.radians([30.0, -12.0])
    ap = Approach(offset, speed_rad_s=0.5)
    assert ap.duration_s == pytest.approx(1.875 * math.radians(30.0) / 0.5)
    start = ap.apply(traj.sample(0.0), 0.0)
    assert start.q_rad.tolist() == pytest.approx((traj.sample(0.0).q_rad + offset).tolist(), abs=1e-15)
    assert start.dq_rad_s.tolist() == pytest.approx(traj.sample(0.0).dq_rad_s.tolist(), abs=1e-15)
    end = ap.apply(traj.sample(ap.duration_s), ap.duration_s)
    assert end.q_rad.tolist() == pytest.approx(traj.sample(ap.duration_s).q_rad.tolist(), abs=1e-15)
    assert not ap.active(ap.duration_s) and ap.active(0.0)
    h = 1e-6
    added_speed = []
    for t in np.linspace(0.01, ap.duration_s - 0.01, 37):
        lo, mid, hi = (ap.apply(traj.sample(x), x) for x in (t - h, t, t + h))
        assert mid.dq_rad_s.tolist() == pytest.approx(((hi.q_rad - lo.q_rad) / (2 * h)).tolist(), abs=1e-6)
        assert mid.ddq_rad_s2.tolist() == pytest.approx(
            ((hi.dq_rad_s - lo.dq_rad_s) / (2 * h)).tolist(), abs=1e-5
        )
        added_speed.append(float(np.max(np.abs(mid.dq_rad_s - traj.sample(t).dq_rad_s))))
    assert max(added_speed) <= 0.5 + 1e-9
    assert max(added_speed) > 0.45  # the blend uses the speed it is given, not a timid fraction


def test_a_short_offset_still_blends_over_the_minimum_duration() -> None:
    assert Approach(np.radians([0.6, 0.0]), speed_rad_s=0.5).duration_s == 0.5

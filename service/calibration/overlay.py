"""The calibration's results as a TOML overlay that `extends` the config it was measured with.

Keys are the config's own (`estimator.torsion_zero_rad`, `controller.<law>.friction.*`), so the
overlay is a config: `--config out/calibration.toml` runs with the identified values. The config
has one nominal friction per law, shared by the joints: the overlay writes the mean over the
calibrated joints and says so; each joint's own values are in the comments (and in --json).
"""

from __future__ import annotations

import datetime as _dt
import math
import os
from collections.abc import Sequence
from pathlib import Path

from service.calibration.run import JointResult
from service.config import MrmConfig
from service.controllers import NAMES
from service.controllers.params import FrictionNominal

FRICTION_KEYS = tuple(FrictionNominal.model_fields)  # the config's names, in eq 19's order


def _num(x: float) -> str:
    if not math.isfinite(x):
        raise ValueError(f"refusing to write a non-finite value ({x})")
    return f"{x:.6g}"


def _pooled(values: Sequence[float], sd: Sequence[float]) -> float:
    """One value from several joints' estimates of it, weighted by 1/σ².

    WHY: a joint that stick-slips at low speed gives loose friction estimates (joint 1 of the
    emulated arm: b_f ± 1.2 N·m·s/rad against ± 0.5 on joint 2); an equal-weight mean let its
    worst value move the one nominal every joint's law uses. An estimate without a finite σ (a
    singular fit) counts for nothing; a σ of 0 (f_τ when only the best grid point is inside its
    profile) cannot be weighted, so the finite estimates are then averaged with equal weights.
    """
    finite = [(v, s) for v, s in zip(values, sd, strict=True) if math.isfinite(s)]
    if not finite:
        return sum(values) / len(values)
    if any(s <= 0.0 for _, s in finite):
        return sum(v for v, _ in finite) / len(finite)
    w = [1.0 / (s * s) for _, s in finite]
    return sum(v * wi for (v, _), wi in zip(finite, w, strict=True)) / sum(w)


def friction_values(r: JointResult) -> tuple[float, float, float, float]:
    f = r.friction
    return (f.b_f_nms_per_rad, f.f_c_nm, f.f_s_nm, f.f_tau_s2_per_rad2)


def overlay_text(cfg: MrmConfig, config_path: Path, out: Path, results: Sequence[JointResult]) -> str:
    zeros = cfg.estimator.torsion_zeros_rad(len(cfg.modules))
    for r in results:
        if r.zero_trusted:
            zeros[r.joint] = r.torsion_zero_rad
    extends = os.path.relpath(config_path.resolve(), out.resolve().parent)
    if extends.startswith(".."):  # outside the overlay's directory: an absolute path reads better
        extends = str(config_path.resolve())
    when = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    lines = [
        f"# mrm-hil calibrate, {when}: nodes {', '.join(str(r.node) for r in results)}",
        f'extends = "{extends}"',
        "",
        "[estimator]",
    ]
    for r in results:
        kept = "" if r.zero_trusted else ": NOT written, one load that high is mostly a stiffness error"
        lines.append(
            f"# {r.name} (node {r.node}): torsion zero {r.torsion_zero_rad * 1e6:.1f} ± "
            f"{r.torsion_zero_sd_rad * 1e6:.1f} µrad (was {r.torsion_zero_used_rad * 1e6:.1f}), "
            f"gear torque at the homing pose {r.homing_torque_nm:.2f} N·m{kept}"
        )
    lines.append(f"torsion_zero_rad = [{', '.join(_num(z) for z in zeros)}]")
    stiff = [(r.name, r.k_f0_nm_per_rad) for r in results if r.k_f0_nm_per_rad is not None]
    if stiff:  # identified from several loads; one value for all gears in the config: the mean
        lines.append(f"# k_f0 per joint: {', '.join(f'{name} {_num(k)}' for name, k in stiff)}")
        lines.append(f"k_f0_nm_per_rad = {_num(sum(k for _, k in stiff) / len(stiff))}")
    means = [
        _pooled([friction_values(r)[k] for r in results], [r.friction.sd[k] for r in results])
        for k in range(4)
    ]
    for law in NAMES:
        if "friction" not in type(cfg.controller.params(law)).model_fields:
            continue
        lines += ["", f"[controller.{law}.friction]"]
        if len(results) > 1:
            lines.append(
                "# the config has one nominal friction for all joints: the joints' values weighted by 1/σ²"
            )
        for r in results:
            vals = ", ".join(f"{k} {_num(v)}" for k, v in zip(FRICTION_KEYS, friction_values(r), strict=True))
            lines.append(f"# {r.name}: {vals}")
        lines += [f"{k} = {_num(v)}" for k, v in zip(FRICTION_KEYS, means, strict=True)]
    return "\n".join(lines) + "\n"

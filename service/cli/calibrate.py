"""`mrm-hil calibrate --allow-motion`: torsion zero and friction of each module, as a config overlay.

Start-up as `mrm-hil run` (config → bus → modules and identity → real time), then the daemon's
own loop follows the calibration plan (service/calibration/plan.py) with the chosen law. Any
fault, Ctrl-C or SIGTERM ends the motion the way `run` ends (zero current, DISABLE) and writes
nothing. Exit 0 with the overlay written; 1 when the motion or the bus failed; 2 for bad input.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict
from pathlib import Path

from drivers.bus import open_bus
from drivers.console import console
from drivers.identity import IdentityMismatch
from service.calibration.identify import FrictionFit, SpeedPoint
from service.calibration.overlay import overlay_text
from service.calibration.plan import DEFAULT_SPEEDS_RAD_S, speeds_within
from service.calibration.run import (
    CALIBRATION_DAMPING_PER_CYCLE,
    CalibrationAborted,
    JointResult,
    follow_plan,
    identify,
    limits_rad,
    plan_for,
    start_plan,
)
from service.cli import enter_realtime, with_consoles
from service.config import MrmConfig, load_config
from service.daemon import StopOnSignal, build_loop, check_modules
from service.loop import EnableRefused, LoopEvent
from service.recording import RecordingSink


def main(args: argparse.Namespace) -> int:
    return with_consoles(lambda: _calibrate(args))


def _joints(cfg: MrmConfig, nodes: list[int] | None) -> list[int]:
    by_node = {m.node: j for j, m in enumerate(cfg.modules)}
    unknown = [n for n in nodes or [] if n not in by_node]
    if unknown:
        raise ValueError(f"node(s) {unknown} are not in the config (configured: {sorted(by_node)})")
    return sorted(by_node[n] for n in nodes) if nodes else list(range(len(cfg.modules)))


def _calibrate(args: argparse.Namespace) -> int:
    out, err = console(sys.stdout), console(sys.stderr)
    if args.damping is not None and args.controller != "pd":
        err.print(f"mrm-hil calibrate: --damping is pd's; {args.controller} has its own damping")
        return 2
    # The motions' own damping, whatever the config runs with (its pd default is the paper's, 0):
    # --damping, else a --set of it, else the calibration default. Not part of the overlay, which
    # extends the config file as it is.
    sets = [f"controller.pd.damping_per_cycle={CALIBRATION_DAMPING_PER_CYCLE}", *args.overrides]
    if args.damping is not None:
        sets.append(f"controller.pd.damping_per_cycle={args.damping}")
    cfg = load_config(args.config, sets)
    damping = cfg.controller.pd.damping_per_cycle
    try:
        joints = _joints(cfg, args.node)
        room = [limits_rad(cfg)[j] for j in joints]  # only the joints that move
        speeds = args.speeds or list(speeds_within(DEFAULT_SPEEDS_RAD_S, room))
        if len(speeds) < 5:  # the eq 19 fit needs five; say so before anything moves
            raise ValueError(
                f"the joint limits leave room for {len(speeds)} of the default speeds, the fit needs 5: "
                "name slower ones with --speeds"
            )
        poses = [0.0, *(math.radians(d) for d in args.load_poses_deg or [])]
        plan = plan_for(cfg, joints, speeds, poses, args.sweeps)
    except ValueError as exc:
        err.print(f"mrm-hil calibrate: {exc}")
        return 2
    names = ", ".join(cfg.modules[j].name for j in joints)
    law = f"pd (damping {damping:g} per cycle)" if args.controller == "pd" else args.controller
    what = (
        f"{names}: {len(speeds)} speeds {min(speeds):g}…{max(speeds):g} rad/s"
        + (f" in {args.sweeps} sweeps" if args.sweeps > 1 else "")
        + ", both directions around "
        f"the homing pose, {plan.duration_s:.0f} s of motion under {law}"
    )
    if not args.allow_motion:
        err.print(f"mrm-hil calibrate moves the joints ({what}): run it again with --allow-motion")
        return 2
    warmup_s = cfg.loop.enable_warmup_s
    sink = RecordingSink(round((warmup_s + plan.duration_s + 5.0) / cfg.loop.period_s), len(cfg.modules))
    loop = build_loop(
        cfg,
        open_bus(cfg.bus.to_bus_config()),
        sink=sink,
        controller=args.controller,
        on_event=lambda e: err.print(f"[{e.kind}] {e.message}") if _worth_saying(e) else None,
    )
    try:
        try:
            check_modules(loop, timeout_s=1.5)
            start_plan(loop, plan)
        except (LookupError, IdentityMismatch, EnableRefused) as exc:
            err.print(f"mrm-hil calibrate: {exc}")
            return 1
        out.print(f"mrm-hil calibrate: {what}")
        rt = cfg.realtime
        enter_realtime(
            "mrm-hil calibrate",
            args.rt_priority,
            rt.daemon_priority,
            rt.lock_memory,
            rt.chain_cpu,
            side="host",
        )
        with StopOnSignal(loop):
            follow_plan(loop, plan, sink)
    except CalibrationAborted as exc:
        err.print(f"mrm-hil calibrate: aborted, nothing written: {exc}")
        return 1
    finally:
        loop.shutdown()
        loop.bus.bus.shutdown()
    try:
        results = identify(cfg, plan, sink, joints)
    except ValueError as exc:
        err.print(f"mrm-hil calibrate: the data do not identify the model: {exc}")
        return 1
    for r in results:
        out.print(_table(r))
        stuck = [p for p in r.points if p.stick_slipped]
        if stuck:
            err.print(_stick_slip_hint(r, stuck, damping if args.controller == "pd" else None))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(overlay_text(cfg, args.config, args.out, results), encoding="utf-8")
    out.print(f"overlay: {args.out} (use it with --config {args.out})")
    plots = _plots(results, args.plots or args.out.parent)
    if plots:
        out.print("plots: " + ", ".join(str(p) for p in plots))
    if args.json is not None:
        rows = [_as_json(r) for r in results]
        args.json.write_text(json.dumps(rows, indent=1, allow_nan=False), encoding="utf-8")
    return 0


def _speeds_and_sweeps(points: list[SpeedPoint]) -> str:
    sweeps = len({p.sweep for p in points})
    if sweeps == 1:
        return f"{len(points)} speeds"
    return f"{len(points) // sweeps} speeds × {sweeps} sweeps (each sweep's own fit)"


def _stick_slip_hint(r: JointResult, stuck: list[SpeedPoint], damping: float | None) -> str:
    worst: dict[float, list[float]] = {}  # per commanded speed: the sweeps' stuck shares
    for p in stuck:
        worst.setdefault(round(p.speed_rad_s, 3), []).append(p.stuck_share)
    where = ", ".join(
        f"{v:.3g} ({100 * max(s):.0f} %" + (f", {len(s)} sweeps)" if len(s) > 1 else ")")
        for v, s in sorted(worst.items())
    )
    cure = (
        f"raise --damping (now {damping:g}; lower it instead if the joint rings at every speed)"
        if damping is not None
        else "calibrate under pd (the default) with --damping"
    )
    return (
        f"mrm-hil calibrate: warning: {r.name} stuck for part of its passes at {where} rad/s (share of "
        f"the time at rest): there its friction reads below eq 19 and the fit is off; {cure}"
    )


def _worth_saying(event: LoopEvent) -> bool:
    return event.kind.value in ("fault", "warning")


def _fit_label(f: FrictionFit) -> str:
    return (
        f"eq 19 fit: b_f {f.b_f_nms_per_rad:.3g}, f_c {f.f_c_nm:.3g}, f_s {f.f_s_nm:.3g}, "
        f"f_τ {f.f_tau_s2_per_rad2:.3g}"
    )


def _table(r: JointResult) -> str:
    f, sd = r.friction, r.friction.sd
    rows = [
        f"{r.name} (node {r.node})",
        f"  torsion_zero_rad   {r.torsion_zero_rad:+.4e} ± {r.torsion_zero_sd_rad:.1e}  "
        f"(was {r.torsion_zero_used_rad:+.4e}; gear torque at the homing pose "
        f"{', '.join(f'{x:.2f}' for x in r.loads_nm)} N·m)"
        + (
            ""
            if r.zero_trusted
            else "\n                     not written: at that load it is mostly the stiffness model's error"
            " (--load-poses on an arm where the load changes)"
        ),
        "  k_f0_nm_per_rad    "
        + (
            f"{r.k_f0_nm_per_rad:10.5g}"
            if r.k_f0_nm_per_rad is not None
            else "not identified (one load at the homing pose: the zero absorbs a stiffness error there)"
        ),
        f"  b_f_nms_per_rad    {f.b_f_nms_per_rad:10.4g} ± {sd[0]:.2g}",
        f"  f_c_nm             {f.f_c_nm:10.4g} ± {sd[1]:.2g}",
        f"  f_s_nm             {f.f_s_nm:10.4g} ± {sd[2]:.2g}",
        f"  f_tau_s2_per_rad2  {f.f_tau_s2_per_rad2:10.4g} ± {sd[3]:.2g}",
        f"  fit rms residual   {f.rms_residual_nm:.3g} N·m over {_speeds_and_sweeps(r.points)}",
    ]
    return "\n".join(rows)


def _plots(results: list[JointResult], directory: Path) -> list[Path]:
    try:
        from dashboards.calibration_plot import plot_friction
    except ImportError as exc:  # matplotlib is in the dashboard extra
        console(sys.stderr).print(f"mrm-hil calibrate: no plots ({exc}; pip install '.[dashboard]')")
        return []
    return [
        plot_friction(
            directory / f"calibration-{r.name}.png",
            f"{r.name} (node {r.node}): friction vs velocity",
            [p.speed_rad_s for p in r.points],
            [p.friction_nm for p in r.points],
            [p.friction_sd_nm for p in r.points],
            r.friction,
            _fit_label(r.friction),
        )
        for r in results
    ]


def _as_json(r: JointResult) -> object:
    return _finite(asdict(r))


def _finite(v: object) -> object:
    """NaN and ±inf (a speed without a residual, an uncertainty with no degrees of freedom) → null."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite(x) for x in v]
    return v

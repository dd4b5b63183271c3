"""Entity paths, series styling and the Rerun blueprint: one place decides what goes where on screen.

WHY in code: the layout is part of the product ("see what the paper's figures show at a glance")
and must be reproducible for every user and for the browser test, not hand-arranged per session.
Layout per robot: one column per joint (angle desired vs actual, tracking error, torques, current,
then a panel per network of the running law: Ŵ_z, Ŵ_d for rbf_robust) and a side column with the
3D arm, loop statistics and the events log. The law's per-joint signals (robust, adaptive, NN
terms) are drawn with the motor-side torque command; what they are comes from the telemetry
(`TelemetryBatch.signal_layout`), so a new law's signals appear without an edit here.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import rerun as rr
import rerun.blueprint as rrb

TIMELINE_WALL = "time"  # wall-clock timestamp, anchored per daemon run (monotonic across restarts)
TIMELINE_T = "t_s"  # controller time of the cycle (restarts at 0 with the daemon)
TIMELINE_SEQ = "seq"  # cycle counter (restarts with the daemon)
LIVE_WINDOW_S = 10.0

RGB = tuple[int, int, int]
DESIRED: RGB = (255, 153, 0)  # orange
ACTUAL: RGB = (0, 170, 255)  # sky blue
ERROR: RGB = (235, 50, 50)
ROBUST: RGB = (200, 80, 220)
ADAPTIVE: RGB = (60, 200, 90)
CURRENT: RGB = (60, 200, 90)
LINK: RGB = (150, 160, 175)  # arm links (grey-blue)
NODE_COLORS: tuple[RGB, ...] = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189))
SIGNAL_COLORS: tuple[RGB, ...] = (ROBUST, ADAPTIVE, (230, 190, 30), (120, 120, 240), (240, 120, 170))
SignalLayout = tuple[tuple[str, str, int], ...]  # (name, label, nodes; 0 = one value per joint)


@dataclass(frozen=True, slots=True)
class Series:
    """One multi-series entity: its path suffix, series names and colours (index = column)."""

    suffix: str
    names: tuple[str, ...]
    colors: tuple[RGB, ...]


def joint_series(signals: SignalLayout) -> dict[str, Series]:
    """Per-joint entities keyed by role; a network signal's role is its name."""
    per_joint = [(name, label) for name, label, nodes in signals if nodes == 0]
    series = {
        "angle": Series("angle_deg", ("q_d desired (deg)", "q actual (deg)"), (DESIRED, ACTUAL)),
        "error": Series("error_deg", ("e tracking error (deg)",), (ERROR,)),
        "torque_motor": Series(
            "torque_motor_nm",
            ("τ command (N·m)", *(label for _, label in per_joint)),
            (ACTUAL, *(SIGNAL_COLORS[k % len(SIGNAL_COLORS)] for k in range(len(per_joint)))),
        ),
        "torque_link": Series("torque_link_nm", ("τ̂ estimated, link side (N·m)",), (DESIRED,)),
        "current": Series("current_a", ("current command (A)",), (CURRENT,)),
    }
    for name, _label, nodes in signals:
        if nodes:
            series[name] = Series(
                name,
                tuple(f"{name} node {k + 1}" for k in range(nodes)),
                tuple(NODE_COLORS[k % len(NODE_COLORS)] for k in range(nodes)),
            )
    return series


LOOP_SERIES: dict[str, Series] = {
    "period": Series("period_ms", ("period (ms)",), (ACTUAL,)),
    "latency": Series("compute_latency_ms", ("compute latency (ms)",), (DESIRED,)),
    "misses": Series("deadline_misses", ("deadline misses (cumulative)",), (ERROR,)),
    "enabled": Series("enabled", ("enabled (0/1)",), (ADAPTIVE,)),
    "dropped": Series("dropped_total", ("publisher drops (cumulative)",), (ROBUST,)),
}


def joint_path(robot: str, joint: str) -> str:
    return f"/{robot}/joints/{joint}"


def loop_path(robot: str) -> str:
    return f"/{robot}/loop"


def events_path(robot: str) -> str:
    return f"/{robot}/events"


def arm_path(robot: str) -> str:
    return f"/{robot}/arm"


def series_style(series: Series) -> rr.SeriesLines:
    """The static styling archetype logged once per entity (names in the legend, fixed colours)."""
    return rr.SeriesLines(names=list(series.names), colors=[list(c) for c in series.colors])


def _live_range() -> rrb.VisibleTimeRange:
    # Live plots scroll: the last LIVE_WINDOW_S seconds up to the time cursor.
    return rrb.VisibleTimeRange(
        TIMELINE_WALL,
        start=rrb.TimeRangeBoundary.cursor_relative(seconds=-LIVE_WINDOW_S),
        end=rrb.TimeRangeBoundary.cursor_relative(),
    )


def _plot(origin: str, name: str, live: bool) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(
        origin=origin,
        name=name,
        plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.LeftTop),
        time_ranges=[_live_range()] if live else None,
    )


def joint_column(robot: str, joint: str, signals: SignalLayout, *, live: bool = True) -> rrb.Vertical:
    """The per-joint panel stack, top to bottom in the order an operator reads it."""
    base = joint_path(robot, joint)
    s = joint_series(signals)
    titles = {
        "angle": f"{joint}: angle desired vs actual",
        "error": f"{joint}: tracking error",
        "torque_motor": f"{joint}: torque command (motor side)",
        "torque_link": f"{joint}: estimated joint torque",
        "current": f"{joint}: current command",
    }
    titles.update({name: f"{joint}: {label}" for name, label, nodes in signals if nodes})
    views = [_plot(f"{base}/{s[k].suffix}", titles[k], live) for k in titles]
    shares = [2, 1.5, 1.5, 1, 1] + [1] * (len(titles) - 5)
    return rrb.Vertical(*views, row_shares=shares, name=joint)


def robot_layout(
    robot: str, joint_names: Sequence[str], signals: SignalLayout, *, live: bool = True
) -> rrb.Horizontal:
    """One robot: a column per joint plus the side column (3D arm, loop stats, events)."""
    loop = loop_path(robot)
    side = rrb.Vertical(
        rrb.Spatial3DView(
            origin=arm_path(robot),
            name=f"{robot}: arm",
            # Side view of the x-z plane the paper's arm moves in (URDF base frame, z up).
            eye_controls=rrb.EyeControls3D(
                kind=rrb.Eye3DKind.Orbital,
                position=[0.25, -0.9, 0.15],
                look_target=[0.25, 0.0, 0.05],
                eye_up=[0.0, 0.0, 1.0],
            ),
        ),
        _plot(f"{loop}/{LOOP_SERIES['period'].suffix}", f"{robot}: loop period", live),
        _plot(f"{loop}/{LOOP_SERIES['latency'].suffix}", f"{robot}: compute latency", live),
        rrb.TimeSeriesView(
            origin=loop,
            contents=[
                f"{loop}/{LOOP_SERIES['misses'].suffix}",
                f"{loop}/{LOOP_SERIES['dropped'].suffix}",
                f"{loop}/{LOOP_SERIES['enabled'].suffix}",
            ],
            name=f"{robot}: misses, drops, enabled",
        ),
        rrb.TextLogView(origin=events_path(robot), name=f"{robot}: events"),
        row_shares=[2, 1, 1, 1, 1.5],
        name=f"{robot}: overview",
    )
    cols = [joint_column(robot, j, signals, live=live) for j in joint_names]
    return rrb.Horizontal(*cols, side, column_shares=[3] * len(cols) + [2], name=robot)


def build_blueprint(
    robots: Mapping[str, tuple[Sequence[str], SignalLayout]], *, live: bool = True
) -> rrb.Blueprint:
    """robots: name -> (joint names, the law's signals). Several robots become tabs."""
    layouts = [robot_layout(r, j, n, live=live) for r, (j, n) in sorted(robots.items())]
    if not layouts:
        body: rrb.Container | rrb.View = rrb.TextLogView(origin="/", name="waiting for telemetry")
    elif len(layouts) == 1:
        body = layouts[0]
    else:
        body = rrb.Tabs(*layouts)
    return rrb.Blueprint(
        body,
        rrb.TimePanel(timeline=TIMELINE_WALL, state="collapsed", play_state="following"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        collapse_panels=False,
    )

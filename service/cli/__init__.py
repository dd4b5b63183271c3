"""`mrm-hil`: the composition root.

The only code allowed to reach across packages (emulator + daemon in one process,
dashboard bridge). Subcommands import lazily so `mrm-hil run` on a real robot never
imports pybullet or rerun. Config errors exit 2 with one clear message.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from drivers.protocol import TimeSource
from service.controllers import NAMES as CONTROLLERS

if TYPE_CHECKING:
    from service.rtsched import Side

DEFAULT_CONFIG = Path("config/mrm2.toml")

Handler = Callable[[argparse.Namespace], int]
SERVERS = frozenset({"bus", "emulate", "run", "dashboard"})  # long-running: output must never block them


def _add_config(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="TOML file (default: %(default)s)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value, e.g. --set loop.rate_hz=500 (repeatable)",
    )


def _positive_seconds(text: str) -> float:
    import math

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text} is not a positive, finite number of seconds")
    return value


def _int_in(low: int, high: int | None, what: str) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number of {what}") from None
        if value < low or (high is not None and value > high):
            raise argparse.ArgumentTypeError(
                f"{value} is not in {low}..{'' if high is None else high} {what}"
            )
        return value

    return parse


_port = _int_in(1, 65535, "(TCP port)")
_byte_count = _int_in(0, None, "bytes")
_count = _int_in(1, None, "")


def _bus_log_path(text: str) -> Path:
    """A file to write the traffic log to: a known format, in a directory that exists."""
    path = Path(text)
    if path.suffix.lower() not in (".log", ".blf", ".asc"):
        raise argparse.ArgumentTypeError(
            f"{text}: the format comes from the suffix: .log (candump), .blf or .asc"
        )
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a directory; name a file in it")
    if not path.resolve().parent.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: directory {path.resolve().parent} does not exist")
    return path


def _node_list(text: str) -> list[int]:
    try:
        nodes = [int(n) for n in text.split(",") if n.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: node IDs separated by commas, e.g. 1,2") from None
    if not nodes:
        raise argparse.ArgumentTypeError("an empty node list would emulate nothing")
    return nodes


def _numbers(text: str, unit: str, ok: Callable[[float], bool], need: str, at_least: int = 1) -> list[float]:
    """A comma-separated list of numbers, each passing `ok`; ArgumentTypeError saying `need`."""
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: {unit} separated by commas") from None
    if len(values) < at_least or not all(ok(v) for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: {need}")
    return values


def _speed_list(text: str) -> list[float]:
    import math

    return _numbers(text, "speeds in rad/s", lambda v: math.isfinite(v) and 0.0 < v <= 2.0,
                    "at least 5 speeds, each in (0, 2] rad/s", at_least=5)  # fmt: skip


def _degree_list(text: str) -> list[float]:
    import math

    return _numbers(text, "angles in degrees", lambda a: math.isfinite(a) and a != 0.0 and abs(a) <= 180.0,
                    "non-zero angles within ±180°")  # fmt: skip


def _damping(text: str) -> float:
    import math

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(value) and 0.0 <= value < 1.0):
        raise argparse.ArgumentTypeError(f"{text}: the share removed per cycle is in [0, 1)")
    return value


def _existing_file(text: str) -> Path:
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{text}: no such file")
    return path


def _rt_priority(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a priority 0..99") from None
    if not 0 <= value <= 99:
        raise argparse.ArgumentTypeError(f"{value} is not in 0..99")
    return value


def enter_realtime(
    prog: str,
    requested: int | None,
    configured: int,
    lock_memory: bool,
    chain_cpu: int | str,
    *,
    side: Side,
) -> bool:
    """Real-time scheduling for this process's 1 kHz thread, as `--rt-priority` or the config asks.

    Under SCHED_FIFO the thread also moves to the chain's CPU (`realtime.chain_cpu`; with 'host',
    only the host's `side`, run and bus, and emulate stays free); under the
    normal scheduler it stays free (three normal processes on one CPU would queue behind anything).
    Prints once what it got (or what the normal scheduler costs and how to grant real time);
    returns whether SCHED_FIFO is on, so the caller's clock never busy-waits under it.
    """
    from drivers.console import console
    from service.rtsched import enter_realtime as enter
    from service.rtsched import pin_side

    priority = configured if requested is None else requested
    state = enter(priority, lock=lock_memory)
    pinned = pin_side(chain_cpu, side) if state.fifo else ""
    if priority:
        console(sys.stdout if state.fifo else sys.stderr).print(f"{prog}: {state.message}{pinned}")
    return state.fifo


def _add_rt(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--rt-priority",
        type=_rt_priority,
        default=None,
        metavar="N",
        help="SCHED_FIFO priority 1..99 for the 1 kHz thread (default: the config's [realtime]; "
        "needs root, CAP_SYS_NICE or an rtprio limit, else the normal scheduler, said once); 0 = normal",
    )


def _add_faults(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--fault",
        dest="faults",
        action="append",
        default=[],
        metavar="KIND:node=N,...",
        help="inject a fault in the emulator (repeatable), e.g. drop_feedback:node=2,at=1.0,duration=0.005; "
        "kinds: drop_feedback, delay_feedback (delay=S), unplug, encoder_jump (counts=N), encoder_stuck, "
        "overtemperature, wrong_identity (gear_ratio=G); times in simulated seconds",
    )


# optional dependency → the extra that installs it (pyproject.toml)
EXTRAS = {
    "pybullet": "sim",
    "numba": "sim",
    "rerun": "dashboard",
    "matplotlib": "dashboard",
    "distributed": "cluster",
}


def with_consoles(body: Callable[[], int]) -> int:
    """Run a command's body, then flush and close the stdout/stderr consoles it printed through."""
    from drivers.console import console

    out, err = console(sys.stdout), console(sys.stderr)
    try:
        return body()
    finally:
        out.close()
        err.close()


def _lazy(module: str, func: str) -> Handler:
    def run(args: argparse.Namespace) -> int:
        import importlib

        try:
            handler: Handler = getattr(importlib.import_module(module), func)
            return handler(args)
        except ModuleNotFoundError as exc:
            top = (exc.name or "").split(".")[0]
            if top not in EXTRAS:
                raise
            print(
                f"mrm-hil {args.command}: needs {top}, an optional dependency: "
                f"pip install 'mrm-hil[{EXTRAS[top]}]' (make install has every extra)",
                file=sys.stderr,
            )
            return 1

    return run


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mrm-hil", description=__doc__.splitlines()[0] if __doc__ else None)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("bus", help="run the userspace CAN bus (socketcand protocol on 127.0.0.1)")
    _add_rt(p)
    _add_config(p)
    p.add_argument("--host", help="override bus.host (default 127.0.0.1)")
    p.add_argument("--port", type=_port, help="override bus.port")
    p.add_argument("--channel", help="override bus.channel")
    p.add_argument("--bitrate", type=_count, help="override bus.bitrate_bps (for the bus-load figure)")
    p.add_argument(
        "--join",
        default="user",
        metavar="WHO",
        help="who may join: user (this user's processes, and root; default), group:NAME, or anyone",
    )
    p.add_argument(
        "--allow-remote",
        action="store_true",
        help="allow a --host that is not loopback (the bus then has no authentication; a warning is printed)",
    )
    p.add_argument(
        "--status-interval", type=_positive_seconds, default=1.0, metavar="S", help="status line period (1 s)"
    )
    p.set_defaults(handler=_lazy("service.cli.bus", "main"))

    p = sub.add_parser("emulate", help="run the module emulator (firmware twins + pybullet arm) on a bus")
    _add_faults(p)
    _add_rt(p)
    _add_config(p)
    p.add_argument(
        "--bus", dest="bus_interface", help="override bus.interface (socketcand, virtual, socketcan)"
    )
    p.add_argument(
        "--time",
        dest="time_source",
        choices=[t.value for t in TimeSource],
        help="override emulator.time_source",
    )
    p.add_argument(
        "--nodes",
        type=_node_list,
        default=None,
        metavar="N,M",
        help="emulate only these configured nodes (emulator.nodes), e.g. beside a real module",
    )
    p.add_argument(
        "--duration", type=_positive_seconds, default=None, help="stop after this many wall seconds"
    )
    p.add_argument(
        "--serve-bus",
        action="store_true",
        help="also serve the userspace bus (as `mrm-hil bus` would, on the config's [bus]): the hub and "
        "the modules in one process, two processes in the chain instead of three; wall time",
    )
    p.add_argument(
        "--status-interval",
        type=_positive_seconds,
        default=None,
        metavar="S",
        help="with --serve-bus: the hub's status line period (1 s)",
    )
    p.set_defaults(handler=_lazy("service.cli.emulate", "main"))

    p = sub.add_parser("run", help="run the control daemon on the configured bus")
    _add_rt(p)
    _add_config(p)
    p.add_argument("--enable", action="store_true", help="enable the modules at start (never implicit)")
    p.add_argument("--duration", type=_positive_seconds, default=None, help="stop after this many seconds")
    p.add_argument("--controller", choices=CONTROLLERS, default=None)
    p.add_argument(
        "--telemetry", action="store_true", help="publish telemetry over Zenoh (telemetry.enabled)"
    )
    p.add_argument(
        "--bus-log",
        type=_bus_log_path,
        default=None,
        help="log every frame sent and every frame of the protocol received (.log candump, .blf, .asc)",
    )
    p.add_argument("--bus-log-max-bytes", type=_byte_count, default=0, help="rotate the bus log at this size")
    p.set_defaults(handler=_lazy("service.cli.run", "main"))

    p = sub.add_parser("sim", help="emulator + daemon in one process on the in-process virtual bus")
    _add_faults(p)
    _add_config(p)
    p.add_argument("--controller", choices=CONTROLLERS, default=None)
    p.add_argument(
        "--duration", type=_positive_seconds, default=36.0, help="simulated seconds (default: %(default)s)"
    )
    p.add_argument("--realtime", action="store_true", help="wall-clock time instead of lockstep")
    p.add_argument("--telemetry", action="store_true", help="publish telemetry over Zenoh")
    p.set_defaults(handler=_lazy("service.cli.sim", "main"))

    p = sub.add_parser("experiment", help="run rbf_robust, robust and pd on the same trajectory and seed")
    _add_config(p)
    p.add_argument("--out", type=Path, default=Path("out/experiment"))
    p.add_argument(
        "--duration",
        type=_positive_seconds,
        default=None,
        help="simulated seconds (default: one joint-1 period)",
    )
    p.add_argument("--controllers", default=",".join(CONTROLLERS), help="comma separated (default: all)")
    p.add_argument(
        "--jobs",
        type=_count,
        default=None,
        metavar="N",
        help="processes (default: one per controller, ≤ 2 × CPUs)",
    )
    p.add_argument("--no-report", action="store_true", help="skip the PNG figures")
    p.set_defaults(handler=_lazy("service.cli.experiment", "main"))

    p = sub.add_parser("scan", help="find the joint modules on the bus (IDENTIFY; never enables anything)")
    _add_config(p)
    p.add_argument(
        "--window", type=_positive_seconds, default=1.2, metavar="S", help="listen this long (1.2 s)"
    )
    p.add_argument("--toml", action="store_true", help="also print [[modules]] blocks for a config")
    p.set_defaults(handler=_lazy("service.cli.scan", "main"))

    p = sub.add_parser(
        "check-module",
        help="the protocol as a test suite against one module on the bus (PASS/FAIL per clause)",
    )
    _add_config(p)
    p.add_argument("--node", type=int, required=True, metavar="N", help="the module's node ID (1..127)")
    p.add_argument(
        "--allow-motion",
        action="store_true",
        help="also the checks that enable the module, with currents of 2%% of its limit (the joint may "
        "still move under gravity: support the link or use a test bench); it is always left DISABLED",
    )
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="write the results as JSON")
    p.add_argument(
        "--fast",
        action="store_true",
        help="send each SYNC as soon as the last one was answered (an emulator in sync time only; "
        "a real module needs SYNCs paced in real time, the default)",
    )
    _add_rt(p)
    p.set_defaults(handler=_lazy("service.cli.check_module", "main"))

    p = sub.add_parser(
        "calibrate",
        help="identify each module's torsion zero and friction (eq 19) from motions: a config overlay",
    )
    _add_rt(p)
    _add_config(p)
    p.add_argument(
        "--node", type=_node_list, default=None, metavar="N,M", help="the modules to calibrate (default: all)"
    )
    p.add_argument(
        "--allow-motion",
        action="store_true",
        help="required: each joint moves at constant speeds in both directions around the homing "
        "pose (q = 0), inside its configured limits, the others holding the homing pose",
    )
    p.add_argument(
        "--out", type=Path, default=Path("out/calibration.toml"), help="the overlay (extends the config)"
    )
    p.add_argument("--plots", type=Path, default=None, metavar="DIR", help="PNGs (default: beside --out)")
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="every figure as JSON")
    p.add_argument(
        "--controller",
        choices=CONTROLLERS,
        default="pd",
        help="the law that drives the motions (default pd: the robust laws' switching terms put "
        "more current ripple into the measurement than friction itself)",
    )
    p.add_argument(
        "--damping",
        type=_damping,
        default=None,
        metavar="G",
        help="pd's extra velocity feedback for the motions, as the share of the rotor's speed error "
        "removed per cycle, 0 ≤ G < 1 (default 0.35: no stick-slip on the emulated joints)",
    )
    p.add_argument(
        "--sweeps",
        type=_int_in(1, 20, "sweeps"),
        default=4,
        metavar="N",
        help="speed sweeps per joint, alternately up and down, each fitted on its own and the "
        "parameters averaged (default 4, about 35 s of motion per joint and sweep): a friction that "
        "drifts during the run averages down; 1 is a quick snapshot",
    )
    p.add_argument(
        "--speeds",
        type=_speed_list,
        default=None,
        metavar="V1,V2,…",
        help="pass speeds in rad/s, at least 5 (default 0.02 … 1, those the joints' limits leave room for)",
    )
    p.add_argument(
        "--load-poses",
        dest="load_poses_deg",
        type=_degree_list,
        default=None,
        metavar="A1,A2",
        help="angles (deg) the other joints also hold for one more pair of passes each, where that "
        "changes the gear's load at the homing pose by ≥ 1 N·m: then k_f0 is identified beside the zero "
        "(write --load-poses=-30,30 when the first is negative)",
    )
    p.set_defaults(handler=_lazy("service.cli.calibrate", "main"))

    p = sub.add_parser("sweep", help="the experiment over a grid of config values: table, plots, resumable")
    _add_config(p)
    p.add_argument(
        "--grid", action="append", default=[], metavar="KEY=V1,V2,…", help="a swept dotted key (repeatable)"
    )
    p.add_argument(
        "--controllers", default="rbf_robust,robust", help="comma separated (default: %(default)s)"
    )
    p.add_argument(
        "--duration", type=_positive_seconds, default=None, help="simulated s (default: one period)"
    )
    p.add_argument("--sample", type=_count, default=None, metavar="N", help="N random points of the grid")
    p.add_argument("--seed", type=int, default=0, help="for --sample")
    p.add_argument("--jobs", type=_count, default=None, metavar="N", help="local processes (default: CPUs)")
    p.add_argument("--dask", default=None, metavar="ADDRESS", help="run on this Dask scheduler instead")
    p.add_argument("--out", type=Path, default=Path("out/sweep"))
    p.set_defaults(handler=_lazy("service.cli.sweep", "main"))

    p = sub.add_parser("demo", help="the full demo: the paper's 36 s experiment, report and .rrd")
    _add_config(p)
    p.add_argument("--out", type=Path, default=Path("out/demo"))
    p.set_defaults(handler=_lazy("service.cli.demo", "main"))

    p = sub.add_parser(
        "protocol-demo", help="hub + emulated twins + a host in another process, ≥ 10,000 cycles"
    )
    p.add_argument("--cycles", type=_count, default=10_000)
    p.add_argument("--modules", type=_count, default=2)
    p.add_argument("--log", type=Path, default=Path("out/protocol-demo/candump.log"))
    p.set_defaults(handler=_lazy("service.cli.protocol_demo", "main"))

    p = sub.add_parser(
        "replay", help="feed a recorded bus log back through estimator and controller, offline"
    )
    p.add_argument("log", type=Path, help="traffic log (.log/.blf/.asc); a rotated set by its base name")
    _add_config(p)
    p.add_argument("--controller", choices=CONTROLLERS, default=None)
    p.add_argument("--out", type=Path, default=None, metavar="FILE.npz", help="write the per-cycle arrays")
    p.set_defaults(handler=_lazy("service.cli.replay", "main"))

    p = sub.add_parser("doctor", help="measure this machine for real-time HIL (exit 0: it can hold the rate)")
    _add_rt(p)
    _add_config(p)
    p.add_argument(
        "--seconds", type=_positive_seconds, default=10.0, help="floor measurement, both schedulers"
    )
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the facts and verdict")
    p.add_argument("--floor-only", type=_positive_seconds, default=None, help=argparse.SUPPRESS)
    p.set_defaults(handler=_lazy("service.cli.doctor", "main"))

    p = sub.add_parser("ctl", help="send a command to a running daemon over Zenoh")
    p.add_argument(
        "verb", choices=["enable", "disable", "estop", "clear", "trajectory", "controller", "status"]
    )
    p.add_argument("payload", nargs="?", default=None, help="JSON payload (trajectory, controller)")
    p.add_argument("--robot", default="mrm2")
    p.add_argument("--zenoh", type=_existing_file, default=Path("config/zenoh/client-loopback.json5"))
    p.add_argument("--timeout", type=_positive_seconds, default=2.0)
    p.set_defaults(handler=_lazy("service.cli.ctl", "main"))

    p = sub.add_parser(
        "dashboard", help="Zenoh telemetry → Rerun (viewer, --web on 127.0.0.1, or --save FILE.rrd)"
    )
    try:
        from dashboards.main import add_dashboard_args

        add_dashboard_args(p)
    except ImportError:  # pragma: no cover - dashboards not installed
        pass
    p.set_defaults(handler=_lazy("service.cli.dashboard", "main"))

    p = sub.add_parser("report", help="paper figures 2-9 (PNG) and summary.md from an experiment directory")
    p.add_argument("dir", type=Path)
    p.set_defaults(handler=_lazy("service.cli.dashboard", "report"))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from service.rtsched import disable_transparent_huge_pages

    disable_transparent_huge_pages()  # inherited: the telemetry publisher, the demo's processes
    if args.command in SERVERS:
        from drivers.console import protect_std_streams

        protect_std_streams()  # a full or closed stdout/stderr never blocks or kills a server
    from drivers.bus import BusOpenError
    from drivers.tomlconf import EXIT_CONFIG_ERROR, ConfigError

    try:
        code: int = args.handler(args)
    except ConfigError as exc:
        print(f"mrm-hil: {exc}", file=sys.stderr)
        return EXIT_CONFIG_ERROR
    except BusOpenError as exc:
        print(f"mrm-hil: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

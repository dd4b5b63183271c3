"""Entry points the `mrm-hil dashboard` and `mrm-hil report` subcommands call.

WHY a separate module: the CLI (composition root) imports this lazily, so `mrm-hil run` never
loads rerun or matplotlib. Order matters in `run_dashboard`: viewer processes first, then the
recording, then Zenoh (neither library tolerates a fork after it is set up).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
import uuid
from pathlib import Path
from types import FrameType

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_URDF = Path("config/urdf/mrm2.urdf")


def add_dashboard_args(parser: argparse.ArgumentParser) -> None:
    """Options of `mrm-hil dashboard`."""
    parser.add_argument("--robot", default="*", help="robot name to show; '*' (default) = every robot")
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"Zenoh endpoint of the daemon (repeatable; default {DEFAULT_CONNECT})",
    )
    parser.add_argument(
        "--zenoh-config", type=Path, help="Zenoh JSON5 file (multicast scouting is forced off)"
    )
    parser.add_argument(
        "--web", action="store_true", help="serve the web viewer on 127.0.0.1 and print its URL"
    )
    parser.add_argument("--save", type=Path, metavar="FILE.rrd", help="also record to this .rrd file")
    parser.add_argument("--no-viewer", action="store_true", help="no viewer at all (e.g. only --save)")
    parser.add_argument(
        "--save-segment-min",
        type=float,
        default=10.0,
        metavar="MIN",
        help="with --save and no viewer: start FILE.001.rrd, FILE.002.rrd ... every MIN minutes, one "
        "recording id, so `rerun FILE*.rrd` is one timeline (bounds memory; 0 = a single file)",
    )
    parser.add_argument(
        "--grpc-port", type=int, default=9876, help="Rerun gRPC port on 127.0.0.1 (default 9876)"
    )
    parser.add_argument(
        "--web-port", type=int, default=9090, help="web viewer HTTP port on 127.0.0.1 (default 9090)"
    )
    parser.add_argument(
        "--urdf", type=Path, default=DEFAULT_URDF, help="URDF for the 3D arm (default %(default)s)"
    )
    parser.add_argument("--arm-hz", type=float, default=30.0, help="3D arm update rate, Hz (default 30)")
    parser.add_argument(
        "--flush-ms",
        type=float,
        default=None,
        help="batch period of Rerun writes, ms (default 100; 250 with --web: it ingests big chunks better)",
    )
    parser.add_argument(
        "--duration", type=float, default=0.0, help="stop after this many seconds (0 = until signal)"
    )
    parser.add_argument(
        "--progress", action="store_true", help="print 'progress samples=N ...' lines on stdout"
    )


def _resolve_urdf(path: Path) -> Path | None:
    for p in (path, REPO_ROOT / path):
        if p.is_file():
            return p
    print(f"dashboard: URDF {path} not found: no 3D arm", file=sys.stderr)
    return None


class _Segments:
    """When the next .rrd segment is due, and its name.

    WHY: rerun-sdk 0.41 keeps memory per RecordingStream that grows with everything logged to it
    (≈ 1 GB/h at 1 kHz here, also with a bare FileSink: upstream rerun-io/rerun#12623); a fresh
    stream per segment releases it. The segments share one recording id.
    """

    def __init__(self, save: Path | None, minutes: float) -> None:
        self.save = save
        self.period_s = minutes * 60.0
        self.index = 0
        self.started = time.monotonic()

    def due(self) -> bool:
        if self.save is None or self.period_s <= 0:
            return False
        return time.monotonic() - self.started >= self.period_s

    def stale(self) -> list[Path]:
        """Segments of an earlier run beside FILE.rrd (`rerun FILE*.rrd` would mix them in)."""
        if self.save is None:
            return []
        return sorted(self.save.parent.glob(f"{self.save.stem}.[0-9][0-9][0-9]{self.save.suffix}"))

    def next_path(self) -> Path:
        assert self.save is not None
        self.index += 1
        self.started = time.monotonic()
        return self.save.with_name(f"{self.save.stem}.{self.index:03d}{self.save.suffix}")


def run_dashboard(args: argparse.Namespace) -> int:
    """Subscribe to telemetry and log it to Rerun until SIGTERM/SIGINT (or --duration)."""
    import rerun as rr
    import zenoh

    from dashboards import sinks
    from dashboards.bridge import Bridge, BridgeStats, ZenohFeed, run_loop, zenoh_config
    from service.telemetry.session import UnsafeZenohConfig

    try:  # before anything starts: a config that would listen beyond loopback is refused, as in `run`
        conf = zenoh_config(args.connect or [DEFAULT_CONNECT], config_file=args.zenoh_config)
    except (UnsafeZenohConfig, zenoh.ZError) as exc:
        print(f"dashboard: {args.zenoh_config or '--connect'}: {exc}", file=sys.stderr, flush=True)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    plan = sinks.plan_sinks(
        web=args.web,
        save=args.save,
        no_viewer=args.no_viewer,
        grpc_port=args.grpc_port,
        web_port=args.web_port,
    )
    opened = sinks.start(plan)
    recording_id = uuid.uuid4()
    rec = rr.RecordingStream("mrm-hil", recording_id=recording_id)
    opened.attach(rec)
    segments = _Segments(plan.save, args.save_segment_min if plan.viewer == "none" else 0.0)
    if stale := segments.stale():
        print(
            f"dashboard: warning: older segments {', '.join(p.name for p in stale)} are not this run's",
            flush=True,
        )
    flush_s = (args.flush_ms if args.flush_ms is not None else (250.0 if args.web else 100.0)) / 1e3
    bridge = Bridge(rec, urdf_path=_resolve_urdf(args.urdf), arm_hz=args.arm_hz, live=True)
    session = zenoh.open(conf)
    feed = ZenohFeed(session, args.robot)
    for m in opened.messages:
        print(f"dashboard: {m}", flush=True)
    print(f"dashboard: ready, subscribed to mrm/{args.robot}/telemetry", flush=True)

    if args.duration > 0:
        timer = threading.Timer(args.duration, stop.set)
        timer.daemon = True
        timer.start()

    shown: tuple[int, int] | None = None
    shown_at = 0.0

    def progress(st: BridgeStats) -> None:
        nonlocal shown, shown_at
        now = time.monotonic()
        key = (st.samples, st.events)
        if args.progress and key != shown and (now - shown_at >= 0.2 or stop.is_set()):
            shown, shown_at = key, now
            print(
                f"progress samples={st.samples} batches={st.batches} events={st.events} gaps={st.gaps} "
                f"restarts={st.restarts} bad={st.bad_payloads}",
                flush=True,
            )

    def after_flush(st: BridgeStats) -> None:
        nonlocal rec
        if segments.due():
            new = rr.RecordingStream("mrm-hil", recording_id=recording_id)
            path = segments.next_path()
            new.set_sinks(rr.FileSink(str(path)))
            bridge.switch_recording(new)
            old, rec = rec, new
            old.flush(timeout_sec=10.0)
            old.disconnect()  # the old segment gets its footer; its memory is released
            print(f"dashboard: recording continues in {path}", flush=True)
        progress(st)

    try:
        run_loop(bridge, feed, stop, flush_period_s=flush_s, on_flush=after_flush)
    finally:
        feed.close()
        session.close()  # type: ignore[no-untyped-call]
        # The .rrd footer is only written on a clean disconnect.
        rec.flush(timeout_sec=10.0)
        rec.disconnect()
        opened.close()
    if args.progress:
        st = bridge.stats
        print(
            f"progress samples={st.samples} batches={st.batches} events={st.events} gaps={st.gaps} "
            f"missing={st.missing_samples} restarts={st.restarts} bad={st.bad_payloads} final",
            flush=True,
        )
    print("dashboard: stopped", flush=True)
    return 0


def run_report(directory: str | Path) -> int:
    """Write the paper figures 2-9 and summary.md into DIR from DIR/results.json + DIR/traces/."""
    from dashboards.report import write_report

    paths = write_report(Path(directory))
    for p in paths:
        print(p)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone use: `python -m dashboards.main dashboard ...` / `... report DIR`."""
    parser = argparse.ArgumentParser(prog="dashboards")
    sub = parser.add_subparsers(dest="cmd", required=True)
    add_dashboard_args(sub.add_parser("dashboard", help="live Rerun dashboard"))
    rp = sub.add_parser("report", help="paper figures from an experiment directory")
    rp.add_argument("dir", type=Path)
    args = parser.parse_args(argv)
    if args.cmd == "dashboard":
        return run_dashboard(args)
    return run_report(args.dir)


if __name__ == "__main__":
    sys.exit(main())

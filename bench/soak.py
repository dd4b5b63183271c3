"""Soak: real-time 1 kHz HIL with Zenoh telemetry and the Rerun dashboard, for half an hour.

Four processes on loopback, as a user runs them: `mrm-hil bus`, `mrm-hil emulate --time wall`,
`mrm-hil run --enable --telemetry`, `mrm-hil dashboard --save`. This script only watches: every
`--sample-s` it reads each process's RSS and CPU time from /proc and the daemon's `status`
queryable. A fault (this VM stalls for tens of ms now and then, which trips the modules' 20 ms
watchdog) is counted and cleared over the command API, then the robot is re-enabled, as an
operator would; the figures say how often that happened.

Prints RSS growth per process (after a warm-up), deadline misses, telemetry dropped by the
publisher, samples the dashboard never received, faults, and whether the .rrd verifies.
Usage: python bench/soak.py [--minutes 30] [--out out/soak] [--serve-bus] [--set realtime.chain_cpu=auto]
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from chain import zenoh_files
from procstat import cpu_s, rss_mb

from dashboards.sinks import free_port, wait_port
from service.telemetry.client import ctl_on, status_on
from service.telemetry.session import close_session, open_session

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen[str]
    log: Path
    rss_mb: list[float] = field(default_factory=list)
    t_s: list[float] = field(default_factory=list)

    def sample(self, t_s: float) -> tuple[float, float]:
        """(RSS [MB], CPU time user+system [s]) from /proc."""
        rss, cpu = rss_mb(self.popen.pid), cpu_s(self.popen.pid)
        self.rss_mb.append(rss)
        self.t_s.append(t_s)
        return rss, cpu


def _start(name: str, argv: list[str], out: Path) -> Proc:
    log = out / f"{name}.log"
    fh = log.open("w")
    p = subprocess.Popen(
        [sys.executable, "-m", "service.cli", *argv], stdout=fh, stderr=subprocess.STDOUT, text=True
    )
    return Proc(name, p, log)


def _published(daemon_log: Path) -> int | None:
    m = re.search(r"^cycle statistics: (.*)$", daemon_log.read_text(), re.M)
    return int(json.loads(m.group(1)).get("telemetry", {}).get("published", 0)) if m else None


def _dashboard_samples(dash_log: Path) -> int:
    found = re.findall(r"^progress samples=(\d+)", dash_log.read_text(), re.M)
    return int(found[-1]) if found else 0


def _wait_dashboard_caught_up(daemon_log: Path, dash_log: Path, timeout_s: float) -> None:
    """The dashboard may still be ingesting the daemon's last batches: wait for its count."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        published = _published(daemon_log)
        if published is not None and _dashboard_samples(dash_log) >= published:
            return
        time.sleep(0.2)  # polling a log file written by another process


def _growth(t_s: list[float], rss: list[float], warm_s: float) -> tuple[float, float, float]:
    """(RSS after warm-up, at the end, growth in MB per hour by least squares over the rest)."""
    pts = [(t, r) for t, r in zip(t_s, rss, strict=True) if t >= warm_s] or list(zip(t_s, rss, strict=True))
    n = len(pts)
    if n < 2:
        return pts[0][1], pts[-1][1], 0.0
    mx, my = sum(t for t, _ in pts) / n, sum(r for _, r in pts) / n
    slope_s = sum((t - mx) * (r - my) for t, r in pts) / sum((t - mx) ** 2 for t, _ in pts)
    return pts[0][1], pts[-1][1], slope_s * 3600.0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--sample-s", type=float, default=10.0)
    ap.add_argument("--warmup-s", type=float, default=60.0)
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "soak")
    ap.add_argument("--serve-bus", action="store_true", help="emulate --serve-bus, no bus")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="config override")
    args = ap.parse_args()
    out: Path = args.out.resolve()  # config paths are relative to the config file, not here
    out.mkdir(parents=True, exist_ok=True)
    seconds = args.minutes * 60.0
    bus_port, z_port = free_port(), free_port()
    peer, client = zenoh_files(out, z_port)
    rrd = out / "soak.rrd"
    bus_set = [a for o in [f"bus.port={bus_port}", *args.overrides] for a in ("--set", o)]

    procs: list[Proc] = []
    try:
        if args.serve_bus:
            procs.append(_start("emulate", ["emulate", "--serve-bus", *bus_set], out))
            wait_port(bus_port, 30.0)
        else:
            procs.append(_start("bus", ["bus", *bus_set], out))
            wait_port(bus_port, 20.0)
            procs.append(_start("emulate", ["emulate", "--time", "wall", *bus_set], out))
        tel_set = ["--set", f"telemetry.zenoh_config={peer}"]
        daemon = _start(
            "run", ["run", "--enable", "--telemetry", "--duration", str(seconds), *bus_set, *tel_set], out
        )
        procs.append(daemon)
        wait_port(z_port, 20.0)
        dash = _start(
            "dashboard",
            ["dashboard", "--save", str(rrd), "--connect", f"tcp/127.0.0.1:{z_port}", "--progress"],
            out,
        )
        procs.append(dash)
        session = open_session(client)
        t0 = time.monotonic()
        faults: list[tuple[float, str]] = []
        rows: list[dict[str, Any]] = []
        last_print = -60.0
        while daemon.popen.poll() is None:
            time.sleep(args.sample_s)  # the sampling period of a monitor, not a synchronisation
            t = time.monotonic() - t0
            row: dict[str, Any] = {"t_s": round(t, 1)}
            for p in procs:
                if p.popen.poll() is None:
                    row[f"{p.name}_rss_mb"], row[f"{p.name}_cpu_s"] = p.sample(t)
            try:
                st = status_on(session, robot="mrm2", timeout_s=2.0)
                state, stats = st.state, st.stats
            except (TimeoutError, RuntimeError, ValueError):
                state, stats = "?", {}
            row.update(
                state=state,
                misses=stats.get("deadline_misses", 0),
                cycles=stats.get("cycles", 0),
                dropped=stats.get("telemetry", {}).get("dropped", 0),
            )
            rows.append(row)
            if state == "fault":
                faults.append((t, str(stats.get("fault", ""))))
                ctl_on(session, "clear", robot="mrm2")
                ctl_on(session, "enable", robot="mrm2")
            if t - last_print >= 60.0:
                last_print = t
                rss = " ".join(f"{p.name} {p.rss_mb[-1]:.0f}" for p in procs if p.rss_mb)
                print(
                    f"{t / 60:5.1f} min  state {row['state']:8s} misses {row['misses']} of {row['cycles']}  "
                    f"dropped {row['dropped']}  faults {len(faults)}  RSS MB: {rss}",
                    flush=True,
                )
        close_session(session)
        _wait_dashboard_caught_up(daemon.log, dash.log, timeout_s=30.0)
        dash.popen.send_signal(signal.SIGTERM)
        dash.popen.wait(60)
    finally:
        for p in reversed(procs):
            if p.popen.poll() is None:
                p.popen.send_signal(signal.SIGTERM)
                try:
                    p.popen.wait(30)
                except subprocess.TimeoutExpired:
                    p.popen.kill()

    with (out / "samples.csv").open("w", newline="") as f:
        keys = sorted({k for r in rows for k in r}, key=lambda k: (k != "t_s", k))
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)

    text = daemon.log.read_text()
    m = re.search(r"^cycle statistics: (.*)$", text, re.M)
    final = json.loads(m.group(1)) if m else {}
    dash_final = [ln for ln in dash.log.read_text().splitlines() if ln.endswith(" final")]
    rrd_cli = Path(sys.executable).with_name("rerun")
    segments = [rrd, *sorted(out.glob(f"{rrd.stem}.[0-9][0-9][0-9].rrd"))]  # --save rotates every 10 min
    verify = subprocess.run(
        [str(rrd_cli), "rrd", "verify", *map(str, segments)], capture_output=True, text=True
    )

    print(f"\nsoak {args.minutes:g} min at 1 kHz, telemetry + dashboard (--save {rrd.name})")
    for p in procs:
        if p.rss_mb:
            start, end, per_h = _growth(p.t_s, p.rss_mb, args.warmup_s)
            print(f"  RSS {p.name:9s} {start:7.1f} → {end:7.1f} MB after warm-up, trend {per_h:+.1f} MB/h")
    cycles = int(final.get("cycles", 0))
    misses = int(final.get("deadline_misses", 0))
    tel = final.get("telemetry", {})
    print(
        f"  cycles {cycles}, deadline misses {misses} ({misses / max(cycles, 1):.3%}), "
        f"missing replies {final.get('missing_replies')}, final state {final.get('state')}"
    )
    print(
        f"  telemetry offered {tel.get('offered')} published {tel.get('published')} "
        f"dropped {tel.get('dropped')} (max queue depth {tel.get('max_queue_depth')})"
    )
    print(f"  dashboard: {dash_final[-1] if dash_final else 'no final line'}")
    verdict = "OK" if verify.returncode == 0 else f"FAILED: {verify.stderr.strip()[-300:]}"
    size_mb = sum(p.stat().st_size for p in segments) / 1e6
    print(f"  rrd: {len(segments)} segment(s), {size_mb:.0f} MB, rerun rrd verify: {verdict}")
    print(f"  faults cleared and re-enabled over Zenoh: {len(faults)}")
    for t, cause in faults[:20]:
        print(f"    {t / 60:5.1f} min  {cause}")
    rms, enabled_s = final.get("tracking_rms_deg"), final.get("enabled_s")
    print(f"  tracking over enabled time: {rms} ° RMS, {enabled_s} s enabled")
    print(f"  per-sample figures: {out / 'samples.csv'}")


if __name__ == "__main__":
    main()

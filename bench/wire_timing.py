"""Split a logged run's SYNC → last command into the modules' side and the host's side.

Usage: python bench/wire_timing.py out/demo/bus.log [--period-s 0.001]
The log is a daemon's `--bus-log` (candump .log, .blf or .asc; rotated parts are read too). On
the userspace bus the FEEDBACK times are the hub's read times (with `emulate --serve-bus` the hosted
modules' send times); on SocketCAN the kernel's. The commands' are the daemon's, after its write.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from drivers.traffic_log import logged_files, read_frames
from drivers.wire_timing import wire_timing


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", type=Path)
    ap.add_argument("--period-s", type=float, default=1e-3, help="the control period (default 1 ms)")
    args = ap.parse_args()
    files = logged_files(args.log)
    if not files:
        raise SystemExit(f"{args.log}: no such log")
    for line in wire_timing(read_frames(files), args.period_s).lines():
        print(line)


if __name__ == "__main__":
    main()

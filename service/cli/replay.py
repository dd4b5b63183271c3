"""`mrm-hil replay LOG`: a recorded bus log back through the estimator and a controller, offline.

LOG is a traffic log (.log/.blf/.asc); if it was rotated, naming the base file replays the
whole set, oldest first. The config must be the one the run used (modules, rate, limits).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from drivers.traffic_log import logged_files
from service.config import load_config
from service.replay import replay


def main(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, args.overrides)
    log = Path(args.log)
    files = logged_files(log)
    if not files:
        print(f"mrm-hil replay: no log at {log} (nor rotated parts of it)", file=sys.stderr)
        return 1
    result = replay(files, cfg, args.controller)
    if len(files) > 1:
        print(f"replayed {len(files)} files: {', '.join(p.name for p in files)}")
    for line in result.summary.lines():
        print(line)
    if args.out is not None:
        out = Path(args.out)
        result.save(out)
        print(f"per-cycle arrays written to {out}")
    return 0

"""`mrm-hil dashboard` and `mrm-hil report`: hand over to dashboards/ (Zenoh → Rerun, PNG report)."""

from __future__ import annotations

import argparse

from dashboards.main import run_dashboard, run_report


def main(args: argparse.Namespace) -> int:
    return run_dashboard(args)


def report(args: argparse.Namespace) -> int:
    return run_report(args.dir)

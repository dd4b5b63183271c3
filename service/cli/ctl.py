"""`mrm-hil ctl <verb> [json]`: one command to a running daemon over Zenoh; prints the JSON reply."""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from typing import Any

from service.telemetry.client import ctl, status


def main(args: argparse.Namespace) -> int:
    if args.verb == "status":
        try:
            st = status(robot=args.robot, zenoh_config=str(args.zenoh), timeout_s=args.timeout)
        except Exception as exc:  # no daemon, no router: say so plainly
            print(json.dumps({"ok": False, "error": f"no status: {exc}"}))
            return 1
        print(json.dumps(asdict(st), default=str))
        return 0
    payload: dict[str, Any] | None = None
    if args.payload:
        try:
            payload = json.loads(args.payload)
        except json.JSONDecodeError as exc:
            print(json.dumps({"ok": False, "error": f"payload is not JSON: {exc}"}))
            return 2
        if not isinstance(payload, dict):
            print(json.dumps({"ok": False, "error": f"payload must be a JSON object, got {args.payload}"}))
            return 2
    reply = ctl(args.verb, payload, robot=args.robot, zenoh_config=str(args.zenoh), timeout_s=args.timeout)
    print(json.dumps(reply))
    return 0 if reply.get("ok") else 1

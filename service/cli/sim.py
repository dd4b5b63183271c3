"""`mrm-hil sim`: one controller on the emulated arm, in one process (service.harness.lockstep)."""

from __future__ import annotations

import argparse

from service.config import load_config
from service.harness.lockstep import Sim


def main(args: argparse.Namespace) -> int:
    from service.recording import RecordingSink, joint_metrics

    cfg = load_config(args.config, args.overrides)
    cfg.emulator.faults.extend(args.faults)
    n = round(args.duration / cfg.loop.period_s) + 10
    sink = RecordingSink(n, len(cfg.modules))
    with Sim(cfg, controller=args.controller, sink=sink, realtime=args.realtime) as sim:
        sim.run(args.duration)
        stats = sim.loop.stats.summary(cfg.loop.period_s)
        state = sim.loop.state.value
    names = [m.name for m in cfg.modules]
    print(f"controller {args.controller or cfg.controller.name}, {args.duration:g} s, final state {state}")
    for row in joint_metrics(sink.trace(), names):
        print(
            f"  {row['name']}: tracking RMS {row['tracking_rms_deg']:.4f}° "
            f"max {row['tracking_max_deg']:.4f}°, "
            f"torque RMS {row['torque_rms_nm']:.4f} Nm, chattering {row['chattering_nm']:.5f} Nm/period"
        )
    print(
        f"  cycles {stats['cycles']}, missing replies {stats['missing_replies']}, "
        f"latency p50 {stats['latency_p50_s'] * 1e6:.0f} µs"
    )
    return 0 if state != "fault" else 1

"""Per-frame encode/decode cost: the struct codec vs cantools on the same DBC.

Run: .venv/bin/python bench/bench_codec.py [--iterations N]
Prints the best of several repeats (the least disturbed by other processes), in ns per call.
"""

from __future__ import annotations

import argparse
import gc
import time
from collections.abc import Callable
from functools import partial
from typing import Any

from drivers import codec
from drivers.dbc import FAULT_SIGNAL_PREFIX, load_database, message_name
from drivers.protocol import PROTOCOL_VERSION, FaultFlag, ModuleState, NmtCommand

FAULTS = FaultFlag.OVERCURRENT | FaultFlag.STALE_COMMAND


def _bits(flags: FaultFlag) -> dict[str, int]:
    return {FAULT_SIGNAL_PREFIX + str(f.name): int(f in flags) for f in FaultFlag if f.value}


# frame, DBC message, codec encoder, cantools signals, codec decoder
CASES: list[
    tuple[str, str, Callable[[], tuple[int, bytes]], dict[str, Any], Callable[[int, bytes], object]]
] = [
    (
        "NMT",
        "NMT",
        lambda: codec.encode_nmt(NmtCommand.ENABLE, 2),
        {"Command": 1, "TargetNode": 2},
        codec.decode_host_frame,
    ),
    ("SYNC", "SYNC", lambda: codec.encode_sync(513), {"Seq": 513}, codec.decode_host_frame),
    (
        "CURRENT_CMD",
        message_name("CURRENT_CMD", 2),
        lambda: codec.encode_current_cmd(2, -1.5, 513),
        {"Current": -1.5, "Seq": 513},
        codec.decode_host_frame,
    ),
    (
        "FEEDBACK",
        message_name("FEEDBACK", 1),
        lambda: codec.encode_feedback(1, 123456, -654321, 513),
        {"MotorCount": 123456, "LinkCount": -654321, "Seq": 513},
        codec.decode_device_frame,
    ),
    (
        "STATUS",
        message_name("STATUS", 2),
        lambda: codec.encode_status(2, ModuleState.ENABLED, FAULTS, 0.25, 513),
        {"State": 2, "Current": 0.25, "Seq": 513, **_bits(FAULTS)},
        codec.decode_device_frame,
    ),
    (
        "EMCY",
        message_name("EMCY", 3),
        lambda: codec.encode_emcy(3, FaultFlag.ESTOP, ModuleState.FAULT),
        {"State": 3, **_bits(FaultFlag.ESTOP)},
        codec.decode_device_frame,
    ),
    (
        "ANNOUNCE",
        message_name("ANNOUNCE", 1),
        lambda: codec.encode_announce(1, ModuleState.DISABLED, 101.0, 2000, 17, 0.321),
        {
            "State": 1,
            "ProtocolVersion": PROTOCOL_VERSION,
            "GearRatio": 101.0,
            "MotorCountsPerRev": 2000,
            "LinkBits": 17,
            "TorqueConstant": 0.321,
        },
        codec.decode_device_frame,
    ),
]


def ns_per_call(fn: Callable[[], object], iterations: int, repeats: int) -> float:
    """Best-of-`repeats` mean time per call, GC off while timing."""
    best = float("inf")
    for _ in range(repeats):
        gc.disable()
        try:
            t0 = time.perf_counter_ns()
            for _ in range(iterations):
                fn()
            elapsed = time.perf_counter_ns() - t0
        finally:
            gc.enable()
        best = min(best, elapsed / iterations)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=20_000, help="calls per repeat (codec)")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    n, cantools_n = args.iterations, max(1, args.iterations // 4)
    db = load_database()

    print(f"ns per call, best of {args.repeats} x {n} calls (cantools: {cantools_n})")
    header = ("frame", "enc struct", "enc cantools", "x", "dec struct", "dec cantools", "x", "raw unpack")
    print("{:<12} {:>10} {:>12} {:>6} {:>10} {:>12} {:>6} {:>10}".format(*header))
    for frame, name, encode, signals, decode in CASES:
        message = db.get_message_by_name(name)
        arbitration_id, data = encode()
        assert message.encode(signals) == data, frame  # same bytes, or the comparison is meaningless
        layout = codec.STRUCTS[frame]

        enc_struct = ns_per_call(encode, n, args.repeats)
        enc_cantools = ns_per_call(partial(message.encode, signals), cantools_n, args.repeats)
        dec_struct = ns_per_call(partial(decode, arbitration_id, data), n, args.repeats)
        dec_cantools = ns_per_call(partial(message.decode, data), cantools_n, args.repeats)
        raw = ns_per_call(partial(layout.unpack, data), n, args.repeats)
        print(
            f"{frame:<12} {enc_struct:>10.0f} {enc_cantools:>12.0f} {enc_cantools / enc_struct:>6.1f}"
            f" {dec_struct:>10.0f} {dec_cantools:>12.0f} {dec_cantools / dec_struct:>6.1f} {raw:>10.0f}"
        )
    empty = ns_per_call(lambda: None, n, args.repeats)
    print(f"(loop + an empty call cost {empty:.0f} ns and are included in every number)")


if __name__ == "__main__":
    main()

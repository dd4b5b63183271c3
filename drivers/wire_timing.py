"""Where a cycle's time goes, read from a bus log alone: the modules' side and the host's side.

WHY from the log: a CAN analyser sees only the wire, and so does this. Per SYNC, the daemon's log
(`mrm-hil run --bus-log`) holds when it sent the SYNC, when each FEEDBACK of that SYNC was received
(the hub's read time on the userspace bus, the kernel's on SocketCAN) and when each CURRENT_CMD of
that SYNC was sent. That splits SYNC → last command in two without touching any process:
- modules' side = last FEEDBACK − SYNC: the bus to the modules, their reply, the bus back;
- host's side = last command − last FEEDBACK: the delivery to the daemon and its compute.
A cycle counts only when every node that answered any SYNC in the log answered it and a command
for it was sent (a disabled robot sends none). A cycle whose commands left before its last FEEDBACK
came (the daemon's window had closed: it held the currents) is counted as late, not timed.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import can
import numpy as np

from drivers.codec import CurrentCmd, Feedback, ProtocolError, Sync, decode_device_frame, decode_host_frame
from drivers.protocol import CURRENT_CMD_BASE, MAX_NODE_ID, NMT_ID, SYNC_ID


@dataclass
class _Cycle:
    sync_s: float
    feedback_s: dict[int, float] = field(default_factory=dict)  # node → first FEEDBACK of this SYNC
    command_s: dict[int, float] = field(default_factory=dict)  # node → CURRENT_CMD of this SYNC


@dataclass(frozen=True)
class Spread:
    p50_s: float
    p90_s: float
    p99_s: float
    max_s: float

    @classmethod
    def of(cls, values_s: np.ndarray) -> Spread:
        if values_s.size == 0:
            return cls(0.0, 0.0, 0.0, 0.0)
        p50, p90, p99 = np.percentile(values_s, [50.0, 90.0, 99.0])
        return cls(float(p50), float(p90), float(p99), float(values_s.max()))


@dataclass(frozen=True)
class WireTiming:
    syncs: int  # SYNC frames the host sent
    complete: int  # cycles with every node's FEEDBACK before a command for it
    late: int  # cycles whose commands left before their last FEEDBACK came (held currents)
    nodes: tuple[int, ...]
    modules_side: Spread  # last FEEDBACK − SYNC
    host_side: Spread  # last CURRENT_CMD − last FEEDBACK
    total: Spread  # last CURRENT_CMD − SYNC
    over_period: int  # complete cycles whose last command left more than a period after the SYNC
    over_period_modules_slow: int  # … of which the modules' side alone took more than half the period

    def lines(self) -> list[str]:
        def us(s: Spread) -> str:
            return (
                f"p50 {s.p50_s * 1e6:5.0f}  p90 {s.p90_s * 1e6:5.0f}  p99 {s.p99_s * 1e6:5.0f}  "
                f"max {s.max_s * 1e6:6.0f} µs"
            )

        return [
            f"{self.syncs} SYNCs, {self.complete} complete cycles, {self.late} late "
            f"(commands before the last FEEDBACK; nodes {list(self.nodes)})",
            f"  modules' side  SYNC → last FEEDBACK     {us(self.modules_side)}",
            f"  host's side    last FEEDBACK → command  {us(self.host_side)}",
            f"  total          SYNC → last command      {us(self.total)}",
            f"  over a period: {self.over_period} cycles, {self.over_period_modules_slow} of them with "
            "the modules' side over half the period",
        ]


def wire_timing(frames: Iterable[can.Message], period_s: float) -> WireTiming:
    """Frames of a daemon's bus log, in file order (`drivers.traffic_log.read_frames`)."""
    cycles: list[_Cycle] = []
    latest: dict[int, _Cycle] = {}  # SYNC seq → its newest cycle (the seq wraps after 65536 periods)
    nodes: set[int] = set()
    for msg in frames:
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            continue
        data = bytes(msg.data)
        can_id = msg.arbitration_id
        try:
            if not msg.is_rx and (
                can_id == SYNC_ID or CURRENT_CMD_BASE < can_id <= CURRENT_CMD_BASE + MAX_NODE_ID
            ):
                host = decode_host_frame(can_id, data)
                if isinstance(host, Sync):
                    cycle = _Cycle(msg.timestamp)
                    cycles.append(cycle)
                    latest[host.seq] = cycle
                elif isinstance(host, CurrentCmd) and (c := latest.get(host.seq)) is not None:
                    c.command_s.setdefault(host.node, msg.timestamp)
            elif msg.is_rx and can_id != NMT_ID:
                device = decode_device_frame(can_id, data)
                if isinstance(device, Feedback):
                    nodes.add(device.node)
                    if (c := latest.get(device.seq)) is not None:
                        c.feedback_s.setdefault(device.node, msg.timestamp)
        except ProtocolError:
            continue  # a malformed frame times nothing
    answered = [
        (c.sync_s, max(c.feedback_s.values()), max(c.command_s.values()))
        for c in cycles
        if c.command_s and nodes and all(n in c.feedback_s for n in nodes)
    ]
    rows = [r for r in answered if r[2] >= r[1]]
    t = np.array(rows, dtype=float).reshape(-1, 3)
    modules, host, total = t[:, 1] - t[:, 0], t[:, 2] - t[:, 1], t[:, 2] - t[:, 0]
    over = total > period_s
    return WireTiming(
        syncs=len(cycles),
        complete=len(rows),
        late=len(answered) - len(rows),
        nodes=tuple(sorted(nodes)),
        modules_side=Spread.of(modules),
        host_side=Spread.of(host),
        total=Spread.of(total),
        over_period=int(over.sum()),
        over_period_modules_slow=int((over & (modules > period_s / 2)).sum()),
    )

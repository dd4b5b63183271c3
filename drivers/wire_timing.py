"""Where a cycle's time goes, read from a daemon's bus log: the modules' side and the host's side.

WHY from the log: it needs no instrumentation of any process. Per SYNC, the daemon's log
(`mrm-hil run --bus-log`) holds when it sent the SYNC and each CURRENT_CMD of that SYNC (its host
time after the write), and when each FEEDBACK of that SYNC was received: on SocketCAN the kernel's
receive time, through the userspace hub the hub's read time (with `emulate --serve-bus` the
emulator's send time, since it is the hub). That splits SYNC → last command in two:
- modules' side = last FEEDBACK − SYNC: the bus to the modules, their reply, the bus back;
- host's side = last command − last FEEDBACK: the rest of the delivery to the daemon (through the
  hub: its parse and fan-out too), the daemon's receive and decode, its compute and its write.

What counts: a cycle with a FEEDBACK from every node the host commanded, then its commands. A cycle
in which a FEEDBACK came only after its commands (in the log's order, which is the order the
daemon handled the frames; the daemon held the currents) is late, not timed. A cycle in which the
host sent an NMT (disable, estop: zero currents with it) is not a control cycle and is left out.
The log's direction marks (candump `T`/`R`) tell the host's frames; a log without any sent frame
marked (another tool's candump) is read by identifier instead.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

import can
import numpy as np

from drivers.codec import CurrentCmd, Feedback, ProtocolError, Sync, decode_device_frame, decode_host_frame
from drivers.protocol import NMT_ID, is_host_id

OPEN_CYCLES = 64  # cycles a late FEEDBACK may still reach; older ones are settled (memory stays flat)


@dataclass(slots=True)
class _Cycle:
    sync_s: float
    feedback_s: dict[int, float] = field(default_factory=dict)  # node → first FEEDBACK of this SYNC
    command_s: dict[int, float] = field(default_factory=dict)  # node → CURRENT_CMD of this SYNC
    late_nodes: set[int] = field(default_factory=set)  # nodes whose FEEDBACK came after the commands
    nmt: bool = False  # the host sent an NMT before the next SYNC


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
    complete: int  # cycles with every commanded node's FEEDBACK before the commands
    late: int  # cycles whose commands left before their last FEEDBACK came (held currents)
    nodes: tuple[int, ...]  # the nodes the host commanded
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
            f"(a FEEDBACK after the commands; nodes {list(self.nodes)})",
            f"  modules' side  SYNC → last FEEDBACK     {us(self.modules_side)}",
            f"  host's side    last FEEDBACK → command  {us(self.host_side)}",
            f"  total          SYNC → last command      {us(self.total)}",
            f"  over a period: {self.over_period} cycles, {self.over_period_modules_slow} of them with "
            "the modules' side over half the period",
        ]


class _Settled:
    """The timed cycles so far, as three columns; late ones only counted."""

    def __init__(self) -> None:
        self.rows: list[tuple[float, float, float]] = []
        self.late = 0

    def add(self, c: _Cycle, nodes: set[int]) -> None:
        if c.nmt or not c.command_s or not nodes or not all(n in c.feedback_s for n in nodes):
            return
        if not c.late_nodes.isdisjoint(nodes):
            self.late += 1
            return
        self.rows.append((c.sync_s, max(c.feedback_s.values()), max(c.command_s.values())))


def wire_timing(frames: Iterable[can.Message], period_s: float) -> WireTiming:
    """Frames of a daemon's bus log, in file order (`drivers.traffic_log.read_frames`)."""
    open_cycles: deque[_Cycle] = deque()
    latest: dict[int, _Cycle] = {}  # SYNC seq → its newest cycle (the seq wraps after 65536 periods)
    nodes: set[int] = set()
    settled = _Settled()
    syncs = 0
    marked = False  # the log marks the host's frames as sent
    for msg in frames:
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            continue
        marked = marked or not msg.is_rx
        can_id, data = msg.arbitration_id, bytes(msg.data)
        try:
            if is_host_id(can_id):
                if msg.is_rx and marked:
                    continue  # another master's frame: not ours to time
                if can_id == NMT_ID:
                    if open_cycles:
                        open_cycles[-1].nmt = True
                    continue
                host = decode_host_frame(can_id, data)
                if isinstance(host, Sync):
                    syncs += 1
                    cycle = _Cycle(msg.timestamp)
                    open_cycles.append(cycle)
                    latest[host.seq] = cycle
                    if len(open_cycles) > OPEN_CYCLES:
                        settled.add(open_cycles.popleft(), nodes)
                elif isinstance(host, CurrentCmd) and (c := latest.get(host.seq)) is not None:
                    nodes.add(host.node)
                    c.command_s.setdefault(host.node, msg.timestamp)
            else:
                device = decode_device_frame(can_id, data)
                c = latest.get(device.seq) if isinstance(device, Feedback) else None
                if c is not None and device is not None and device.node not in c.feedback_s:
                    c.feedback_s[device.node] = msg.timestamp
                    if c.command_s:
                        c.late_nodes.add(device.node)
        except ProtocolError:
            continue  # a malformed frame times nothing
    for c in open_cycles:
        settled.add(c, nodes)
    t = np.array(settled.rows, dtype=float).reshape(-1, 3)
    modules, host, total = t[:, 1] - t[:, 0], t[:, 2] - t[:, 1], t[:, 2] - t[:, 0]
    over = total > period_s
    return WireTiming(
        syncs=syncs,
        complete=len(settled.rows),
        late=settled.late,
        nodes=tuple(sorted(nodes)),
        modules_side=Spread.of(modules),
        host_side=Spread.of(host),
        total=Spread.of(total),
        over_period=int(over.sum()),
        over_period_modules_slow=int((over & (modules > period_s / 2)).sum()),
    )

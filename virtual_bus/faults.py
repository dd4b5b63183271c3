"""Fault injection for the emulator: what real modules and buses do on a bad day.

Each fault is a window in simulated time on one node. The injector sits between
the twins and the bus (outgoing frames) and between the arm and the twins
(encoder readings), so the daemon sees exactly what a real fault would put on
the wire, nothing more. Usable from config (`emulator.faults = ["..."]`), from the CLI
(`--fault drop_feedback:node=2,at=1.0,duration=0.005`) and at run time
(`emulator.faults.add(...)`, the documented test hook).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from typing import Literal, get_args

import can

from drivers.protocol import (
    ANNOUNCE_BASE,
    CURRENT_CMD_BASE,
    DLC,
    EMCY_BASE,
    FEEDBACK_BASE,
    NMT_ID,
    STATUS_BASE,
    SYNC_ID,
    FaultFlag,
)

FaultKind = Literal[
    "drop_feedback",
    "delay_feedback",  # FEEDBACK leaves `delay` seconds late (a congested bus, a slow module)
    "unplug",
    "encoder_jump",
    "encoder_stuck",
    "overtemperature",
    "wrong_identity",  # after its next replug the module announces this gear ratio instead
]
KINDS: tuple[str, ...] = get_args(FaultKind)


@dataclass
class Fault:
    kind: FaultKind
    node: int
    at_s: float
    duration_s: float = math.inf  # inf: until the end (unplugged for good, stuck for good)
    counts: int = 0  # encoder_jump: motor counts added from at_s on
    gear_ratio: float = 100.0  # wrong_identity: what the replaced module announces
    delay_s: float = 0.0  # delay_feedback: how late each FEEDBACK leaves

    def active(self, now_s: float) -> bool:
        return self.at_s <= now_s < self.at_s + self.duration_s


def parse_fault(text: str) -> Fault:
    """`kind:node=2,at=1.5,duration=0.01,counts=5000` → Fault (ValueError names the problem)."""
    kind, _, rest = text.partition(":")
    if kind not in KINDS:
        raise ValueError(f"fault {text!r}: kind must be one of {', '.join(KINDS)}")
    fields: dict[str, str] = {}
    for part in filter(None, rest.split(",")):
        key, sep, value = part.partition("=")
        if not sep:
            raise ValueError(f"fault {text!r}: expected key=value, got {part!r}")
        fields[key.strip()] = value.strip()
    allowed = ("node", "at", "duration", "counts", "gear_ratio", "delay")
    unknown = set(fields) - set(allowed)
    if unknown or "node" not in fields:
        raise ValueError(f"fault {text!r}: needs node=N; allowed keys {', '.join(allowed)}")
    try:
        fault = Fault(
            kind,  # type: ignore[arg-type]
            int(fields["node"]),
            float(fields.get("at", 0.0)),
            float(fields.get("duration", math.inf)),
            int(fields.get("counts", 0)),
            float(fields.get("gear_ratio", 100.0)),
            float(fields.get("delay", 0.0)),
        )
    except ValueError as exc:
        raise ValueError(f"fault {text!r}: {exc}") from None
    finite = math.isfinite(fault.at_s) and math.isfinite(fault.delay_s) and not math.isnan(fault.duration_s)
    if (
        not finite
        or fault.at_s < 0
        or fault.duration_s <= 0
        or fault.delay_s < 0
        or not 1 <= fault.node <= 127
    ):
        raise ValueError(
            f"fault {text!r}: needs node 1..127, finite at >= 0, duration > 0, finite delay >= 0"
        )
    if kind == "delay_feedback" and fault.delay_s <= 0:
        raise ValueError(f"fault {text!r}: delay_feedback needs delay=SECONDS > 0")
    return fault


class FaultInjector:
    def __init__(self) -> None:
        self.faults: list[Fault] = []
        self.dropped_frames = 0
        self._stuck: dict[int, tuple[int, int]] = {}
        self._plugged: dict[int, bool] = {}

    def add(self, fault: Fault) -> Fault:
        self.faults.append(fault)
        return fault

    def clear(self) -> None:
        self.faults.clear()

    def _active(self, kind: str, node: int, now_s: float) -> Fault | None:
        for f in self.faults:
            if f.kind == kind and f.node == node and f.active(now_s):
                return f
        return None

    def unplugged(self, node: int, now_s: float) -> bool:
        return self._active("unplug", node, now_s) is not None

    def replugged(self, node: int, now_s: float) -> bool:
        """True once, at the first check after an unplug window ended (the module reboots)."""
        now_unplugged = self.unplugged(node, now_s)
        was = self._plugged.get(node, True) is False
        self._plugged[node] = not now_unplugged
        return was and not now_unplugged

    def passes(self, node: int, arbitration_id: int, now_s: float) -> bool:
        """Whether a frame the module sends reaches the bus."""
        if self.unplugged(node, now_s) or (
            arbitration_id == FEEDBACK_BASE + node and self._active("drop_feedback", node, now_s)
        ):
            self.dropped_frames += 1
            return False
        return True

    def delay_s(self, node: int, arbitration_id: int, now_s: float) -> float:
        """How late a frame the module sends leaves (0: on time)."""
        if arbitration_id != FEEDBACK_BASE + node:
            return 0.0
        f = self._active("delay_feedback", node, now_s)
        return 0.0 if f is None else f.delay_s

    def encoders(self, node: int, motor: int, link: int, now_s: float) -> tuple[int, int]:
        """What the module's encoders report, given what the arm really did."""
        jump = self._active("encoder_jump", node, now_s)
        if jump is not None:
            motor += jump.counts
        if self._active("encoder_stuck", node, now_s) is not None:  # the motor encoder stops counting
            motor = self._stuck.setdefault(node, (motor, link))[0]
        else:
            self._stuck.pop(node, None)
        return motor, link

    def identity_gear_ratio(self, node: int, now_s: float) -> float | None:
        """The gear ratio a replaced module announces, if a wrong_identity fault is armed."""
        f = self._active("wrong_identity", node, now_s)
        return None if f is None else f.gear_ratio

    def flags(self, node: int, now_s: float) -> FaultFlag:
        """Conditions the module's own firmware detects (it latches them itself)."""
        return FaultFlag.OVERTEMPERATURE if self._active("overtemperature", node, now_s) else FaultFlag.NONE


class FlakyBus(can.BusABC):
    """A python-can bus whose controller fails: send errors and bus-off windows (test hook).

    Wraps a real bus. `fail_sends(n)` makes the next n sends raise; `bus_off(True)` makes
    every send and receive raise until `bus_off(False)`, like a CAN controller in bus-off.
    """

    def __init__(self, inner: can.BusABC) -> None:
        self.inner = inner
        self.channel_info = f"flaky({getattr(inner, 'channel_info', '?')})"
        self._fail_next = 0
        self._off = False
        self.refused = 0
        self._is_shutdown = True  # nothing of its own to shut down (python-can's __del__ checks this)

    def fail_sends(self, n: int) -> None:
        self._fail_next = n

    def bus_off(self, off: bool) -> None:
        self._off = off

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._off or self._fail_next > 0:
            self._fail_next = max(0, self._fail_next - 1)
            self.refused += 1
            raise can.CanOperationError("bus-off" if self._off else "transmit buffer full")
        self.inner.send(msg, timeout)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self._off:
            raise can.CanOperationError("bus-off")
        msg: can.Message | None = self.inner.recv(timeout)
        return msg

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.inner.recv(timeout), False

    def shutdown(self) -> None:
        """The wrapped bus stays open: a test reopens by wrapping it again."""


# Every ID of this protocol (nodes 1..127) with the one DLC it may have, and every other 11-bit ID.
_OWN_DLC = {
    base + node: DLC[name]
    for base, name in (
        (EMCY_BASE, "EMCY"),
        (FEEDBACK_BASE, "FEEDBACK"),
        (CURRENT_CMD_BASE, "CURRENT_CMD"),
        (STATUS_BASE, "STATUS"),
        (ANNOUNCE_BASE, "ANNOUNCE"),
    )
    for node in range(1, 128)
}
_OWN_IDS = sorted(_OWN_DLC)
_FOREIGN_IDS = [i for i in range(0x800) if i not in _OWN_DLC and i not in (NMT_ID, SYNC_ID)]


def storm_frame(rng: random.Random, wrong_dlc_share: float = 0.0) -> can.Message:
    """One frame of a random storm: a foreign ID with any DLC and data, or (with probability
    `wrong_dlc_share`) one of our IDs with any DLC but its own. A random frame on our ID with
    the right DLC would be a valid frame: CAN cannot tell, so the storm never sends one."""
    if wrong_dlc_share > 0.0 and rng.random() < wrong_dlc_share:
        fid = rng.choice(_OWN_IDS)
        dlc = rng.choice([d for d in range(9) if d != _OWN_DLC[fid]])
    else:
        fid, dlc = rng.choice(_FOREIGN_IDS), rng.randrange(9)
    return can.Message(arbitration_id=fid, data=rng.randbytes(dlc), is_extended_id=False)

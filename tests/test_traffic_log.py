"""The traffic log holds exactly the frames that crossed the bus, in every format, rotated or not.

A JointBus drives firmware twins on python-can's `virtual` interface; a third endpoint on the
same channel only receives, so it counts what crossed the bus independently of the log.
"""

from __future__ import annotations

import itertools
import os
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import can
import pytest

from drivers.bus import BusConfig, open_bus
from drivers.identity import ModuleIdentity
from drivers.joint_bus import JointBus, ModuleSpec
from drivers.protocol import CURRENT_CMD_BASE, FEEDBACK_BASE, NMT_ID, SYNC_ID, NmtCommand
from drivers.traffic_log import (
    PENDING_MAX,
    ROLLOVER_CHECK_EVERY,
    LoggingBus,
    count_frames,
    logged_files,
    open_logged_bus,
    read_frames,
)
from virtual_bus.device import FirmwareTwin
from virtual_bus.ports import SyntheticPort

IDENT = ModuleIdentity(101.0, 2000, 17, 0.321)
NODES = (1, 2, 3)
_chan = itertools.count()
HOST_IDS = {NMT_ID, SYNC_ID} | {CURRENT_CMD_BASE + n for n in NODES}


@dataclass
class Rig:
    host: LoggingBus
    joint_bus: JointBus
    device: can.BusABC
    sniffer: can.BusABC
    twins: list[FirmwareTwin]

    def pump(self) -> None:
        while (msg := self.device.recv(timeout=0.0)) is not None:
            for tw in self.twins:
                for fid, data in tw.handle(msg.arbitration_id, bytes(msg.data), 0.0):
                    self.device.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))

    def sniffed(self) -> list[can.Message]:
        out = []
        while (msg := self.sniffer.recv(timeout=0.0)) is not None:
            out.append(msg)
        return out

    def run(self, cycles: int) -> None:
        """Discover, enable, `cycles` full cycles, disable; then read what is still queued."""
        self.joint_bus.discover(timeout_s=0.0)
        self.joint_bus.nmt(NmtCommand.ENABLE)
        for k in range(cycles):
            readout = self.joint_bus.cycle_read(deadline_s=0.0)
            assert readout.complete
            self.joint_bus.write_currents([0.01 * (k % 7)] * len(NODES))
            self.joint_bus.after_cycle()  # as the control loop does once its commands are out
        self.joint_bus.nmt(NmtCommand.DISABLE)
        self.joint_bus.drain()

    def close(self) -> None:
        self.host.shutdown()
        self.device.shutdown()
        self.sniffer.shutdown()


def make_rig(log_path: Path, max_bytes: int = 0, flush_period_s: float | None = None) -> Rig:
    channel = f"tl-test-{os.getpid()}-{next(_chan)}"
    cfg = BusConfig("virtual", channel)
    sniffer = open_bus(cfg)
    device = open_bus(cfg)
    if flush_period_s is None:
        host = open_logged_bus(cfg, log_path, max_bytes=max_bytes)
    else:
        host = LoggingBus(open_bus(cfg), log_path, channel=channel, flush_period_s=flush_period_s)
    twins = [
        FirmwareTwin(n, IDENT, SyntheticPort(step=5 * n, link_num=-3), current_limit_a=1.5) for n in NODES
    ]
    specs = [ModuleSpec(n, f"j{n}", IDENT) for n in NODES]
    rig = Rig(host, JointBus(host, specs), device, sniffer, twins)
    rig.joint_bus = JointBus(host, specs, pump=rig.pump)  # the pump is the rig's own method
    for tw in twins:
        for fid, data in tw.boot(0.0):
            device.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
    return rig


def _key(msg: can.Message) -> tuple[int, bytes]:
    return msg.arbitration_id, bytes(msg.data)


@pytest.mark.parametrize("suffix", [".log", ".blf", ".asc"])
def test_log_holds_every_frame_that_crossed_the_bus(tmp_path: Path, suffix: str) -> None:
    log = tmp_path / f"traffic{suffix}"
    rig = make_rig(log)
    try:
        rig.run(cycles=120)
        crossed = rig.sniffed()
    finally:
        rig.close()
    frames = list(read_frames(log))
    # 120 cycles x (SYNC + 3 FEEDBACK + 3 CURRENT_CMD) + STATUS, ANNOUNCE, NMT: the sniffer saw them all
    assert len(crossed) > 120 * 7
    assert len(frames) == len(crossed) == rig.host.counters.frames_logged
    assert rig.host.counters.write_errors == 0
    assert Counter(map(_key, frames)) == Counter(map(_key, crossed))
    # direction survives the format: everything we sent is T/Tx, everything the twins sent is R/Rx
    for msg in frames:
        assert msg.is_rx == (msg.arbitration_id not in HOST_IDS), msg
    assert sum(not m.is_rx for m in frames) == rig.host.counters.frames_tx
    assert sum(m.arbitration_id == SYNC_ID for m in frames) == 120
    assert sum(FEEDBACK_BASE < m.arbitration_id <= FEEDBACK_BASE + 3 for m in frames) == 360


def test_frame_order_is_the_order_the_host_handled_them(tmp_path: Path) -> None:
    log = tmp_path / "order.log"
    rig = make_rig(log)
    try:
        rig.run(cycles=5)
    finally:
        rig.close()
    ids = [m.arbitration_id for m in read_frames(log)]
    first_sync = ids.index(SYNC_ID)
    cycle = ids[first_sync : first_sync + 7]
    assert cycle == [SYNC_ID, 0x181, 0x182, 0x183, 0x201, 0x202, 0x203]


@pytest.mark.parametrize("suffix", [".log", ".blf"])
def test_rotation_splits_the_log_without_losing_a_frame(tmp_path: Path, suffix: str) -> None:
    log = tmp_path / f"rot{suffix}"
    max_bytes = 6_000 if suffix == ".log" else 2_000  # BLF reports buffered bytes before compression
    rig = make_rig(log, max_bytes=max_bytes)
    try:
        rig.run(cycles=150)
        crossed = rig.sniffed()
    finally:
        rig.close()
    files = logged_files(log)
    assert len(files) >= 3
    assert files[-1] == log  # the base name is the newest part
    assert rig.host.files() == files
    per_file = [count_frames(p) for p in files]
    assert all(n > 0 for n in per_file)
    assert sum(per_file) == len(crossed) == rig.host.counters.frames_logged
    assert Counter(map(_key, read_frames(files))) == Counter(map(_key, crossed))
    if suffix == ".log":  # the size is checked every ROLLOVER_CHECK_EVERY frames (a line < 40 bytes)
        assert all(max_bytes <= p.stat().st_size < max_bytes + ROLLOVER_CHECK_EVERY * 40 for p in files[:-1])


def test_a_failing_writer_never_breaks_the_bus(tmp_path: Path) -> None:
    """/dev/full is a disk that is always full: every flush fails; the control cycle does not."""
    log = tmp_path / "full.log"
    log.symlink_to("/dev/full")
    rig = make_rig(log, flush_period_s=1e-9)
    try:
        rig.run(cycles=50)
        crossed = rig.sniffed()
        assert rig.joint_bus.counters.send_errors == 0
        assert rig.joint_bus.counters.feedback_rx == 50 * len(NODES)
        assert rig.host.counters.write_errors > 0
        assert isinstance(rig.host.last_error, OSError)
    finally:
        rig.close()  # closing a writer on a full disk is counted too, not raised
    assert len(crossed) > 50 * 7


def test_frames_are_written_after_the_cycle_not_between_feedback_and_commands(tmp_path: Path) -> None:
    """Between the FEEDBACK and the commands nothing is formatted; after_cycle writes it all, in order."""
    log = tmp_path / "later.log"
    rig = make_rig(log)
    try:
        rig.joint_bus.discover(timeout_s=0.0)
        rig.joint_bus.after_cycle()
        before = rig.host.counters.frames_logged
        readout = rig.joint_bus.cycle_read(deadline_s=0.0)
        assert readout.complete
        rig.joint_bus.write_currents([0.02] * len(NODES))
        assert rig.host.counters.frames_logged == before  # SYNC, FEEDBACK, commands: only noted
        rig.joint_bus.after_cycle()
        written = rig.host.counters.frames_logged - before
        assert written >= 1 + 2 * len(NODES)  # and whatever else the twins said (STATUS)
        rig.host.flush()
        ids = [m.arbitration_id for m in list(read_frames(log))[-written:]]
        timed = [i for i in ids if i == 0x080 or 0x180 < i <= 0x1FF or 0x200 < i <= 0x27F]
        assert timed == [0x080, *(0x180 + n for n in NODES), *(0x200 + n for n in NODES)]
    finally:
        rig.close()


def test_a_caller_that_never_ends_a_cycle_still_gets_its_frames(tmp_path: Path) -> None:
    channel = f"tl-nocycle-{os.getpid()}-{next(_chan)}"
    inner, peer = open_bus(BusConfig("virtual", channel)), open_bus(BusConfig("virtual", channel))
    bus = LoggingBus(inner, tmp_path / "n.log")
    try:
        for k in range(PENDING_MAX + 1):
            bus.send(can.Message(arbitration_id=0x123, data=k.to_bytes(2, "little"), is_extended_id=False))
        assert bus.counters.frames_logged == PENDING_MAX + 1  # past the bound: written at once
    finally:
        bus.shutdown()
        peer.shutdown()
    assert len(list(read_frames(tmp_path / "n.log"))) == PENDING_MAX + 1


def test_a_reopened_bus_continues_the_same_log(tmp_path: Path) -> None:
    """What the loop does after a bus loss: the frames before it stay, those after follow them."""
    channel = f"tl-reopen-{os.getpid()}-{next(_chan)}"
    bus = LoggingBus(open_bus(BusConfig("virtual", channel)), tmp_path / "r.log")
    try:
        bus.send(can.Message(arbitration_id=0x101, data=b"\x01", is_extended_id=False))
        bus.release_inner()
        bus.replace_inner(open_bus(BusConfig("virtual", channel)))
        bus.send(can.Message(arbitration_id=0x102, data=b"\x02", is_extended_id=False))
    finally:
        bus.shutdown()
    assert [m.arbitration_id for m in read_frames(tmp_path / "r.log")] == [0x101, 0x102]


def test_wrapper_passes_through_and_leaves_messages_alone(tmp_path: Path) -> None:
    channel = f"tl-pass-{os.getpid()}-{next(_chan)}"
    inner = open_bus(BusConfig("virtual", channel))
    peer = open_bus(BusConfig("virtual", channel))
    bus = LoggingBus(inner, tmp_path / "p.log", channel="can7")
    try:
        assert bus.inner is inner
        assert bus.channel_id == channel  # VirtualBus attribute, reached through the wrapper
        assert bus.state is inner.state
        msg = can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False)
        bus.send(msg)
        assert msg.is_rx and msg.timestamp == 0.0  # the caller's message is not modified
        got = peer.recv(timeout=1.0)
        assert got is not None and got.data == b"\x01\x02"
        peer.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))
        assert bus.recv(timeout=1.0) is not None
        assert bus.recv(timeout=0.0) is None
        bus.flush()
        lines = (tmp_path / "p.log").read_text().splitlines()
        assert len(lines) == 2
        assert lines[0].endswith(" can7 123#0102 T") and lines[1].endswith(" can7 7FF# R")
        bus.close()  # the log ends, the bus stays usable and is no longer logged
        bus.send(msg)
        assert bus.counters.frames_logged == 2
    finally:
        bus.shutdown()
        bus.shutdown()  # idempotent
        peer.shutdown()
    with pytest.raises(can.CanOperationError):
        inner.send(msg)  # shutdown reached the wrapped bus


def test_unknown_suffix_is_refused_and_the_bus_released(tmp_path: Path) -> None:
    channel = f"tl-bad-{os.getpid()}-{next(_chan)}"
    with pytest.raises(ValueError, match="unknown log format"):
        open_logged_bus(BusConfig("virtual", channel), tmp_path / "x.nope")
    from can.interfaces import virtual

    assert channel not in virtual.channels


def test_a_batch_send_through_the_hub_client_is_logged_frame_by_frame(tmp_path: Path) -> None:
    """The hub client's `send_frames` (a cycle's commands in one write) goes through the log too:
    forwarded past it, a hub run's log once held no CURRENT_CMD at all."""
    from virtual_bus.hub import HubConfig, HubThread

    with HubThread(HubConfig(port=0)) as hub:
        cfg = BusConfig("mrm_socketcand", "vcan0", port=hub.port)
        peer = open_bus(cfg)
        logged = LoggingBus(open_bus(cfg), tmp_path / "batch.log")
        try:
            frames = [(CURRENT_CMD_BASE + node, bytes([node, 0, 7, 0])) for node in (1, 2, 3)]
            logged.send_frames(frames)
            got = [peer.recv(5.0) for _ in frames]
        finally:
            logged.shutdown()
            peer.shutdown()
    assert [(m.arbitration_id, bytes(m.data)) for m in got if m is not None] == frames  # one batch, delivered
    assert [(m.arbitration_id, bytes(m.data), m.is_rx) for m in read_frames([tmp_path / "batch.log"])] == [
        (i, d, False) for i, d in frames
    ]

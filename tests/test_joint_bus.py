"""Host side of a cycle against real firmware twins on a real python-can virtual bus."""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterator

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.bus import BusConfig, BusOpenError, bus_kwargs, open_bus
from drivers.codec import encode_feedback, wrap_count
from drivers.identity import IdentityMismatch, ModuleIdentity
from drivers.joint_bus import CycleReadout, JointBus, ModuleSpec
from drivers.protocol import ModuleState, NmtCommand
from drivers.unwrap import Unwrapper
from virtual_bus.device import FirmwareTwin
from virtual_bus.ports import SyntheticPort

IDENT = ModuleIdentity(101.0, 2000, 17, 0.321)
_chan = itertools.count()


class TwinBench:
    """Twins on one end of a virtual bus, pumped in the caller's thread (deterministic)."""

    def __init__(self, twins: list[FirmwareTwin]) -> None:
        channel = f"jb-test-{next(_chan)}"
        self.dev_bus = open_bus(BusConfig("virtual", channel))
        self.host_bus = open_bus(BusConfig("virtual", channel))
        self.twins = twins
        self.silent: set[int] = set()
        self.now = 0.0
        for tw in twins:
            self._send(tw.boot(self.now))

    def _send(self, frames: list[tuple[int, bytes]]) -> None:
        for fid, data in frames:
            self.dev_bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))

    def pump(self) -> None:
        while (msg := self.dev_bus.recv(timeout=0.0)) is not None:
            for tw in self.twins:
                out = tw.handle(msg.arbitration_id, bytes(msg.data), self.now)
                if tw.node not in self.silent:
                    self._send(out)

    def close(self) -> None:
        self.dev_bus.shutdown()
        self.host_bus.shutdown()


@pytest.fixture
def bench() -> Iterator[TwinBench]:
    b = TwinBench(
        [FirmwareTwin(n, IDENT, SyntheticPort(step=7, link_num=-1), current_limit_a=1.5) for n in (1, 2)]
    )
    yield b
    b.close()


def _host(bench: TwinBench, identities: tuple[ModuleIdentity, ...] = (IDENT, IDENT)) -> JointBus:
    specs = [ModuleSpec(n, f"joint{n}", ident) for n, ident in zip((1, 2), identities, strict=True)]
    return JointBus(bench.host_bus, specs, pump=bench.pump)


def test_discovery_and_identity_ok(bench: TwinBench) -> None:
    jb = _host(bench)
    found = jb.discover(0.5)
    assert sorted(found) == [1, 2]
    jb.check_identities(found)


@pytest.mark.parametrize(
    ("field", "ident"),
    [
        ("gear_ratio", ModuleIdentity(100.0, 2000, 17, 0.321)),
        ("motor_counts_per_rev", ModuleIdentity(101.0, 4096, 17, 0.321)),
        ("link_bits", ModuleIdentity(101.0, 2000, 19, 0.321)),
        ("torque_constant_nm_per_a", ModuleIdentity(101.0, 2000, 17, 0.3)),
        ("protocol_version", ModuleIdentity(101.0, 2000, 17, 0.321, protocol_version=1)),
    ],
)
def test_identity_mismatch_names_node_and_field(bench: TwinBench, field: str, ident: ModuleIdentity) -> None:
    jb = _host(bench, (IDENT, ident))
    with pytest.raises(IdentityMismatch) as info:
        jb.check_identities(jb.discover(0.5))
    assert info.value.node == 2 and info.value.field == field
    assert "node 2 (joint2)" in str(info.value) and field in str(info.value)


def test_silent_module_is_named(bench: TwinBench) -> None:
    bench.silent.add(2)
    jb = _host(bench)
    with pytest.raises(LookupError, match="node 2"):
        jb.check_identities(jb.discover(0.2))


def test_cycle_reads_both_and_commands_apply(bench: TwinBench) -> None:
    jb = _host(bench)
    jb.nmt(NmtCommand.ENABLE)
    assert all(tw.state is ModuleState.ENABLED for tw in bench.twins)
    for k in range(1, 30):
        readout = jb.cycle_read(time.perf_counter() + 0.1)
        assert readout.complete and readout.seq == k
        assert readout.motor_counts == [7 * k, 7 * k] and readout.link_counts == [-7 * k, -7 * k]
        jb.write_currents([0.5, -0.25])
    assert [tw.applied_current_a for tw in bench.twins] == [0.5, -0.25]
    assert all(tw.counters.stale_commands == 0 for tw in bench.twins)


def test_missing_module_is_reported_not_invented(bench: TwinBench) -> None:
    jb = _host(bench)
    jb.cycle_read(time.perf_counter() + 0.1)
    bench.silent.add(2)
    readout = jb.cycle_read(time.perf_counter() + 0.05)
    assert readout.missing_nodes == (2,)
    assert readout.motor_counts[1] is None and readout.link_counts[1] is None
    assert readout.motor_counts[0] is not None


def test_unpumped_deadline_is_respected() -> None:
    """Without a pump (real bus), a silent bus returns at the deadline with everyone missing."""
    channel = f"jb-test-{next(_chan)}"
    bus = open_bus(BusConfig("virtual", channel))
    jb = JointBus(bus, [ModuleSpec(1, "j", IDENT)])
    t0 = time.perf_counter()
    readout = jb.cycle_read(t0 + 0.02)
    elapsed = time.perf_counter() - t0
    bus.shutdown()
    assert readout.missing_nodes == (1,)
    assert 0.015 < elapsed < 1.0


def test_late_feedback_is_not_taken_for_the_next_cycle(bench: TwinBench) -> None:
    jb = _host(bench)
    bench.silent.add(2)
    jb.cycle_read(time.perf_counter() + 0.05)  # node 2 silent this cycle
    bench.silent.clear()
    # node 2's late reply to the previous SYNC arrives now, before the next SYNC
    bench.dev_bus.send(can.Message(arbitration_id=0x182, data=bytes(8), is_extended_id=False))
    readout = jb.cycle_read(time.perf_counter() + 0.05)
    assert readout.complete
    assert jb.counters.stale_feedback == 1
    assert readout.motor_counts[1] == readout.motor_counts[0]  # the fresh value, not the stale zero


def test_foreign_and_malformed_frames_are_counted(bench: TwinBench) -> None:
    jb = _host(bench)
    bench.dev_bus.send(can.Message(arbitration_id=0x555, data=b"\x01", is_extended_id=False))
    bench.dev_bus.send(can.Message(arbitration_id=0x181, data=b"\x01\x02", is_extended_id=False))
    bench.dev_bus.send(can.Message(arbitration_id=0x12345, data=b"", is_extended_id=True))
    jb.cycle_read(time.perf_counter() + 0.05)
    assert jb.counters.foreign_frames >= 2 and jb.counters.malformed_frames == 1


def test_unwrap_across_the_24_bit_wire_wrap() -> None:
    u = Unwrapper()
    start = (1 << 23) - 10
    values = [u.update(wrap_count(start + 5 * k)) for k in range(10)]
    assert values == [wrap_count(start)] + [wrap_count(start) + 5 * k for k in range(1, 10)]
    assert values[-1] > (1 << 23) - 10  # continued past i24 max instead of jumping to -2^23


@given(st.integers(-(1 << 40), 1 << 40), st.lists(st.integers(-(1 << 22), 1 << 22), max_size=50))
def test_unwrap_property(start: int, steps: list[int]) -> None:
    u = Unwrapper()
    first = u.update(wrap_count(start))
    true = start
    for s in steps:
        true += s
        assert u.update(wrap_count(true)) - first == true - start


def test_socketcan_on_a_kernel_without_can_names_the_userspace_bus() -> None:
    try:
        bus = open_bus(BusConfig("socketcan", "vcan0"))
    except BusOpenError as exc:
        assert "mrm-hil bus" in str(exc) or "ip link add" in str(exc)
    else:  # a machine with vcan0: the code path works for real
        bus.shutdown()


def test_bus_kwargs_always_ignore_user_config() -> None:
    for iface in ("socketcan", "virtual", "socketcand", "pcan"):
        kw = bus_kwargs(BusConfig(iface, "x", options={"ignore_config": False}))
        assert kw["ignore_config"] is True
    assert bus_kwargs(BusConfig("socketcand", "vcan0"))["host"] == "127.0.0.1"


def test_unreachable_hub_is_a_clear_error() -> None:
    with pytest.raises(BusOpenError, match="mrm-hil bus"):
        open_bus(BusConfig("socketcand", "vcan0", port=1))


class _HandBus:
    """A host JointBus for nodes 1 and 2 and the modules' end of the bus, frames written by hand."""

    def __init__(self) -> None:
        channel = f"jb-test-{next(_chan)}"
        self.dev = open_bus(BusConfig("virtual", channel))
        self.host = open_bus(BusConfig("virtual", channel))
        specs = [ModuleSpec(n, f"joint{n}", IDENT) for n in (1, 2)]
        self.jb = JointBus(self.host, specs, pump=lambda: None)  # pumped: collect takes what is queued

    def feedback(self, node: int, seq: int, counts: int) -> None:
        fid, data = encode_feedback(node, counts, -counts, seq)
        self.dev.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))

    def cycle(
        self, before: list[tuple[int, int, int]], after: list[tuple[int, int, int]], seq: int | None = None
    ) -> CycleReadout:
        """FEEDBACK (node, seq, counts) queued before this cycle's SYNC(seq), then after it; its readout.

        As the daemon's loop: no drain before the SYNC, what queued is read by `collect`."""
        for f in before:
            self.feedback(*f)
        self.jb.send_sync(seq)
        for f in after:
            self.feedback(*f)
        return self.jb.collect(time.perf_counter() + 0.05)

    def close(self) -> None:
        self.dev.shutdown()
        self.host.shutdown()


def test_a_set_completed_late_is_the_next_cycles_delayed_sample_once_and_never_mixed() -> None:
    hb = _HandBus()
    try:
        r = hb.cycle([], [(1, 1, 10)])  # node 2 late: no earlier set to fall back on
        assert r.missing_nodes == (2,) and not r.delayed and not r.has_sample
        # node 2's reply to SYNC 1 comes before SYNC 2 (read in its collect); SYNC 2's is late again
        r = hb.cycle([(2, 1, 20)], [(1, 2, 11)])
        assert r.missing_nodes == (2,) and r.delayed and r.has_sample
        assert r.seq == 2 and r.sample_seq == 1
        assert r.motor_counts == [10, 20] and r.link_counts == [-10, -20]  # both latched at SYNC 1
        # ... the reply to SYNC 2 comes after SYNC 3, in its collect: SYNC 2's set is sample 3's
        r = hb.cycle([], [(2, 2, 21), (1, 3, 12)])
        assert r.delayed and r.sample_seq == 2 and r.motor_counts == [11, 21]
        # no reply to SYNC 3 from node 2 at all: nothing to fall back on, the loop holds
        r = hb.cycle([], [(1, 4, 13)])
        assert not r.delayed and not r.has_sample and r.silent_nodes == (2,)
        # a reply two periods old (SYNC 3's, after SYNC 5) completes nothing
        r = hb.cycle([], [(2, 3, 22), (1, 5, 14)])
        assert not r.delayed and r.missing_nodes == (2,)
        # a set used fresh is never used again
        r = hb.cycle([], [(1, 6, 15), (2, 6, 25)])
        assert r.complete and r.has_sample and not r.delayed and r.sample_seq == 6
        r = hb.cycle([(2, 6, 25)], [(1, 7, 16)])  # a duplicate of SYNC 6's, then node 2 late
        assert not r.delayed and r.missing_nodes == (2,)
        assert hb.jb.counters.delayed_samples == 2
        assert hb.jb.counters.stale_feedback == 4
    finally:
        hb.close()


def test_a_delayed_sample_is_at_most_two_periods_old_and_carries_its_own_seq() -> None:
    """After a period left out or skipped (SYNC 0, then 2) the previous SYNC's set is two periods
    old: still a delayed sample, latched at the seq it names (the estimator's interval follows it),
    never taken for one period old. Three periods old (SYNC 2, then 5): not used."""
    hb = _HandBus()
    try:
        hb.cycle([], [(1, 65535, 10)], seq=65535)  # node 2 late; across the 16-bit wrap
        r = hb.cycle([(2, 65535, 20)], [(1, 0, 11)], seq=0)
        assert r.delayed and r.sample_seq == 65535 and r.motor_counts == [10, 20]
        r = hb.cycle([(2, 0, 21)], [(1, 2, 12)], seq=2)  # period 1 left out
        assert r.delayed and r.sample_seq == 0 and r.motor_counts == [11, 21]
        r = hb.cycle([(2, 2, 22)], [(1, 5, 13)], seq=5)  # periods 3 and 4 skipped
        assert not r.delayed and not r.has_sample
    finally:
        hb.close()

"""`mrm-hil emulate --serve-bus`: the hub and the modules in one process (virtual_bus.hosted).

A real hub on loopback with the hosted emulator on its event loop, driven by the project's
socketcand client as any host is; then the user's two-process chain with the daemon.
"""

from __future__ import annotations

import asyncio
import multiprocessing as mp
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import can
import pytest
from support import CLI, CONFIG, ROOT, free_port, wait_until

from drivers.bus import BusConfig, open_bus
from drivers.codec import (
    Announce,
    Feedback,
    decode_device_frame,
    encode_current_cmd,
    encode_nmt,
    encode_sync,
)
from drivers.protocol import FEEDBACK_BASE, SYNC_ID, FaultFlag, ModuleState, NmtCommand
from service.config import load_config
from service.harness.lockstep import make_emulator
from virtual_bus.emulator import Emulator
from virtual_bus.hosted import HostedEmulator
from virtual_bus.hub import Hub, HubConfig, run_event_loop


@dataclass
class Hosted:
    port: int
    emulator: Emulator
    loop: asyncio.AbstractEventLoop  # the hub's, in its thread


@pytest.fixture
def hosted() -> Iterator[Hosted]:
    """A hub with the emulator hosted on its event loop, in a thread."""
    cfg = load_config(CONFIG, ["emulator.settle_s=0.0", 'emulator.time_source="wall"'])
    emu = make_emulator(cfg, None)
    ready, port = threading.Event(), [0]
    stop: list[asyncio.Event] = []
    loops: list[asyncio.AbstractEventLoop] = []

    async def main() -> None:
        hub = Hub(HubConfig(port=0, unix_socket=False))
        await hub.start()
        member = HostedEmulator(hub, emu)
        emu.boot()
        stop.append(asyncio.Event())
        loops.append(asyncio.get_running_loop())
        port[0] = hub.port
        ready.set()
        await stop[0].wait()
        member.shutdown()
        await hub.stop()

    th = threading.Thread(target=run_event_loop, args=(main(),), daemon=True)
    th.start()
    assert ready.wait(30), "hub did not start"
    try:
        yield Hosted(port[0], emu, loops[0])
    finally:
        loops[0].call_soon_threadsafe(stop[0].set)
        th.join(10)
        emu.arm.close()


def _host(port: int) -> can.BusABC:
    return open_bus(BusConfig("mrm_socketcand", "vcan0", port=port))


def _send(bus: can.BusABC, frame: tuple[int, bytes]) -> None:
    bus.send(can.Message(arbitration_id=frame[0], data=frame[1], is_extended_id=False))


def _collect(bus: can.BusABC, window_s: float) -> list[object]:
    got: list[object] = []
    deadline = time.monotonic() + window_s
    while (left := deadline - time.monotonic()) > 0:
        msg = bus.recv(timeout=left)
        if msg is not None and (f := decode_device_frame(msg.arbitration_id, bytes(msg.data))) is not None:
            got.append(f)
    return got


def _joined(port: int) -> can.BusABC:
    """A host on the hub that both modules have answered (IDENTIFY until they announce: a new
    member hears the bus only after the hub's join grace)."""
    bus = _host(port)
    announced: set[int] = set()
    deadline = time.monotonic() + 10
    while announced != {1, 2} and time.monotonic() < deadline:
        _send(bus, encode_nmt(NmtCommand.IDENTIFY, 0))
        announced |= {f.node for f in _collect(bus, 0.05) if isinstance(f, Announce)}
    assert announced == {1, 2}
    return bus


def test_a_host_over_tcp_gets_announce_and_each_syncs_feedback(hosted: Hosted) -> None:
    emu = hosted.emulator
    bus = _joined(hosted.port)
    try:
        for seq in (7, 8, 9):
            _send(bus, encode_sync(seq))
            replies: list[Feedback] = []
            deadline = time.monotonic() + 5
            while {f.node for f in replies if f.seq == seq} != {1, 2} and time.monotonic() < deadline:
                replies += [f for f in _collect(bus, 0.01) if isinstance(f, Feedback)]
            assert {f.node for f in replies if f.seq == seq} == {1, 2}, replies
            assert all(f.seq == seq for f in replies), replies  # none for a SYNC it was not sent
        assert emu.stats.frames_in >= 5
    finally:
        bus.shutdown()


def test_frames_for_nobody_here_never_reach_the_hosted_modules(hosted: Hosted) -> None:
    """The two-process layout filters by ID as `mrm-hil emulate` does: a foreign frame, another
    node's command and a FEEDBACK are dropped; the SYNC after them is answered."""
    emu = hosted.emulator
    bus = _joined(hosted.port)
    try:
        handled = emu.stats.frames_in
        for frame in ((0x123, b"\x00"), encode_current_cmd(5, 0.1, 11), (0x181, bytes(8)), encode_sync(11)):
            _send(bus, frame)
        replies: list[Feedback] = []
        deadline = time.monotonic() + 5
        while {f.node for f in replies if f.seq == 11} != {1, 2} and time.monotonic() < deadline:
            replies += [f for f in _collect(bus, 0.01) if isinstance(f, Feedback)]
        assert {f.node for f in replies if f.seq == 11} == {1, 2}
        assert emu.stats.frames_in - handled == 1  # the SYNC alone
    finally:
        bus.shutdown()


def test_every_member_sees_a_sync_before_the_modules_reply_to_it(hosted: Hosted) -> None:
    """The modules answer inside the hub's fan-out of the SYNC; a tool on the bus must still see
    the SYNC first, as on a wire (the hub's one order)."""
    host, tool = _joined(hosted.port), _joined(hosted.port)
    try:
        while tool.recv(timeout=0.05) is not None:  # the ANNOUNCEs of the host's IDENTIFY
            pass
        _send(host, encode_sync(41))
        seen: list[int] = []
        deadline = time.monotonic() + 5
        while len(seen) < 3 and time.monotonic() < deadline:
            msg = tool.recv(timeout=0.05)
            if msg is not None and msg.arbitration_id in (SYNC_ID, FEEDBACK_BASE + 1, FEEDBACK_BASE + 2):
                seen.append(msg.arbitration_id)
        assert seen[:1] == [SYNC_ID] and sorted(seen[1:3]) == [FEEDBACK_BASE + 1, FEEDBACK_BASE + 2], seen
    finally:
        host.shutdown()
        tool.shutdown()


def _commanding_host(port: int, cycles: int) -> None:
    """Another process (as a host is): join, ENABLE both modules, SYNC and a zero command for
    each at 1 kHz, DISABLE. In this test's process it would share the GIL with the hub it tests."""
    bus = _joined(port)
    try:
        for node in (1, 2):
            _send(bus, encode_nmt(NmtCommand.ENABLE, node))
        next_s = time.monotonic()
        for seq in range(1, cycles + 1):
            _send(bus, encode_sync(seq))
            for node in (1, 2):
                _send(bus, encode_current_cmd(node, 0.0, seq))
            next_s += 1e-3
            time.sleep(max(0.0, next_s - time.monotonic()))  # the host's 1 kHz pace
            while bus.recv(timeout=0.0) is not None:  # keep up with the replies
                pass
        _send(bus, encode_nmt(NmtCommand.DISABLE, 0))
    finally:
        bus.shutdown()


@pytest.mark.wall_time
def test_a_hold_up_of_the_process_does_not_trip_the_watchdogs_of_a_host_that_kept_commanding(
    hosted: Hosted,
) -> None:
    """The hub's event loop is held 50 ms (more than the 20 ms watchdog) while the host goes on
    at 1 kHz: the frames that waited in the socket act from where the physics stopped, so the
    modules see every command and stay ENABLED until the host's DISABLE (catching up first
    tripped both watchdogs)."""
    emu = hosted.emulator
    host = mp.get_context("spawn").Process(target=_commanding_host, args=(hosted.port, 400))
    host.start()
    try:
        wait_until(lambda: all(t.state is ModuleState.ENABLED for t in emu.twins), 60, "ENABLED")
        enabled_at = emu.stats.frames_in
        wait_until(lambda: emu.stats.frames_in >= enabled_at + 150, 10, "50 cycles enabled")
        hosted.loop.call_soon_threadsafe(time.sleep, 0.05)  # the hold-up, in the hub's thread
        held_at = emu.stats.frames_in
        host.join(60)
        assert host.exitcode == 0
        assert emu.stats.frames_in > held_at + 150  # the host commanded on after the hold-up
        assert emu.stats.stalls >= 1  # the hosted emulator saw its hold-up
        trips = [tr for tr in emu.transitions if tr.faults & FaultFlag.WATCHDOG]
        assert trips == [], trips
        wait_until(lambda: all(t.state is ModuleState.DISABLED for t in emu.twins), 5, "the host's DISABLE")
    finally:
        if host.is_alive():
            host.kill()
            host.join(10)


def test_serve_bus_refuses_what_it_cannot_serve() -> None:
    for extra, said in (
        (["--serve-bus", "--time", "sync"], "wall time"),
        (["--serve-bus", "--set", 'bus.interface="virtual"'], "mrm_socketcand"),
        (["--serve-bus", "--set", 'bus.host="0.0.0.0"'], "0.0.0.0"),
        (["--status-interval", "2"], "needs --serve-bus"),
    ):
        r = subprocess.run(
            [*CLI, "emulate", "--rt-priority", "0", *extra],
            capture_output=True, text=True, cwd=ROOT, timeout=120,
        )  # fmt: skip
        assert r.returncode == 2, r.stdout + r.stderr
        assert said in r.stderr, r.stderr


@pytest.mark.wall_time
def test_the_daemon_drives_the_two_process_chain(tmp_path: Path) -> None:
    """The user's layout: `emulate --serve-bus`, then `run --enable` on the same [bus]."""
    port = free_port()
    on_port = ["--set", f"bus.port={port}"]
    log = tmp_path / "emulate.log"
    with log.open("w") as f:
        emu = subprocess.Popen(
            [*CLI, "emulate", "--serve-bus", *on_port, "--set", "emulator.settle_s=0.3"],
            stdout=f, stderr=subprocess.STDOUT, cwd=ROOT,
        )  # fmt: skip
    try:
        wait_until(lambda: "mrm-hil bus: listening" in log.read_text(), 30, "the hosted hub")
        calm = [
            "--controller", "pd", "--set", "controller.pd.lambda_=30",
            "--set", "loop.missing_cycles_limit=100", "--set", "loop.late_cycles_limit=100",
            "--set", "loop.enable_confirm_s=1.0",
        ]  # fmt: skip
        r = subprocess.run(
            [*CLI, "run", "--enable", "--duration", "3", *on_port, *calm],
            capture_output=True, text=True, cwd=ROOT, timeout=120,
        )  # fmt: skip
        out = r.stdout + r.stderr
        assert r.returncode == 0, out
        assert "disabled → enabled" in out and "[fault]" not in out, out
    finally:
        emu.terminate()
        try:
            emu.wait(20)
        except subprocess.TimeoutExpired:
            emu.kill()
            raise
    text = log.read_text()
    assert "1:ENABLED 2:ENABLED" in text, text[-2000:]
    assert "hub: stopped" in text


@pytest.mark.wall_time
def test_a_hold_up_with_no_sync_waiting_is_left_out_unless_it_follows_one_too_soon(hosted: Hosted) -> None:
    """The whole chain frozen at once: no SYNC waited in the socket to carry the physics through
    the hold-up. Caught up afterwards, the frozen time came between two SYNCs the host put a
    period apart (velocity faults of a joint at 0.1 rad/s) or, longer than the modules' 20 ms
    watchdog, tripped it: it is left out, however long (HoldUps). A second hold-up before the
    physics lived as long as the first (a watchdog period at most) is caught up, so a host silent
    that long trips the watchdogs however often this process is held up."""
    emu = hosted.emulator
    wait_until(lambda: emu.now_s > 0.2, 10, "the emulator stepping in wall time")

    def lag_s() -> float:
        return (time.monotonic() - wall0_s) - (emu.now_s - physics0_s)

    physics0_s, wall0_s, before_s = emu.now_s, time.monotonic(), emu.stats.dropped_s  # start-up's
    hosted.loop.call_soon_threadsafe(time.sleep, 0.06)  # the hold-up, in the hub's thread
    wait_until(lambda: emu.stats.dropped_s > before_s, 10, "the hold-up left out")
    wait_until(lambda: time.monotonic() > wall0_s + 0.2, 1, "0.2 s of wall time")
    dropped_s = emu.stats.dropped_s - before_s
    assert 0.05 <= dropped_s < 0.07  # the 60 ms, less what the timer stepped before it
    assert lag_s() > 0.9 * dropped_s  # left out, never caught up (else 0, give or take a ms)

    def twice() -> None:  # held, the timer steps a few ms on time, held again
        time.sleep(0.03)
        hosted.loop.call_later(0.008, time.sleep, 0.03)

    stalls = emu.stats.stalls
    hosted.loop.call_soon_threadsafe(twice)
    wait_until(lambda: emu.stats.stalls >= stalls + 2, 10, "both hold-ups seen")
    wait_until(lambda: time.monotonic() > wall0_s + 0.5, 1, "0.5 s of wall time")
    dropped_twice_s = emu.stats.dropped_s - before_s
    assert 0.02 <= dropped_twice_s - dropped_s < 0.04  # the first left out, the second not ...
    assert lag_s() < dropped_twice_s + 0.01  # ... it was caught up (else the lag grows by 30 ms)

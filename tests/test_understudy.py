"""The emulator's understudy (virtual_bus/wall_serve.py): the modules keep answering while the
thread that usually serves them is held, as a vCPU the hypervisor holds would hold it."""

from __future__ import annotations

import contextlib
import gc
import itertools
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

import can
import pytest
from support import processes, user_chain, wait_until

from drivers.bus import open_bus
from drivers.codec import Feedback, decode_device_frame, encode_sync
from drivers.socketcand import SocketcandBus
from service.config import load_config
from service.harness.lockstep import make_emulator
from service.rtsched import side_cpus
from virtual_bus import wall_serve
from virtual_bus.hub import HubConfig, HubThread
from virtual_bus.wall_serve import WallServe

CFG = Path(__file__).resolve().parents[1] / "config" / "mrm2.toml"
WARM_UP = 20  # SYNCs answered one at a time first
SYNCS = 170
HOLD = range(60, 110)  # the SYNCs sent while the lead is held: 50 ms


class _HeldLead:
    """Holds the lead thread where it waits for frames, between `hold()` and `release()`, as a
    hypervisor holding its vCPU would: it sleeps on, the GIL free, whatever comes. With an
    understudy the lead waits in `wait_for_frames`; without one it waits in the bus's `recv`."""

    def __init__(self) -> None:
        self.lead: int | None = None
        self._held, self._released = threading.Event(), threading.Event()
        self.entered = threading.Event()

    def hold(self) -> None:
        self._held.set()

    def release(self) -> None:
        self._released.set()

    def gate(self) -> None:
        if threading.get_ident() == self.lead and self._held.is_set() and not self._released.is_set():
            self.entered.set()
            self._released.wait(10)

    def around_wait(self, wait: Callable[[can.BusABC, float], None]) -> Callable[[can.BusABC, float], None]:
        def held_wait(bus: can.BusABC, timeout_s: float) -> None:
            self.gate()
            wait(bus, timeout_s)

        return held_wait

    def around_recv(self, recv: Callable[..., can.Message | None]) -> Callable[..., can.Message | None]:
        def held_recv(timeout: float | None = None) -> can.Message | None:
            if timeout:  # the wait, not a read of what is already there
                self.gate()
            return recv(timeout=timeout)

        return held_recv


def _feedback_gaps_while_held(
    understudy: bool, monkeypatch: pytest.MonkeyPatch
) -> tuple[float, WallServe, int]:
    """SYNCs every 1 ms to the emulator over the userspace bus, its lead held for `HOLD`; returns
    the longest silence between FEEDBACK frames, the serve loop, and the lead's count at release."""
    held = _HeldLead()
    monkeypatch.setattr(wall_serve, "wait_for_frames", held.around_wait(wall_serve.wait_for_frames))
    with HubThread(HubConfig(port=0)) as hub:
        cfg = load_config(
            CFG, ["emulator.settle_s=0.3", 'emulator.time_source="wall"', f"bus.port={hub.port}"]
        )
        emu_bus, host = open_bus(cfg.bus.to_bus_config()), open_bus(cfg.bus.to_bus_config())
        assert isinstance(host, SocketcandBus)
        emu = make_emulator(cfg, emu_bus)
        emu_bus.set_filters(emu.acceptance_filters())
        monkeypatch.setattr(emu_bus, "recv", held.around_recv(emu_bus.recv))
        emu.boot()
        gc.collect()  # as `mrm-hil emulate` freezes its heap: no collection of older garbage mid-run
        gc.disable()
        stop = threading.Event()
        serve = WallServe(emu, stop)

        def lead() -> None:
            held.lead = threading.get_ident()
            serve.run(os.sched_getaffinity(0) if understudy else None)

        arrivals: list[float] = []

        def listen() -> None:
            while not stop.is_set():
                msg = host.recv(timeout=0.05)
                if msg is not None and isinstance(
                    decode_device_frame(msg.arbitration_id, msg.data), Feedback
                ):
                    arrivals.append(time.monotonic())

        threads = [threading.Thread(target=lead), threading.Thread(target=listen)]
        for t in threads:
            t.start()
        lead_at_release = 0
        try:
            for seq in range(1, WARM_UP + 1):  # both modules answering before the clock starts
                host.send_frames([encode_sync(seq)])
                deadline = time.monotonic() + 5
                while len(arrivals) < 2 * seq and time.monotonic() < deadline:
                    time.sleep(0.0005)  # waiting for the replies, with a deadline
            del arrivals[:]
            for seq in range(WARM_UP + 1, SYNCS + 1):
                if seq == HOLD.start:
                    held.hold()
                if seq == HOLD.stop:
                    lead_at_release = serve.lead_served
                    held.release()
                host.send_frames([encode_sync(seq)])
                time.sleep(0.001)  # the host's period (pacing, not synchronisation)
            assert held.entered.is_set(), "the lead was never held"
            deadline = time.monotonic() + 5
            while len(arrivals) < 2 * (SYNCS - WARM_UP) and time.monotonic() < deadline:
                time.sleep(0.005)  # the last replies, with a deadline
        finally:
            gc.enable()
            stop.set()
            held.release()
            for t in threads:
                t.join(10)
            emu.arm.close()
            emu_bus.shutdown()
            host.shutdown()
        paced = SYNCS - WARM_UP
        assert len(arrivals) == 2 * paced, f"{len(arrivals)} FEEDBACK frames for {paced} SYNCs to 2 modules"
        gap_s = max(b - a for a, b in itertools.pairwise(arrivals))
        return gap_s, serve, lead_at_release


@pytest.mark.wall_time
def test_the_understudy_answers_every_sync_while_the_lead_is_held(monkeypatch: pytest.MonkeyPatch) -> None:
    gap_s, serve, lead_at_release = _feedback_gaps_while_held(True, monkeypatch)
    stats = serve.emu.stats
    assert gap_s < 0.010, f"the modules fell silent {gap_s * 1e3:.1f} ms with the understudy"
    assert stats.takeovers >= 1 and stats.understudy_served > 0
    assert serve.lead_served > lead_at_release, "the lead did not take its loop back"


@pytest.mark.wall_time
def test_without_the_understudy_a_held_lead_silences_the_modules(monkeypatch: pytest.MonkeyPatch) -> None:
    gap_s, _, _ = _feedback_gaps_while_held(False, monkeypatch)
    assert gap_s > 0.040, f"the longest silence was {gap_s * 1e3:.1f} ms: the lead was not held"


def test_mrm_hil_emulate_in_wall_time_has_its_understudy_on_the_hosts_cpu(tmp_path: Path) -> None:
    """As a user starts it for real-time HIL: `mrm-hil emulate --time wall` under SCHED_FIFO, the
    config's `chain_cpu = "host"`: one thread of it (the understudy) runs on the host's CPU at the
    emulator's priority, the lead stays free."""
    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("one CPU: the understudy would share it with the lead")
    with user_chain(tmp_path, "--time=wall") as port:
        (emulator,) = processes(port, "emulate")
        fifo = os.SCHED_FIFO | os.SCHED_RESET_ON_FORK  # as rtsched sets it: children start normal
        if os.sched_getscheduler(emulator) != fifo:
            pytest.skip(f"real time not granted here: {(tmp_path / 'emulate.log').read_text()}")
        host_cpu = side_cpus("host", "host")

        def pinned() -> list[int]:
            found = []
            for tid in map(int, os.listdir(f"/proc/{emulator}/task")):
                with contextlib.suppress(ProcessLookupError):  # a thread that ended meanwhile
                    if os.sched_getaffinity(tid) == host_cpu:
                        found.append(tid)
            return found

        wait_until(lambda: bool(pinned()), 20, "a thread of the emulator on the host's CPU")
        (understudy,) = pinned()
        assert os.sched_getscheduler(understudy) == fifo
        assert os.sched_getparam(understudy).sched_priority == os.sched_getparam(emulator).sched_priority
        assert os.sched_getaffinity(emulator) == os.sched_getaffinity(0)  # the lead: free

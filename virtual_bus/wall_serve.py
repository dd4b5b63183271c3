"""The emulator's serve loop in wall time, and its understudy: a thread that serves the modules
while the vCPU of the one that usually does is held by the host.

WHY the understudy: on a VM the host now and then holds one vCPU for 5-45 ms. When that is the
modules' vCPU while they sleep, the SYNC that should wake them is queued on it and waits: a
woken SCHED_FIFO task stays on the CPU it last ran on unless that CPU runs something of higher
priority, and the kernel's RT pull only takes tasks from a CPU with two runnable. The daemon on
the other vCPU runs on and counts three SYNCs without FEEDBACK: the `feedback_missing` stop that
was most of the chain's stops (docs/realtime.md, fourteenth and fifteenth rounds). The
understudy is a second thread of this process on another CPU (the host's). Every `CHECK_S` it
looks: when the lead served nothing since the last look and frames wait, it serves them itself,
with the same iteration, until the lead serves again (the lead serves at least twice a period:
each SYNC, each command batch). Both threads serve under one lock,
so the modules' state has one owner at a time and the accounting of hold-ups (`HoldUps`) sees
the serving, not a thread: time the understudy served is time the modules lived.

What it cannot do: a lead held while it runs Python holds the GIL (and the serve lock), and then
the understudy waits with it (one or two holds in ten, measured). And the understudy takes the
GIL for each look: preempted there by the daemon or the hub, which share its CPU at higher
priorities, it keeps the lead from Python for that while. A bus it can watch needs a file
descriptor (SocketCAN, the userspace bus); python-can's `virtual` has none and runs as before.
"""

from __future__ import annotations

import contextlib
import os
import select
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import can

from virtual_bus.emulator import STALL_S, is_sync

if TYPE_CHECKING:
    from virtual_bus.emulator import Emulator

CHECK_S = 0.001  # how often the understudy looks: a lead silent a whole look with frames waiting is held
_BUS_ERRORS = (can.CanError, OSError)


def watchable(bus: can.BusABC) -> bool:
    """Whether another thread can tell, without reading, that frames wait on `bus`."""
    try:
        return bus.fileno() >= 0
    except (NotImplementedError, OSError, ValueError):
        return False


def frames_waiting(bus: can.BusABC) -> bool:
    """Frames read but not yet taken (the userspace bus parses a chunk at a time), or in the socket."""
    return bool(_parsed(bus)) or _readable(bus, 0.0)


def wait_for_frames(bus: can.BusABC, timeout_s: float) -> None:
    """Block until a frame waits on `bus` or `timeout_s` has passed, reading nothing (GIL released)."""
    if not _parsed(bus):
        _readable(bus, timeout_s)


def _parsed(bus: can.BusABC) -> int:
    """Frames the bus read and parsed but nobody took yet (the userspace bus's queue)."""
    return int(getattr(bus, "queued", 0))


def _readable(bus: can.BusABC, timeout_s: float) -> bool:
    try:
        ready, _, _ = select.select([bus], [], [], timeout_s)
    except (OSError, ValueError) as exc:  # a closed socket: what the bus's own recv would raise
        raise can.CanOperationError(f"bus unusable: {exc}") from exc
    return bool(ready)


class WallServe:
    """One wall-time serve loop of an `Emulator` (its `run` in `wall` mode), state shared by the
    lead thread and the understudy."""

    def __init__(
        self,
        emu: Emulator,
        stop: threading.Event,
        on_second: Callable[[Emulator], None] | None = None,
        reopen: Callable[[], can.BusABC | None] | None = None,
        on_bus: Callable[[str], None] | None = None,
    ) -> None:
        self.emu, self.stop = emu, stop
        self.on_second, self.reopen, self.on_bus = on_second, reopen, on_bus
        now = time.monotonic()
        self.wall0, self.sim0 = now, emu.now_s
        self.last = self.ran_s = now  # ran_s: when the last iteration's work ended
        self.next_report = now + 1.0
        self.lost_retry_s, self.retry_at = 0.0, 0.0
        self.lock = threading.Lock()  # one iteration at a time: the modules' state has one owner
        self.served = 0  # iterations served, by either thread
        self.lead_served = 0  # by the lead alone: the understudy yields when it moves
        self._done = threading.Event()
        self._understudy_error: BaseException | None = None

    # -- the lead ----------------------------------------------------------------------
    def run(self, understudy_cpus: set[int] | None = None) -> None:
        """Serve until `stop` is set. With `understudy_cpus` (and a bus it can watch) the
        understudy runs there beside this thread."""
        # without an understudy the wait reads the frame, as it always did: one thread, one select
        watched = understudy_cpus is not None and watchable(self.emu.bus)
        understudy = None
        if watched and understudy_cpus is not None:
            # the lead's scheduling, which a new thread does not inherit (SCHED_RESET_ON_FORK)
            scheduling = (os.sched_getscheduler(0), os.sched_getparam(0))
            understudy = threading.Thread(
                target=self._understudy,
                args=(understudy_cpus, scheduling),
                name="emulator understudy",
                daemon=True,
            )
            understudy.start()
        try:
            while not self.stop.is_set():
                if self._understudy_error is not None:
                    raise RuntimeError("the emulator's understudy failed") from self._understudy_error
                self.iteration(lead=True, watched=watched)
        finally:
            self._done.set()
            if understudy is not None:
                understudy.join()

    def iteration(self, *, lead: bool, watched: bool) -> None:
        """Wait for a frame until the next physics step is due, then serve what came (or the step).

        Watched, the wait only watches the bus and the frame is read under the lock, so the
        other thread may serve it meanwhile; else the wait reads it (one thread only).
        """
        emu = self.emu
        step_s = emu.arm.step_s
        with self.lock:
            now = time.monotonic()
            if now - self.last > STALL_S:  # the loop never waits longer than a step: we were held up
                emu.stats.stalls += 1
                emu.stats.max_gap_s = max(emu.stats.max_gap_s, now - self.last)
            if now - self.ran_s > STALL_S:  # held up between the last iteration's work and this one
                emu.hold_ups.held(self.ran_s, now)
            self.last = now
            # Wait for a frame until the next physics step is due, so the physics is never a
            # whole step behind when a SYNC arrives: the reply then needs no catch-up first.
            due = self.wall0 + (emu.now_s - self.sim0) + step_s
            if lead and self.lost_retry_s and time.monotonic() >= self.retry_at:
                self._retry_bus()
            lost, served0 = bool(self.lost_retry_s), self.served
        msg: can.Message | None = None
        failure: BaseException | None = None
        waited_s = time.monotonic()
        try:
            if lost:  # no bus: keep the physics clock, nothing to read
                time.sleep(max(due - waited_s, 0.0))
            elif watched:
                wait_for_frames(emu.bus, max(due - waited_s, 0.0))
            else:
                msg = emu.bus.recv(timeout=max(due - waited_s, 0.0))
        except _BUS_ERRORS as exc:
            failure = exc
        with self.lock:
            if watched and not lost and failure is None:
                try:
                    msg = emu.bus.recv(timeout=0.0)
                except _BUS_ERRORS as exc:
                    failure = exc
            # held up in the wait, which returns by `due` or at once when already late; not if the
            # other thread served meanwhile (the modules lived that time)
            woke_s = time.monotonic()
            if failure is None and self.served == served0 and woke_s - max(due, waited_s) > STALL_S:
                emu.hold_ups.held(max(due, waited_s), woke_s)
            if failure is not None:
                if not lead:
                    raise _LeaveItToTheLead from failure
                self._lose_bus(failure)
            self._serve(msg)
            self.served += 1
            if lead:
                self.lead_served += 1

    def _serve(self, msg: can.Message | None) -> None:
        emu = self.emu
        until = time.monotonic()
        worked_s, cpu_s = until, time.thread_time()  # for a hold-up in the work below
        bus_s = None if msg is None else emu.bus_time_s(msg)
        if bus_s is not None:
            # A frame acts at the time the bus carried it, not when this process got round to
            # reading it: a stall of the emulator must not look like a host that stopped
            # commanding (the watchdogs would trip) or move when a command took effect. Never
            # ahead of now; a frame older than the physics (or with no timestamp) acts at once.
            until = min(until, bus_s)
        physics_wall_s = self.wall0 + (emu.now_s - self.sim0)
        # time held up with nothing on the bus (up to this frame, or now): not lived
        left_out_s = emu.hold_ups.leave_out_between(emu.now_s, physics_wall_s, until)
        self.wall0 += left_out_s
        emu.stats.dropped_s += left_out_s
        emu.catch_up(until - physics_wall_s - left_out_s)
        if msg is not None:
            emu.handle(msg)
            if is_sync(msg):
                emu.look_ahead()
        if self.on_second is not None and time.monotonic() >= self.next_report:
            self.next_report += 1.0
            self.on_second(emu)
        self.ran_s = time.monotonic()
        not_run_s = (self.ran_s - worked_s) - (time.thread_time() - cpu_s)
        if not_run_s > STALL_S:  # held up in the work: its wall time not run
            emu.hold_ups.held(self.ran_s - not_run_s, self.ran_s)

    # -- a lost bus (the lead's alone) -------------------------------------------------------
    def _lose_bus(self, exc: BaseException) -> None:
        if self.reopen is None:
            raise exc
        with contextlib.suppress(Exception):
            self.emu.bus.shutdown()
        self.lost_retry_s, self.retry_at = 0.1, time.monotonic() + 0.1
        if self.on_bus is not None:
            self.on_bus(f"lost: {exc}")

    def _retry_bus(self) -> None:
        bus = self.reopen() if self.reopen is not None else None
        if bus is None:
            self.lost_retry_s = min(2 * self.lost_retry_s, 3.2)
            self.retry_at = time.monotonic() + self.lost_retry_s
            return
        self.emu.bus, self.lost_retry_s = bus, 0.0
        if self.on_bus is not None:
            self.on_bus("back")

    # -- the understudy ------------------------------------------------------------------------
    def _understudy(self, cpus: set[int], scheduling: tuple[int, os.sched_param]) -> None:
        try:
            with contextlib.suppress(OSError):  # refused: it still serves, less usefully
                os.sched_setscheduler(0, *scheduling)
            with contextlib.suppress(OSError):
                os.sched_setaffinity(0, cpus)
            self._understudy_loop()
        except BaseException as exc:  # the lead raises it: a silent understudy would look like a held vCPU
            self._understudy_error = exc

    def _over(self) -> bool:
        return self.stop.is_set() or self._done.is_set()

    def _understudy_loop(self) -> None:
        """Every `CHECK_S`: if the lead served nothing since the last look and frames wait, its
        vCPU is held: serve until it serves again, and the frames already parsed (the lead may be
        asleep on a socket emptied meanwhile). A look at a lead that moved costs a wake-up, the
        GIL and a comparison, not a look at the bus (a `select` every 0.5 ms cost the emulator
        8-10 % of a CPU, docs/realtime.md)."""
        stats = self.emu.stats
        seen = self.lead_served
        while not self._over():
            time.sleep(CHECK_S)
            if (served := self.lead_served) != seen or self.lost_retry_s:
                seen = served
                continue
            try:
                waiting = frames_waiting(self.emu.bus)
            except _BUS_ERRORS:  # the bus is going: the lead finds out and reopens it
                waiting = False
            if not waiting:
                continue
            stats.takeovers += 1
            with contextlib.suppress(_LeaveItToTheLead):
                while not self._over() and (self.lead_served == seen or _parsed(self.emu.bus)):
                    self.iteration(lead=False, watched=True)
                    stats.understudy_served += 1
            seen = self.lead_served


class _LeaveItToTheLead(Exception):
    """The bus failed under the understudy: the lead reopens it."""

"""The emulator inside the hub's event loop: `mrm-hil emulate --serve-bus`, two processes, not three.

WHY: in the three-process chain a SYNC crosses four process hops before its FEEDBACK is back
(daemon → hub → emulator → hub → daemon), each a wake-up of a Python process on a loaded vCPU.
Here the modules hear a frame in the same call in which the hub read it, and their replies go
straight into the hub's fan-out: two hops, one process fewer to be held up, no GIL shared
between threads (everything runs on the event loop's thread). Other hosts and tools still join
over TCP as before; the modules behave exactly as in `emulate --time wall`.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Sequence

import can

from drivers.acceptance import AcceptFilter, frame_key
from virtual_bus.emulator import STALL_S, Emulator, is_sync
from virtual_bus.hub import Hub, format_ts

MAX_CATCH_UP_S = 0.01  # physics per timer callback at most (a hold-up HoldUps will not leave out)


class HostedEmulator:
    """A member of the hub (it receives the fan-out like a raw-mode client) and the emulator's bus.

    Frames from the hub act at the time the hub read them; between frames a timer steps the
    physics in wall time, as `Emulator.run` does in `wall` mode. Except after this process was
    held up (its timer overdue): the frames that waited in the socket meanwhile were sent during
    the hold-up, at times nobody recorded, so they act from where the physics stopped, each SYNC
    a period after the last. Catching up first would run the modules on without the commands the
    host did send, and trip their watchdogs on this process's stall (the three-process chain
    knows each frame's time from the hub's timestamp; here the hub stalled with us).

    What is still owed then is left out of the physics, not caught up (`HoldUps`: the modules did
    not live the time this process did not run; `stats.dropped_s`), unless its guard keeps it for
    a host that may really be silent (less physics since the last hold-up left out than that one
    took). Caught up, it came between two SYNCs that their sequence put a period apart: the next
    FEEDBACK showed up to 10 ms of motion as one period's (a velocity fault of a joint moving at
    0.1 rad/s, docs/realtime.md, ninth round), and a freeze of the whole chain longer than the
    modules' watchdog tripped it. Left out, the modules' latches stay as far apart as the host's
    SYNCs say, or closer (never a faster joint than the real one), and the process owes no
    physics on the CPU the host needs.
    """

    def __init__(self, hub: Hub, emulator: Emulator) -> None:
        self.hub, self.emulator = hub, emulator
        self.closed = False  # what Hub asks of a member
        self._loop = asyncio.get_running_loop()
        self._wall0, self._sim0 = time.monotonic(), emulator.now_s
        self._timer: asyncio.TimerHandle | None = None
        self._due_s = 0.0
        self._look_ahead_due = False
        self._deferred = False  # a held-up timer let the socket be read before catching up
        self._in_hold_up = False
        self._catching_up = False  # a hold-up not left out is being caught up: to the end
        # the modules' acceptance filter, as `mrm-hil emulate` sets it on its bus (11-bit IDs):
        # the hub hands this member only those frames
        self.accept: AcceptFilter | None = AcceptFilter.of((i, 0x7FF, False) for i in emulator.accepted_ids())
        emulator.bus = self  # type: ignore[assignment]  # its sends come back here
        hub.attach(self)
        self._arm_timer()

    # -- the hub's side --------------------------------------------------------------
    def deliver(self, payload: bytes) -> bool:
        """Frames the hub fans out: `< frame ID ts DATA >` lines, as a TCP member would read them,
        only those `accept` takes (the hub filtered them: no 29-bit, no foreign ID)."""
        for line in payload.split(b">"):
            fields = line.split()
            if len(fields) < 4 or fields[1] != b"frame":
                continue
            id_tok, data_hex = fields[2], fields[4] if len(fields) > 4 else b""
            can_id = int(id_tok, 16)
            msg = can.Message(
                arbitration_id=can_id,
                is_extended_id=False,
                data=bytes.fromhex(data_hex.decode()),
            )
            self._on_frame(msg)
        return True

    # -- the emulator's bus ------------------------------------------------------------
    def send_frames(self, frames: Sequence[tuple[int, bytes]]) -> None:
        ts = format_ts(time.time())
        lines, keys = [], []
        for arbitration_id, data in frames:
            self.hub.meter_frame(len(data), extended=False)
            keys.append(frame_key(arbitration_id, False))
            lines.append(b"< frame %03X %s %s >" % (arbitration_id, ts, data.hex().upper().encode()))
        self.hub.fanout(self, lines, keys)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.send_frames([(msg.arbitration_id, bytes(msg.data))])

    def shutdown(self) -> None:
        self.closed = True
        if self._timer is not None:
            self._timer.cancel()
        self.hub.detach(self)

    # -- time ------------------------------------------------------------------------
    def _catch_up(self, limit_s: float = math.inf) -> None:
        emu = self.emulator
        emu.catch_up(min((time.monotonic() - self._wall0) - (emu.now_s - self._sim0), limit_s))

    def _held_up(self, late_s: float) -> None:
        """Count a hold-up of this process once, however many frames and timers see it."""
        stats = self.emulator.stats
        if not self._in_hold_up:
            self._in_hold_up = True
            stats.stalls += 1
        stats.max_gap_s = max(stats.max_gap_s, late_s)

    def _on_frame(self, msg: can.Message) -> None:
        if self._look_ahead_due:  # a frame behind a SYNC in the same read: that period first
            self._after_sync()
        late_s = time.monotonic() - self._due_s
        if late_s > STALL_S:  # it waited in the socket: it acts from where the physics stopped
            self._held_up(late_s)
        else:
            self._in_hold_up = self._catching_up = False
            self._catch_up()
        self.emulator.handle(msg)
        if is_sync(msg):
            # the period's physics once the hub has passed the SYNC on to everyone else
            self._look_ahead_due = True
            self._loop.call_soon(self._after_sync)
        self._arm_timer()

    def _after_sync(self) -> None:
        if self._look_ahead_due and not self.closed:
            self._look_ahead_due = False
            try:
                self.emulator.look_ahead()
            finally:
                self._arm_timer()

    def _arm_timer(self) -> None:
        """Wake when the next physics step is due, unless a frame comes first.

        Rounded up to whole milliseconds: uvloop's timers have that resolution, and a shorter
        delay fired at once, before the step was due, again and again (a busy loop). Between
        SYNCs nothing needs a finer clock: `catch_up` takes every step that is due at once.
        """
        if self._timer is not None:
            self._timer.cancel()
        emu = self.emulator
        self._due_s = self._wall0 + (emu.now_s - self._sim0) + emu.arm.step_s
        delay_ms = math.ceil(max(self._due_s - time.monotonic(), 0.0) * 1e3)
        self._timer = self._loop.call_later(delay_ms / 1e3, self._tick)

    def _tick(self) -> None:
        if self.closed:
            return
        late_s = time.monotonic() - self._due_s
        if late_s > STALL_S:
            self._held_up(late_s)
            if not self._deferred:
                # Whatever waited in the sockets meanwhile must act first (`_on_frame`): give the
                # event loop one more pass to read it, whichever of timers and sockets it serves first.
                self._deferred = True
                self._timer = self._loop.call_later(0.0, self._tick)
                return
            self._leave_out_held_time()
        else:
            self._in_hold_up = self._catching_up = False
        self._deferred = False
        try:
            self._catch_up(MAX_CATCH_UP_S)  # a lag under STALL_S: the steps due in wall time
        finally:
            self._arm_timer()

    def _leave_out_held_time(self) -> None:
        """The physics clock resumes from where the physics stopped; it catches up instead when
        the last hold-up left out is less than a watchdog period of physics ago (`HoldUps`), and
        then to the end: the physics its catching up passes must not make the rest a new one."""
        if self._catching_up:
            return
        emu = self.emulator
        lag_s = (time.monotonic() - self._wall0) - (emu.now_s - self._sim0)
        left_out_s = emu.hold_ups.leave_out(emu.now_s, lag_s)
        self._wall0 += left_out_s
        emu.stats.dropped_s += left_out_s
        self._catching_up = lag_s > 0.0 and not left_out_s

"""A python-can bus between endpoints of one process, for lockstep co-simulation.

WHY not python-can's `virtual`: it deep-copies every message once per receiver on send and hands
frames over through a `queue.Queue` with its lock. In lockstep (`mrm-hil sim`, `experiment`,
`sweep`) that was about a quarter of a cycle (bench/bench_sim.py --profile). Here a receiver gets a
fresh `can.Message` built from the sender's fields (`data` as immutable bytes, so nothing is
shared that either side could change), through a deque; a receive with a timeout waits on a
condition instead of polling. Every frame still goes through a python-can bus object and the
project's codec, so lockstep exercises the same wire path as the hub.

Open it as `can.Bus(interface="mrm_inproc", channel=NAME)` (a python-can plugin, see
pyproject.toml) or `drivers.bus.open_bus(BusConfig("mrm_inproc", NAME))`.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Iterable, Sequence
from typing import Any

import can

_channels: dict[str, list[InProcessBus]] = {}
_lock = threading.Lock()  # guards _channels (endpoints come and go); frames need no lock


class InProcessBus(can.BusABC):
    def __init__(self, channel: Any = "mrm-inproc", **kwargs: Any) -> None:
        super().__init__(channel=channel, **kwargs)
        self.channel = str(channel)
        self.channel_info = f"in-process channel {self.channel}"
        self._rx: collections.deque[can.Message] = collections.deque()
        self._ready = threading.Condition()
        with _lock:
            self._peers = _channels.setdefault(self.channel, [])
            self._peers.append(self)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._deliver(
            ((msg.arbitration_id, bytes(msg.data)),),
            msg.is_extended_id,
            msg.is_remote_frame,
            msg.is_error_frame,
            msg.dlc,
        )

    def send_frames(self, frames: Iterable[tuple[int, bytes]]) -> None:
        """Standard data frames (id, data), in order: what `JointBus` and the emulator batch per cycle."""
        self._deliver(tuple(frames), False, False, False, None)

    def _deliver(
        self,
        frames: Sequence[tuple[int, bytes]],
        extended: bool,
        remote: bool,
        error: bool,
        dlc: int | None,
    ) -> None:
        if self not in self._peers:
            raise can.CanOperationError("the in-process bus is shut down")
        stamp = time.time()
        for peer in self._peers:
            if peer is self:
                continue
            rx = peer._rx
            for arbitration_id, data in frames:
                rx.append(
                    can.Message(
                        timestamp=stamp,
                        arbitration_id=arbitration_id,
                        is_extended_id=extended,
                        is_remote_frame=remote,
                        is_error_frame=error,
                        dlc=len(data) if dlc is None else dlc,
                        data=bytes(data),
                        channel=self.channel,
                        is_rx=True,
                    )
                )
            if peer._waiting:
                with peer._ready:
                    peer._ready.notify()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """BusABC.recv, minus its filter and log calls when a frame is queued and no filter is set."""
        if self._rx and self.filters is None:
            return self._rx.popleft()
        if timeout == 0.0 and not self._rx:
            return None
        return super().recv(timeout)

    _waiting = False

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._rx:
            return self._rx.popleft(), False
        if timeout == 0.0:
            return None, False
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._ready:
            self._waiting = True
            try:
                while not self._rx:
                    left = None if deadline is None else deadline - time.monotonic()
                    if left is not None and left <= 0.0:
                        return None, False
                    self._ready.wait(left)
            finally:
                self._waiting = False
        return self._rx.popleft(), False

    def shutdown(self) -> None:
        with _lock:
            if self in self._peers:
                self._peers.remove(self)
            if not self._peers:
                _channels.pop(self.channel, None)
        super().shutdown()

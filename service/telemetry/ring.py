"""A fixed-size shared-memory ring of cycle rows: the control loop writes, another process reads.

WHY: under CPython's GIL any thread that encodes or publishes telemetry in the loop's process can
delay a cycle by holding the interpreter (seen: jitter p99 2 ms with the publisher thread). The
loop writes one row of float64 per cycle into shared memory (a few slice copies, no allocation,
no system call) and a separate process encodes and publishes at its own pace.

Layout (native byte order, all 8-byte aligned), in one memfd (Linux) or any shared buffer:
    header  int64[8]: magic, version, capacity, width, head, tail, closed, layout hash
    seqs    int64[capacity]: the cycle seq each slot holds, -1 while it is being written
    rows    float64[capacity, width]
`head` is the next seq to write (the writer's only shared store besides the slot); `tail` is the
next seq the reader will read (the reader's only store), so a writer may wait for space
(lockstep) or overwrite (real time: the reader then sees the gap and counts the drop).

Per slot the writer stores seq = -1, the row, then seq; the reader copies the row and accepts it
only if the slot held the expected seq before and after the copy (a seqlock). That is enough on
x86-64 (stores are not reordered with stores, loads not with loads); the memory operations are
numpy copies and scalar stores with interpreter work in between.
"""

from __future__ import annotations

import contextlib
import hashlib
import mmap
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

MAGIC: Final = 0x4D524D52494E4731  # "MRMRING1"
VERSION: Final = 1
_HEADER = 8
_H_MAGIC, _H_VERSION, _H_CAPACITY, _H_WIDTH, _H_HEAD, _H_TAIL, _H_CLOSED, _H_LAYOUT = range(_HEADER)


@dataclass(frozen=True)
class Field:
    """One named quantity of a row: a scalar (shape ()) or an array flattened into the row."""

    name: str
    shape: tuple[int, ...] = ()

    @property
    def size(self) -> int:
        n = 1
        for d in self.shape:
            n *= d
        return n


class RowLayout:
    """Where each field lives in a row; both processes build it from the same field list."""

    def __init__(self, fields: Sequence[Field]) -> None:
        names = [f.name for f in fields]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate field names in {names}")
        self.fields = tuple(fields)
        self.slices: dict[str, slice] = {}
        offset = 0
        for f in self.fields:
            self.slices[f.name] = slice(offset, offset + f.size)
            offset += f.size
        self.width = offset

    def offset(self, name: str) -> int:
        start: int = self.slices[name].start
        return start

    def column(self, rows: NDArray[np.float64], name: str) -> NDArray[np.float64]:
        """The field `name` of every row, shaped (rows, *field.shape)."""
        field = next(f for f in self.fields if f.name == name)
        out: NDArray[np.float64] = rows[:, self.slices[name]].reshape((rows.shape[0], *field.shape))
        return out

    def digest(self) -> int:
        """A hash of the layout, kept in the header so a reader with another layout is refused."""
        text = ";".join(f"{f.name}:{'x'.join(map(str, f.shape))}" for f in self.fields)
        return int.from_bytes(hashlib.sha256(text.encode()).digest()[:7], "little")

    def to_spec(self) -> list[list[object]]:
        return [[f.name, list(f.shape)] for f in self.fields]

    @classmethod
    def from_spec(cls, spec: Sequence[Sequence[object]]) -> RowLayout:
        fields = []
        for name, shape in spec:
            if not isinstance(name, str) or not isinstance(shape, list):
                raise ValueError(f"bad field spec {name!r}: {shape!r}")
            fields.append(Field(name, tuple(int(d) for d in shape)))
        return cls(fields)


def ring_bytes(capacity: int, width: int) -> int:
    return 8 * (_HEADER + capacity + capacity * width)


class _Mapped:
    def __init__(self, buffer: mmap.mmap, capacity: int, width: int) -> None:
        self._mm = buffer
        self.header: NDArray[np.int64] = np.frombuffer(buffer, np.int64, _HEADER, 0)
        self.seqs: NDArray[np.int64] = np.frombuffer(buffer, np.int64, capacity, 8 * _HEADER)
        self.rows: NDArray[np.float64] = np.frombuffer(
            buffer, np.float64, capacity * width, 8 * (_HEADER + capacity)
        ).reshape(capacity, width)
        self.capacity = capacity
        self.width = width

    def release(self) -> None:
        # numpy views keep the mmap exported; drop them before closing it
        del self.header, self.seqs, self.rows
        with contextlib.suppress(BufferError):  # a caller still holds a view: it goes with the process
            self._mm.close()


class RingWriter:
    """The loop side. `row()` gives the slot for the next seq; `commit()` publishes it."""

    def __init__(self, layout: RowLayout, capacity: int = 1 << 16) -> None:
        if capacity < 2:
            raise ValueError("capacity must be >= 2")
        self.layout = layout
        self.capacity = capacity
        size = ring_bytes(capacity, layout.width)
        self.fd = os.memfd_create("mrm-telemetry-ring", 0)  # no MFD_CLOEXEC: a child may inherit it
        os.ftruncate(self.fd, size)
        self._m = _Mapped(mmap.mmap(self.fd, size), capacity, layout.width)
        self._m.seqs[:] = -1
        self._m.rows[:] = 0.0  # touch every page now: no page fault in the loop later
        h = self._m.header
        h[_H_CAPACITY], h[_H_WIDTH], h[_H_LAYOUT] = capacity, layout.width, layout.digest()
        h[_H_HEAD] = h[_H_TAIL] = h[_H_CLOSED] = 0
        h[_H_VERSION] = VERSION
        h[_H_MAGIC] = MAGIC
        self._next = 0
        self.waits = 0  # times `wait_for_space` had to sleep

    @property
    def next_seq(self) -> int:
        return self._next

    def free_slots(self) -> int:
        return self.capacity - (self._next - int(self._m.header[_H_TAIL]))

    def wait_for_space(self, timeout_s: float) -> bool:
        """Lockstep only: sleep until the reader has made room (it never waits in real time)."""
        if self.free_slots() > 0:
            return True
        deadline = time.monotonic() + timeout_s
        while self.free_slots() <= 0:
            if time.monotonic() > deadline or self._m.header[_H_CLOSED] == 2:
                return False
            self.waits += 1
            time.sleep(0.0005)  # back-pressure on a lockstep run, which has no deadline
        return True

    def row(self) -> NDArray[np.float64]:
        """The slot of the next seq, marked as being written. Fill it, then `commit()`."""
        i = self._next % self.capacity
        self._m.seqs[i] = -1
        slot: NDArray[np.float64] = self._m.rows[i]
        return slot

    def commit(self) -> int:
        seq = self._next
        self._m.seqs[seq % self.capacity] = seq
        self._next = seq + 1
        self._m.header[_H_HEAD] = self._next
        return seq

    def close(self) -> None:
        """Tell the reader no more rows will come (it drains what is there, then stops)."""
        self._m.header[_H_CLOSED] = 1

    def release(self) -> None:
        self._m.release()
        os.close(self.fd)


class RingReader:
    """The publisher side: every row since the last read, in order; gaps are counted as drops."""

    def __init__(self, fd: int, layout: RowLayout) -> None:
        probe = mmap.mmap(fd, 8 * _HEADER, prot=mmap.PROT_READ)
        head = np.frombuffer(probe, np.int64, _HEADER).copy()
        probe.close()
        if head[_H_MAGIC] != MAGIC or head[_H_VERSION] != VERSION:
            raise ValueError("not a telemetry ring of this version")
        if head[_H_LAYOUT] != layout.digest() or head[_H_WIDTH] != layout.width:
            raise ValueError("the ring was written with another row layout")
        capacity = int(head[_H_CAPACITY])
        self.layout = layout
        self.capacity = capacity
        self._m = _Mapped(mmap.mmap(fd, ring_bytes(capacity, layout.width)), capacity, layout.width)
        self._next = int(self._m.header[_H_TAIL])
        self.dropped = 0  # rows overwritten before they were read

    @property
    def closed(self) -> bool:
        return bool(self._m.header[_H_CLOSED])

    def pending(self) -> int:
        return int(self._m.header[_H_HEAD]) - self._next

    def read(self, max_rows: int = 1 << 30) -> tuple[int, NDArray[np.float64]]:
        """(seq of the first row, rows copied out); an empty array when nothing is new."""
        m = self._m
        head = int(m.header[_H_HEAD])
        if head - self._next > self.capacity:  # lapped: the oldest rows are gone
            self.dropped += head - self.capacity - self._next
            self._next = head - self.capacity
        n = min(head - self._next, max_rows)
        first = self._next
        if n <= 0:
            return first, np.empty((0, self.layout.width))
        expected = np.arange(first, first + n, dtype=np.int64)
        idx = expected % self.capacity
        before = m.seqs[idx]
        rows = m.rows[idx]  # fancy indexing copies
        after = m.seqs[idx]
        ok = (before == expected) & (after == expected)
        if not ok.all():  # overwritten while we copied: keep the rows before the first bad one
            n = int(np.argmin(ok))
            rows = rows[:n]
        self._next = first + n
        m.header[_H_TAIL] = self._next
        return first, rows

    def stop(self) -> None:
        """Tell a writer waiting for space that nobody will read any more."""
        self._m.header[_H_CLOSED] = 2

    def release(self) -> None:
        self._m.release()

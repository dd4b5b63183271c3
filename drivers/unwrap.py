"""Encoder counts cross the wire as wrapping i32; the host keeps them continuous."""

from __future__ import annotations

_HALF = 1 << 31
_FULL = 1 << 32


class Unwrapper:
    """Turns a stream of wrapped i32 counts into an unbounded integer count.

    The first sample is taken at face value; each later one adds the signed
    difference modulo 2^32, so any motion below 2^31 counts per sample is exact.
    """

    __slots__ = ("_last", "_value")

    def __init__(self) -> None:
        self._last: int | None = None
        self._value = 0

    def reset(self) -> None:
        self._last = None

    def update(self, wrapped: int) -> int:
        if self._last is None:
            self._value = wrapped
        else:
            self._value += ((wrapped - self._last + _HALF) % _FULL) - _HALF
        self._last = wrapped
        return self._value

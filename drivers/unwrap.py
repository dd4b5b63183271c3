"""Encoder counts cross the wire as wrapping i24 (protocol v2); the host keeps them continuous."""

from __future__ import annotations

from drivers.protocol import COUNT_MODULO

_HALF = COUNT_MODULO // 2


class Unwrapper:
    """Turns a stream of wrapped wire counts into an unbounded integer count.

    The first sample is taken at face value; each later one adds the signed
    difference modulo 2^24, so any motion below 2^23 counts per sample is exact
    (41 link revolutions of a 2^17-count encoder, 4,000 motor revolutions at 2000 counts).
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
            self._value += ((wrapped - self._last + _HALF) % COUNT_MODULO) - _HALF
        self._last = wrapped
        return self._value

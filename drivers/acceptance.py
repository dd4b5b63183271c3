"""Acceptance filters: python-can's `can_filters`, applied in the client and at the userspace hub.

WHY at the hub too: on a real bus each node's CAN controller (or the kernel, for a SocketCAN
socket with `can_filters`) drops the frames it was not set up for, so a storm of foreign
traffic costs the node nothing. Filtering only inside the client, as before, still cost the
daemon and the emulator a wake-up, a read and a parse for every frame of a storm (+8 % and
+5 % of a CPU at 10 k frames/s, `bench/bench_realtime.py --storm-hz 10000`).

The hub's dialect, ours only: `< rawfilter ID MASK [ID MASK ...] >` in raw mode, answered
`< ok >`. A frame goes to the client when, for any pair, `frame_id & MASK == ID & MASK` and the
frame's format is the pair's: an ID of 8 hex digits is a 29-bit filter, of fewer an 11-bit one
(the rule `< send >` uses). `< rawfilter >` alone lets every frame through again (the default).
Upstream socketcand answers `< error unknown command >`, which the clients ignore: they filter
again themselves, so a hub's filter saves work and never changes what a client sees. At most
`RAWFILTER_MAX_PAIRS` pairs in one line of at most `RAWFILTER_MAX_BYTES`. The hub also takes the
command between `< open >` and `< rawmode >`. Frames it had already queued for a client that is
still joining (`join_grace_s`) go out unfiltered, after the `< ok >`.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

EFF_FLAG = 0x8000_0000  # a frame's key: its identifier, with this bit set for a 29-bit one
STD_MASK = 0x7FF
EXT_MASK = 0x1FFF_FFFF
_HEX_TOKEN = re.compile(rb"[0-9A-Fa-f]{1,8}")
RAWFILTER_MAX_PAIRS = 64  # a filter's cost at the hub is bounded: it runs on the bus's event loop
RAWFILTER_MAX_BYTES = 256  # the hub's bound on a line it has not seen the end of yet (≈ 30 pairs)
_STD_IDS = np.arange(STD_MASK + 1)


def frame_key(can_id: int, extended: bool) -> int:
    """The identifier and its format in one int, as SocketCAN's can_id carries them."""
    return can_id | EFF_FLAG if extended else can_id


class AcceptFilter:
    """Which frames one receiver takes.

    `entries`: (key & mask, mask) per filter, the format bit in both. For the hub's fan-out and
    the client's parser, every 11-bit key taken is in one set (`taken`, at most 2048 keys), and
    so is every 29-bit key an entry fixes in full: a set look-up per frame; only a 29-bit entry
    with a partial mask is tried one by one (`masked_ext`)."""

    __slots__ = ("entries", "masked_ext", "taken")

    def __init__(self, entries: Iterable[tuple[int, int]]) -> None:
        self.entries = tuple(dict.fromkeys(entries))  # in order, each once
        taken: set[int] = set()
        masked_ext: list[tuple[int, int]] = []
        for k, m in self.entries:
            if k & EFF_FLAG:
                if m == EXT_MASK | EFF_FLAG:
                    taken.add(k)
                else:
                    masked_ext.append((k, m))
            elif m == STD_MASK | EFF_FLAG:
                taken.add(k)
            else:
                taken.update(np.flatnonzero((_STD_IDS & (m & STD_MASK)) == k).tolist())
        self.taken = frozenset(taken)
        self.masked_ext = tuple(masked_ext)

    @classmethod
    def of(cls, entries: Iterable[tuple[int, int, bool]]) -> AcceptFilter:
        """From (id, mask, extended) per entry; an 11-bit entry whose ID has masked bits above
        the 11 takes no frame and is left out."""
        out: list[tuple[int, int]] = []
        for can_id, mask, extended in entries:
            width = EXT_MASK if extended else STD_MASK
            if can_id & mask & ~width:
                continue  # no frame of this format has those bits set
            out.append((frame_key(can_id & mask & width, extended), (mask & width) | EFF_FLAG))
        return cls(out)

    @classmethod
    def from_can_filters(cls, filters: Iterable[Mapping[str, Any]]) -> AcceptFilter:
        """python-can's filter dicts (`can_id`, `can_mask`, optional `extended`), with exactly
        python-can's meaning (`BusABC._matches_filters`) for every identifier in its format's
        range: without `extended` either format, with it only the format it equals (so
        `extended: None` takes no frame)."""
        entries: list[tuple[int, int, bool]] = []
        for f in filters:
            can_id, mask = int(f["can_id"]), int(f["can_mask"])
            if "extended" not in f:
                formats: tuple[bool, ...] = (False, True)
            else:
                ext = f["extended"]
                formats = (bool(ext),) if ext in (True, False) else ()  # 1 and 0 count, as in python-can
            entries += [(can_id, mask, extended) for extended in formats]
        return cls.of(entries)

    @property
    def takes_nothing(self) -> bool:
        return not self.entries

    def accepts(self, key: int) -> bool:
        if key in self.taken:
            return True
        return any((key & m) == k for k, m in self.masked_ext)

    def rawfilter_line(self) -> bytes:
        """`< rawfilter ... >` for the hub. Not for a filter that takes nothing: on the wire that
        reads as every frame."""
        pairs = [_pair(k, m & ~EFF_FLAG) for k, m in self.entries]
        return b"< rawfilter " + b" ".join(pairs) + b" >"


def _pair(key: int, mask: int) -> bytes:
    if key & EFF_FLAG:
        return b"%08X %X" % (key & EXT_MASK, mask)
    return b"%03X %X" % (key, mask)


def parse_rawfilter(args: list[bytes]) -> AcceptFilter | None:
    """The arguments of `< rawfilter ... >` → a filter, or None for every frame.

    ValueError with the reason for a line the hub must answer with `< error >`."""
    if len(args) % 2:
        raise ValueError("rawfilter takes ID MASK pairs")
    if not args:
        return None
    if len(args) > 2 * RAWFILTER_MAX_PAIRS:
        raise ValueError(f"rawfilter takes at most {RAWFILTER_MAX_PAIRS} pairs")
    entries = []
    for id_tok, mask_tok in zip(args[0::2], args[1::2], strict=True):
        if not (_HEX_TOKEN.fullmatch(id_tok) and _HEX_TOKEN.fullmatch(mask_tok)):
            raise ValueError("rawfilter ID and MASK are 1 to 8 hex digits")
        can_id, mask = int(id_tok, 16), int(mask_tok, 16)
        extended = len(id_tok) == 8
        if can_id > (EXT_MASK if extended else STD_MASK):
            raise ValueError(f"rawfilter ID {id_tok.decode('ascii', 'replace')} out of range")
        entries.append((can_id, mask, extended))
    return AcceptFilter.of(entries)

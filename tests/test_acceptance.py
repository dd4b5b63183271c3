"""Acceptance filters: python-can's meaning, the `< rawfilter >` line and back, the host's set."""

from __future__ import annotations

from typing import Any

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.acceptance import AcceptFilter, frame_key, parse_rawfilter
from drivers.protocol import (
    ANNOUNCE_BASE,
    CURRENT_CMD_BASE,
    EMCY_BASE,
    FEEDBACK_BASE,
    MAX_NODE_ID,
    NMT_ID,
    STATUS_BASE,
    SYNC_ID,
    host_acceptance_filters,
)

_ids = st.one_of(st.integers(0, 0x7FF), st.integers(0, 0x1FFFFFFF), st.integers(0, 0xFFFFFFFF))
_filter = st.fixed_dictionaries(
    {"can_id": _ids, "can_mask": _ids},
    optional={"extended": st.one_of(st.booleans(), st.none(), st.sampled_from([0, 1]))},
)
_frames = st.lists(
    st.one_of(
        st.tuples(st.integers(0, 0x7FF), st.just(False)), st.tuples(st.integers(0, 0x1FFFFFFF), st.just(True))
    ),
    min_size=1,
    max_size=40,
)


def python_can_takes(filters: list[dict[str, Any]], frames: list[tuple[int, bool]]) -> list[bool]:
    reference = can.Bus(interface="virtual", channel="acceptance-reference", receive_own_messages=False)
    try:
        reference.set_filters(filters)  # type: ignore[arg-type]
        return [
            reference._matches_filters(can.Message(arbitration_id=i, is_extended_id=ext)) for i, ext in frames
        ]
    finally:
        reference.shutdown()


@settings(max_examples=300, deadline=None)
@given(filters=st.lists(_filter, min_size=1, max_size=4), frames=_frames)
def test_a_filter_takes_exactly_what_python_can_takes(
    filters: list[dict[str, Any]], frames: list[tuple[int, bool]]
) -> None:
    af = AcceptFilter.from_can_filters(filters)
    assert [af.accepts(frame_key(i, ext)) for i, ext in frames] == python_can_takes(filters, frames)


@settings(max_examples=300, deadline=None)
@given(filters=st.lists(_filter, min_size=1, max_size=4), frames=_frames)
def test_the_rawfilter_line_gives_the_hub_the_same_filter(
    filters: list[dict[str, Any]], frames: list[tuple[int, bool]]
) -> None:
    """What a client sends is what the hub applies (a filter that takes nothing is never sent)."""
    af = AcceptFilter.from_can_filters(filters)
    if af.takes_nothing:
        return
    line = af.rawfilter_line()
    assert line.startswith(b"< rawfilter ") and line.endswith(b" >")
    hub_side = parse_rawfilter(line[1:-1].split()[1:])
    assert hub_side is not None
    assert [hub_side.accepts(frame_key(i, ext)) for i, ext in frames] == [
        af.accepts(frame_key(i, ext)) for i, ext in frames
    ]


@settings(max_examples=200, deadline=None)
@given(args=st.lists(st.binary(max_size=10), max_size=6))
def test_any_rawfilter_arguments_give_a_filter_or_one_value_error(args: list[bytes]) -> None:
    try:
        parse_rawfilter([a for a in args if a])
    except ValueError as exc:
        assert str(exc).startswith("rawfilter")


@pytest.mark.parametrize(
    ("args", "why"),
    [
        ([b"123"], "pairs"),
        ([b"12G", b"7FF"], "hex"),
        ([b"0x1", b"7FF"], "hex"),
        ([b"123456789", b"7FF"], "hex"),
        ([b"800", b"7FF"], "out of range"),
        ([b"20000000", b"1FFFFFFF"], "out of range"),
    ],
)
def test_a_bad_rawfilter_says_why(args: list[bytes], why: str) -> None:
    with pytest.raises(ValueError, match=why):
        parse_rawfilter(args)


def test_no_pairs_means_every_frame_and_the_id_length_says_the_format() -> None:
    assert parse_rawfilter([]) is None
    std = parse_rawfilter([b"123", b"7FF"])
    ext = parse_rawfilter([b"00000123", b"1FFFFFFF"])
    assert std is not None and ext is not None
    assert std.accepts(frame_key(0x123, False)) and not std.accepts(frame_key(0x123, True))
    assert ext.accepts(frame_key(0x123, True)) and not ext.accepts(frame_key(0x123, False))


def test_the_host_takes_every_identifier_of_the_protocol_and_no_other() -> None:
    host = AcceptFilter.from_can_filters(host_acceptance_filters())
    ours = {NMT_ID, SYNC_ID}
    for base in (EMCY_BASE, FEEDBACK_BASE, CURRENT_CMD_BASE, STATUS_BASE, ANNOUNCE_BASE):
        ours |= {base + node for node in range(1, MAX_NODE_ID + 1)}
    taken = {i for i in range(0x800) if host.accepts(frame_key(i, False))}
    assert ours <= taken
    # beyond ours only the function codes' node 0 (decoded, then counted foreign by the daemon)
    assert taken - ours == {FEEDBACK_BASE, CURRENT_CMD_BASE, STATUS_BASE, ANNOUNCE_BASE}
    assert not any(host.accepts(frame_key(i, True)) for i in (0, 0x181, 0x1FFFFFFF))

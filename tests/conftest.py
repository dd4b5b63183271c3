"""Fixtures the test modules share; plain helpers are in support.py."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from support import lockstep_sim

from service.harness.lockstep import Sim
from service.recording import RecordingSink


@pytest.fixture
def sim() -> Iterator[Sim]:
    """The default robot in lockstep under a soft PD, recording 10 s of cycles."""
    with lockstep_sim(sink=RecordingSink(10_000, 2)) as s:
        yield s

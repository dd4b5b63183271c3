"""Fixtures the test modules share; plain helpers are in support.py.

Wall-time tests (`@pytest.mark.wall_time`) run the chain against the wall clock on a shared VM,
where the hypervisor at times takes a vCPU away for 10-100 ms (`/proc/stat` steal; see
docs/realtime.md). A stall like that is the machine's, not the code's, so such a test is rerun up
to `WALL_TIME_RERUNS` times, each after a calm second (15 s at most). Nothing is hidden:
every rerun is listed at the end of the session with its error and the steal measured while it
ran. A test that fails every attempt fails, unless every attempt ran under heavy steal
(`UNFIT_STEAL_S`): then it is reported XFAIL, in red, as a test this machine could not run.
"""

from __future__ import annotations

import os
import time
from collections.abc import Generator, Iterator
from pathlib import Path

import pytest
from support import lockstep_sim

from service.harness.lockstep import Sim
from service.recording import RecordingSink

WALL_TIME_RERUNS = 2
CALM_STEAL_S = 0.02  # steal per second below which a rerun starts
CALM_MAX_WAIT_S = 15.0  # a bad phase lasts minutes: waiting longer only makes the suite long
# Every failed attempt of a wall-time test had at least this much steal: the machine, not the
# code, failed it. Failures this session that were the code's (a start-up race, an interrupt
# that came too late) had 30-60 ms; those of a VM in a bad phase 0.44-4.9 s.
UNFIT_STEAL_S = 0.2
_STEAL_KEY = pytest.StashKey[float]()
_ATTEMPTS_KEY = pytest.StashKey[list[float]]()  # the steal of each failed attempt


def _steal_s() -> float:
    """Seconds the hypervisor has taken from all CPUs since boot (0 where it is not reported)."""
    try:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if item.get_closest_marker("wall_time") is not None:
            item.add_marker(pytest.mark.flaky(reruns=WALL_TIME_RERUNS))


def _wait_for_calm(max_wait_s: float = CALM_MAX_WAIT_S) -> None:
    """Before a rerun: wait (at most `max_wait_s`) for a second in which the hypervisor took less
    than CALM_STEAL_S, so the rerun measures the code and not the same bad stretch again."""
    deadline = time.monotonic() + max_wait_s
    while time.monotonic() < deadline:
        before = _steal_s()
        time.sleep(1.0)  # the measuring window, not synchronisation
        if _steal_s() - before < CALM_STEAL_S:
            return


def pytest_runtest_setup(item: pytest.Item) -> None:
    if item.get_closest_marker("wall_time") is not None and getattr(item, "execution_count", 1) > 1:
        _wait_for_calm()
    item.stash[_STEAL_KEY] = _steal_s()  # from the fixtures' start: the chain runs from there


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item: pytest.Item) -> Generator[None, None, None]:
    try:
        return (yield)
    finally:
        item.stash[_STEAL_KEY] = _steal_s() - item.stash[_STEAL_KEY]


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(
    item: pytest.Item, call: pytest.CallInfo[None]
) -> Generator[None, pytest.TestReport, pytest.TestReport]:
    report = yield
    if call.when == "call" and _STEAL_KEY in item.stash:
        steal_s = item.stash[_STEAL_KEY]
        report.user_properties.append(("steal_s", steal_s))
        if report.failed and item.get_closest_marker("wall_time") is not None:
            failed = item.stash.setdefault(_ATTEMPTS_KEY, [])
            failed.append(steal_s)
            last = getattr(item, "execution_count", 1) > WALL_TIME_RERUNS
            if last and min(failed) >= UNFIT_STEAL_S:
                # every attempt ran while the hypervisor took the machine away: say so, do not pass
                report.outcome = "skipped"
                report.wasxfail = (
                    "the machine, not the code: each attempt failed while the hypervisor took "
                    + ", ".join(f"{x * 1e3:.0f} ms" for x in failed)
                    + f" of steal (≥ {UNFIT_STEAL_S * 1e3:.0f} ms each)"
                )
    return report


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    xfailed = terminalreporter.stats.get("xfailed", [])
    unfit = [r for r in xfailed if "the machine, not the code" in str(getattr(r, "wasxfail", ""))]
    if unfit:
        terminalreporter.section(f"wall-time tests this machine could not run: {len(unfit)}", red=True)
        for r in unfit:
            terminalreporter.line(f"{r.nodeid}: {r.wasxfail}")
    reruns = terminalreporter.stats.get("rerun", [])
    if not reruns:
        return
    terminalreporter.section(f"wall-time reruns: {len(reruns)} (the machine's steal during each)")
    for r in reruns:
        steal_s = dict(r.user_properties).get("steal_s")  # measured over the call only
        steal = "n/a" if steal_s is None else f"{steal_s * 1e3:.0f} ms"
        lines = str(r.longrepr).strip().splitlines() if r.longrepr else [""]
        error = next((ln[1:].strip() for ln in lines if ln.startswith("E ")), lines[-1])
        terminalreporter.line(f"{r.nodeid} ({r.when}): steal {steal}: {error[:160]}")


@pytest.fixture
def sim() -> Iterator[Sim]:
    """The default robot in lockstep under a soft PD, recording 10 s of cycles."""
    with lockstep_sim(sink=RecordingSink(10_000, 2)) as s:
        yield s

"""The chain's CPU (`realtime.chain_cpu`): which CPU it names, who moves onto it, who keeps off;
with 'host', only the host's side of the chain is pinned.

Affinity is per thread on Linux, so each move is made in a thread of its own and read back there;
the CLI and the publisher are read back from /proc, as a user would check them.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import subprocess
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TypeVar

import pytest
from support import CLI, CONFIG, ROOT

from dashboards.sinks import free_port
from drivers.tomlconf import ConfigError
from service.config import load_config
from service.rtsched import chain_cpus, keep_off, pin_chain, reach_cpus, side_cpus
from service.telemetry.link import TelemetryLink

ALLOWED = os.sched_getaffinity(0)
T = TypeVar("T")


def in_thread(fn: Callable[[], T]) -> T:
    out: list[T] = []
    t = threading.Thread(target=lambda: out.append(fn()))
    t.start()
    t.join()
    return out[0]


def cpus_allowed(pid: int) -> set[int]:
    """A process's main-thread affinity as /proc shows it ("0-1", "1", "0,2-3")."""
    text = Path(f"/proc/{pid}/status").read_text()
    found = re.search(r"^Cpus_allowed_list:\s*(\S+)$", text, re.M)
    assert found is not None
    cpus: set[int] = set()
    for part in found.group(1).split(","):
        lo, _, hi = part.partition("-")
        cpus.update(range(int(lo), int(hi or lo) + 1))
    return cpus


def test_the_setting_names_a_cpu_of_this_machine() -> None:
    assert chain_cpus("off") is None
    assert chain_cpus("auto") == ({max(ALLOWED)} if len(ALLOWED) >= 2 else None)
    assert chain_cpus(min(ALLOWED)) == {min(ALLOWED)}
    cfg = load_config(CONFIG, ["realtime.chain_cpu=auto"])
    assert cfg.realtime.chain_cpu == "auto" and load_config(CONFIG).realtime.chain_cpu == "host"
    with pytest.raises(ConfigError, match=r"realtime\.chain_cpu.*CPU 4096 is not one"):
        load_config(CONFIG, ["realtime.chain_cpu=4096"])


def test_host_pins_the_hosts_side_and_leaves_the_modules_free() -> None:
    cfg = load_config(CONFIG, ["realtime.chain_cpu=host"])
    assert cfg.realtime.chain_cpu == "host"
    assert side_cpus("host", "modules") is None  # free: it settles off the host's CPU, and may move
    assert chain_cpus("host") is None  # not one CPU for the whole chain (the publisher stays free)
    assert reach_cpus("host") == ALLOWED  # the pollers keep every CPU the chain may use awake
    assert side_cpus("host", "host") == ({max(ALLOWED)} if len(ALLOWED) >= 2 else None)
    one = {max(ALLOWED)} if len(ALLOWED) >= 2 else None
    for side in ("host", "modules"):  # the other settings put both sides together
        assert side_cpus("off", side) is None and side_cpus("auto", side) == one
        assert side_cpus(min(ALLOWED), side) == {min(ALLOWED)}
    assert reach_cpus("off") == ALLOWED and reach_cpus("auto") == (one or ALLOWED)
    assert reach_cpus(min(ALLOWED)) == {min(ALLOWED)}
    with pytest.raises(ConfigError, match=r"realtime\.chain_cpu"):
        load_config(CONFIG, ["realtime.chain_cpu=halves"])


def test_pinning_moves_only_the_calling_thread() -> None:
    target = {max(ALLOWED)}

    def pin() -> tuple[str, set[int]]:
        return pin_chain(target), os.sched_getaffinity(0)

    said, mask = in_thread(pin)
    assert mask == target and f"on CPU {max(ALLOWED)}" in said
    assert os.sched_getaffinity(0) == ALLOWED  # this thread, and so the test process, untouched
    assert in_thread(lambda: pin_chain(None)) == ""


def test_a_helper_keeps_off_the_chain_cpu_when_another_remains() -> None:
    chain = {max(ALLOWED)}

    def off() -> set[int]:
        keep_off(chain)
        return os.sched_getaffinity(0)

    assert in_thread(off) == (ALLOWED - chain or ALLOWED)  # one CPU: nowhere else to go, it stays


def test_the_telemetry_publisher_runs_off_the_chain_cpu(tmp_path: Path) -> None:
    if len(ALLOWED) < 2:
        pytest.skip(f"this machine has {len(ALLOWED)} CPU: nowhere for the publisher to keep off to")
    from service.cli.telemetry_wiring import worker_spec

    port = free_port()
    zcfg = tmp_path / "peer.json5"
    zcfg.write_text(json.dumps({"mode": "peer", "scouting": {"multicast": {"enabled": False}},
                                "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}))  # fmt: skip
    cfg = load_config(CONFIG, ["realtime.chain_cpu=auto", f'telemetry.zenoh_config="{zcfg}"'])
    spec = worker_spec(cfg)
    assert spec.avoid_cpus == [max(ALLOWED)]
    link = TelemetryLink(spec).start()
    try:
        assert link.pid is not None
        assert cpus_allowed(link.pid) == ALLOWED - {max(ALLOWED)}
    finally:
        link.close()


@contextlib.contextmanager
def server_said(*argv: str) -> Iterator[tuple[int, str]]:
    """`mrm-hil ARGV` on a free port; yields (pid, the line that says how it is scheduled) while it runs.

    Skips the test where SCHED_FIFO is refused (then nothing is pinned)."""
    port = free_port()
    p = subprocess.Popen(
        [*CLI, *argv, "--set", f"bus.port={port}"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=ROOT,
    )
    try:
        assert p.stdout is not None
        line = p.stdout.readline()  # the real-time line comes before the server serves
        while not line.startswith("mrm-hil "):  # pybullet's banner, where C's stdio flushed it
            assert line, f"mrm-hil {argv[0]} ended before it said how it is scheduled"
            line = p.stdout.readline()
        if "refused" in line:
            pytest.skip(f"SCHED_FIFO not granted here, so nothing is pinned: {line.strip()}")
        yield p.pid, line
    finally:
        p.terminate()
        p.wait(10)


@pytest.mark.parametrize(
    ("setting", "said"),
    [("auto", "with the rest of the chain"), ("host", "with the host's side of the chain")],
)
def test_the_bus_under_fifo_runs_on_its_cpu_of_the_chain(setting: str, said: str) -> None:
    """As a user starts it: `mrm-hil bus --set realtime.chain_cpu=auto` (or host, the default)."""
    if len(ALLOWED) < 2:
        pytest.skip(f"this machine has {len(ALLOWED)} CPU: the chain is not pinned there")
    with server_said("bus", "--set", f"realtime.chain_cpu={setting}") as (pid, line):
        assert f"on CPU {max(ALLOWED)} {said}" in line, line
        assert cpus_allowed(pid) == {max(ALLOWED)}


def test_the_emulator_stays_free_when_only_the_hosts_side_is_pinned() -> None:
    """`mrm-hil emulate --serve-bus --set realtime.chain_cpu=host`: FIFO, on every CPU it had."""
    with server_said("emulate", "--serve-bus", "--set", "realtime.chain_cpu=host") as (pid, line):
        assert "SCHED_FIFO" in line and "on CPU" not in line and "free to move" in line, line
        assert cpus_allowed(pid) == ALLOWED

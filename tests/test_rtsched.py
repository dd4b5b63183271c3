"""The chain's CPU (`realtime.chain_cpu`): which CPU it names, who moves onto it, who keeps off.

Affinity is per thread on Linux, so each move is made in a thread of its own and read back there;
the CLI and the publisher are read back from /proc, as a user would check them.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import pytest
from support import CLI, CONFIG, ROOT

from dashboards.sinks import free_port
from drivers.tomlconf import ConfigError
from service.config import load_config
from service.rtsched import chain_cpus, keep_off, pin_chain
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
    return task_cpus(pid, pid)


def task_cpus(pid: int, tid: int) -> set[int]:
    """One thread's affinity as /proc shows it."""
    text = Path(f"/proc/{pid}/task/{tid}/status").read_text()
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
    assert cfg.realtime.chain_cpu == "auto" and load_config(CONFIG).realtime.chain_cpu == "off"
    with pytest.raises(ConfigError, match=r"realtime\.chain_cpu.*CPU 4096 is not one"):
        load_config(CONFIG, ["realtime.chain_cpu=4096"])


PIN_CHILD = """
import json, os, sys, threading
from service.rtsched import pin_chain
go, done = threading.Event(), threading.Event()
seen = {}
def helper():  # a thread started before the pinning, as the console writers are
    go.wait()
    seen["helper"] = sorted(os.sched_getaffinity(0))
    done.set()
t = threading.Thread(target=helper, daemon=True)
t.start()
said = pin_chain({int(sys.argv[1])})
later = threading.Thread(target=lambda: seen.update(later=sorted(os.sched_getaffinity(0))))
later.start(); later.join()
go.set(); done.wait(10)
print(json.dumps({"said": said, "main": sorted(os.sched_getaffinity(0)), **seen}))
"""


def test_pinning_moves_every_thread_of_the_process() -> None:
    """A thread left on another CPU could hold the process's GIL while that vCPU is stalled."""
    target = max(ALLOWED)
    r = subprocess.run([sys.executable, "-c", PIN_CHILD, str(target)], capture_output=True, text=True,
                       cwd=ROOT, timeout=60, check=True)  # fmt: skip
    got = json.loads(r.stdout)
    assert got["main"] == got["helper"] == got["later"] == [target]
    assert f"on CPU {target}" in got["said"]
    assert os.sched_getaffinity(0) == ALLOWED  # the test process itself untouched
    assert pin_chain(None) == ""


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


def test_the_bus_under_fifo_runs_on_the_chain_cpu() -> None:
    """As a user starts it: `mrm-hil bus --set realtime.chain_cpu=auto`."""
    if len(ALLOWED) < 2:
        pytest.skip(f"this machine has {len(ALLOWED)} CPU: the chain is not pinned there")
    port = free_port()
    p = subprocess.Popen(
        [*CLI, "bus", "--set", f"bus.port={port}", "--set", "realtime.chain_cpu=auto"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=ROOT,
    )
    try:
        assert p.stdout is not None
        first = p.stdout.readline()  # the real-time line comes before the hub serves
        if "refused" in first:
            pytest.skip(f"SCHED_FIFO not granted here, so nothing is pinned: {first.strip()}")
        assert f"on CPU {max(ALLOWED)} with the rest of the chain" in first, first
        assert cpus_allowed(p.pid) == {max(ALLOWED)}
        # every thread on the chain's CPU; the main thread and the two console writers (stdout,
        # stderr: they take the GIL) at SCHED_FIFO, threads Python did not start left normal
        threads = [int(t) for t in os.listdir(f"/proc/{p.pid}/task")]
        assert {tid: task_cpus(p.pid, tid) for tid in threads} == {tid: {max(ALLOWED)} for tid in threads}
        policy = {tid: os.sched_getscheduler(tid) & ~os.SCHED_RESET_ON_FORK for tid in threads}
        fifo = [tid for tid, pol in policy.items() if pol == os.SCHED_FIFO]
        assert p.pid in fifo and len(fifo) >= 3, (fifo, threads)
    finally:
        p.terminate()
        p.wait(10)

"""Keeping the CPUs awake (`realtime.keep_cpus_awake`): when, how, and that nothing outlives the daemon.

The pollers are real processes read back from /proc and the scheduler, as a user would check them.
"""

from __future__ import annotations

import itertools
import os
import signal
import struct
import subprocess
import sys
from pathlib import Path

import pytest
from support import CLI, ROOT, processes, user_chain, wait_until

from drivers.tomlconf import ConfigError
from service import keep_awake
from service.config import load_config
from service.keep_awake import PM_QOS_PATH, KeepAwake, Plan, plan
from service.rtsched import reach_cpus, side_cpus

CONFIG = ROOT / "config" / "mrm2.toml"


def gone(pid: int) -> bool:
    """No such process, or only its zombie left (nobody has reaped it yet)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def _idle(pid: int) -> bool:
    try:
        return os.sched_getscheduler(pid) == os.SCHED_IDLE
    except ProcessLookupError:
        return False


def test_the_plan_for_every_setting() -> None:
    for setting, fifo, driver in itertools.product(
        ("auto", "on", "off"), (True, False), ("none", "intel_idle")
    ):
        got = plan(setting, fifo=fifo, driver=driver)  # type: ignore[arg-type]
        if setting == "off":
            assert got == Plan(False, False)
        elif setting == "on":
            assert got == Plan(True, True)
        else:  # only a real-time daemon has the deadline; pollers only where PM QoS cannot work
            assert got == Plan(pm_qos=fifo, pollers=fifo and driver == "none"), (fifo, driver)


def test_the_setting_is_checked() -> None:
    assert load_config(CONFIG).realtime.keep_cpus_awake == "auto"
    with pytest.raises(ConfigError, match="keep_cpus_awake"):
        load_config(CONFIG, ['realtime.keep_cpus_awake="always"'])


def test_a_poller_spins_at_idle_priority_on_its_cpu_and_ends_with_stop() -> None:
    cpu = max(os.sched_getaffinity(0))
    awake = KeepAwake()
    try:
        said = awake.start(Plan(pm_qos=False, pollers=True), cpus={cpu})
        assert f"poller on CPU {cpu}" in said and awake.pollers_started == 1
        (poller,) = awake.pollers
        wait_until(lambda: _idle(poller), 20, "the poller at SCHED_IDLE")
        assert os.sched_getaffinity(poller) == {cpu}
    finally:
        awake.stop()
    assert gone(poller) and not awake.pollers and awake.pollers_started == 1


def test_a_poller_never_runs_at_its_parents_real_time_priority() -> None:
    """A parent at SCHED_FIFO without SCHED_RESET_ON_FORK (systemd's CPUSchedulingPolicy=fifo with
    `--rt-priority 0`): its children inherit FIFO unless spawned otherwise."""
    code = (
        "import os\n"
        "from service.keep_awake import KeepAwake, Plan\n"
        "try:\n"
        "    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))\n"
        "except PermissionError:\n"
        "    print('refused'); raise SystemExit\n"
        "with KeepAwake() as a:\n"
        "    a.start(Plan(pm_qos=False, pollers=True))\n"
        "    print(*[os.sched_getscheduler(p) for p in a.pollers])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    if out.stdout.strip() == "refused":
        pytest.skip("SCHED_FIFO not granted here")
    policies = [int(p) for p in out.stdout.split()]
    assert policies and all(p in (os.SCHED_OTHER, os.SCHED_IDLE) for p in policies), out.stdout + out.stderr


def test_the_pollers_die_with_their_parent_however_it_ends() -> None:
    """SIGKILL leaves no `finally` to run: the kernel's PR_SET_PDEATHSIG must end them."""
    code = (
        "import sys\n"
        "from service.keep_awake import KeepAwake, Plan\n"
        "a = KeepAwake(); a.start(Plan(pm_qos=False, pollers=True))\n"
        "print(' '.join(map(str, a.pollers)), flush=True)\n"
        "sys.stdin.read()\n"
    )
    parent = subprocess.Popen(
        [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT
    )
    assert parent.stdout is not None
    pids = [int(p) for p in parent.stdout.readline().split()]
    assert len(pids) == len(os.sched_getaffinity(0))
    wait_until(lambda: all(_idle(p) for p in pids), 20, "pollers running")
    parent.send_signal(signal.SIGKILL)
    parent.wait(10)
    wait_until(lambda: all(gone(p) for p in pids), 20, "the pollers to die with their parent")


def test_the_pm_qos_request_holds_while_kept() -> None:
    with KeepAwake() as awake:
        said = awake.start(Plan(pm_qos=True, pollers=False))
        if not os.access(PM_QOS_PATH, os.W_OK):
            assert "no PM QoS request" in said
            return
        assert said == "PM QoS 0 µs"
        with PM_QOS_PATH.open("rb") as f:  # the kernel's aggregate request: ours is the lowest
            assert struct.unpack("i", f.read(4))[0] == 0


@pytest.mark.parametrize("chain_cpu", ["off", "host"])
def test_the_daemon_keeps_the_cpus_awake_under_fifo_and_leaves_nothing(
    tmp_path: Path, chain_cpu: str
) -> None:
    """As a user runs it on this machine: `mrm-hil run` on the userspace bus. With only the host's
    side pinned ('host', the default) the daemon runs on one CPU, the emulator on any, and every
    CPU is kept awake still, the modules' too."""
    with user_chain(tmp_path) as port:  # the bus and the emulator with the config's default placement
        run = subprocess.Popen(
            [
                *CLI,
                "run",
                "--set",
                f"bus.port={port}",
                "--set",
                f"realtime.chain_cpu={chain_cpu}",
                "--duration",
                "30",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=ROOT,
        )
        idle: list[int] = []
        try:
            assert run.stdout is not None
            lines: list[str] = []
            while not (lines and ("SCHED_FIFO" in lines[-1] or "scheduler" in lines[-1])):
                line = run.stdout.readline()
                assert line, "".join(lines)  # the daemon ended before it said how it is scheduled
                lines.append(line)
            if "refused" in lines[-1] or "normal scheduler" in lines[-1]:
                pytest.skip(f"real time not granted here, so nothing to keep awake: {lines[-1].strip()}")
            said = ""  # the daemon's next line of its own (events go to stderr, merged here)
            while not said.startswith(("mrm-hil run:", "cycle statistics")):
                said = run.stdout.readline()
                assert said, "".join(lines)
            expected = plan("auto", fifo=True, driver=keep_awake.cpuidle_driver())
            assert ("CPUs kept awake" in said) == (expected.pm_qos or expected.pollers), said
            everywhere = os.sched_getaffinity(0)
            assert os.sched_getaffinity(run.pid) == (side_cpus(chain_cpu, "host") or everywhere)
            (emulator,) = processes(port, "emulate")
            assert os.sched_getaffinity(emulator) == everywhere  # the modules' side is never pinned
            if not expected.pollers:
                pytest.skip(f"the cpuidle driver ({keep_awake.cpuidle_driver()}) honours PM QoS: no pollers")
            cpus = reach_cpus(chain_cpu)

            def pollers_running() -> bool:
                children = Path(f"/proc/{run.pid}/task/{run.pid}/children").read_text().split()
                idle[:] = [p for p in map(int, children) if not gone(p) and _idle(p)]
                return len(idle) == len(cpus)

            wait_until(
                pollers_running, 20, f"{len(cpus)} idle-class pollers under the daemon ({said.strip()})"
            )
            # one on each CPU of the chain (a poller moves itself there before it turns idle-class)
            assert sorted(cpu for p in idle for cpu in os.sched_getaffinity(p)) == sorted(cpus)
        finally:
            run.terminate()
            run.wait(20)
        assert run.returncode == 0
        wait_until(lambda: all(gone(p) for p in idle), 20, "the pollers to end with the daemon")

"""`mrm-hil doctor`: the verdict from given facts, the floor measurement, and the command itself."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from service.doctor import (
    CpuSpeed,
    Facts,
    Floor,
    measure_cpu_speed,
    measure_floor,
    preemption_model,
    thp_mode,
    verdict,
)
from service.rtsched import RealtimeUnavailable

ROOT = Path(__file__).resolve().parents[1]
PERIOD = 1e-3


def floor(scheduling: str, p99_s: float, max_s: float) -> Floor:
    late = np.full(1000, p99_s / 2)
    late[-20:] = p99_s
    late[-1] = max_s
    return Floor.of(scheduling, late, PERIOD)


def good_machine(**changes: object) -> Facts:
    facts = Facts(
        rate_hz=1000.0,
        missing_cycles_limit=3,
        cpus=2,
        fifo_allowed=True,
        fifo_error="",
        rtprio_limit=0,
        memlock_ok=True,
        memlock_error="",
        rt_runtime_us=950_000,
        rt_period_us=1_000_000,
        preemption="full",
        thp="madvise",
        bus="ok (the userspace bus answers on 127.0.0.1:29536)",
        floors=[floor("normal", 4e-4, 3e-3), floor("SCHED_FIFO 80", 4e-5, 4e-4)],
    )
    return dataclasses.replace(facts, **changes)  # type: ignore[arg-type]


def levels(facts: Facts) -> dict[str, str]:
    _, findings = verdict(facts)
    return {f.what.split(":")[0].split(" (")[0]: f.level for f in findings}


def test_a_good_machine_holds() -> None:
    hold, findings = verdict(good_machine())
    assert hold
    assert all(f.level == "ok" for f in findings)


def test_a_cpu_that_halts_when_idle_is_said_and_the_setting_named() -> None:
    hold, findings = verdict(good_machine(cpuidle="none", keep_cpus_awake="off"))
    warned = [f for f in findings if f.level == "warn" and "cpuidle" in f.what]
    assert hold and len(warned) == 1 and "keep_cpus_awake" in warned[0].fix
    _, findings = verdict(good_machine(cpuidle="none", keep_cpus_awake="auto"))
    assert any(f.level == "ok" and "pollers" in f.what for f in findings)
    _, findings = verdict(good_machine(cpuidle="intel_idle", keep_cpus_awake="off"))
    assert not any("cpuidle" in f.what for f in findings)


def test_no_real_time_priority_fails_and_says_how_to_grant_it() -> None:
    hold, findings = verdict(good_machine(fifo_allowed=False, fifo_error="Operation not permitted",
                                          floors=[floor("normal", 4e-4, 3e-3)]))  # fmt: skip
    assert not hold
    refused = next(f for f in findings if "refused" in f.what)
    assert refused.level == "fail" and "setcap" in refused.fix and "limits.conf" in refused.fix


def test_a_floor_that_stalls_past_the_feedback_rule_fails() -> None:
    hold, findings = verdict(good_machine(floors=[floor("SCHED_FIFO 80", 4e-5, 2.5e-3)]))
    assert not hold
    assert next(f for f in findings if f.what.startswith("real-time floor")).level == "fail"


@pytest.mark.parametrize("placement", ["off", "host"])
def test_with_the_chain_on_one_cpu_only_the_watchdog_limits_a_stall(placement: str) -> None:
    """A stall then freezes the daemon with its modules: the 3-cycle rule never sees it. With the
    modules off the daemon's CPU ('host', 'off') a stall silences them: a fault."""
    spread = good_machine(chain_cpu=placement, floors=[floor("SCHED_FIFO 80", 4e-5, 6e-3)])
    hold, findings = verdict(spread)
    found = next(f for f in findings if f.what.startswith("real-time floor"))
    assert not hold and found.level == "fail" and "--serve-bus" in found.fix and "chain_cpu" in found.fix
    hold, findings = verdict(dataclasses.replace(spread, chain_cpu="auto", rt_runtime_us=-1))
    assert hold and all(f.level == "ok" for f in findings)
    late = [floor("SCHED_FIFO 80", 4e-5, 25e-3)]
    past_watchdog = dataclasses.replace(spread, chain_cpu="auto", floors=late)
    hold, findings = verdict(past_watchdog)
    found = next(f for f in findings if f.what.startswith("real-time floor"))
    assert not hold and found.level == "fail" and "free the machine" in found.fix


def test_a_noisy_p99_fails_even_without_stalls() -> None:
    assert not verdict(good_machine(floors=[floor("SCHED_FIFO 80", 2e-4, 5e-4)]))[0]


def test_one_cpu_fails_and_soft_problems_only_warn() -> None:
    assert not verdict(good_machine(cpus=1))[0]
    soft = good_machine(memlock_ok=False, memlock_error="ENOMEM", preemption="none", thp="always", bus="down")
    hold, findings = verdict(soft)
    assert hold  # each of these costs latency, none makes the rate impossible
    assert [f.level for f in findings if f.level != "ok"] == ["warn"] * 4


def test_rt_throttling_below_90_percent_warns() -> None:
    _, findings = verdict(good_machine(rt_runtime_us=500_000))
    assert next(f for f in findings if "RT throttling" in f.what).level == "warn"


def test_rt_throttling_warns_when_the_chain_shares_one_cpu() -> None:
    """Per CPU, the throttle stops the whole pinned chain for the rest of the second (traced: 52 ms)."""
    _, findings = verdict(good_machine(chain_cpu="auto"))
    throttle = next(f for f in findings if "RT throttling" in f.what)
    assert throttle.level == "warn" and "stops up to 50 ms" in throttle.what and "-1" in throttle.fix
    _, findings = verdict(good_machine(chain_cpu="auto", rt_runtime_us=-1))
    assert not any("RT throttling" in f.what for f in findings)
    _, findings = verdict(good_machine(chain_cpu="auto", rt_runtime_us=1_000_000))  # all of it: none
    assert next(f for f in findings if "RT throttling" in f.what).level == "ok"
    for apart in ("host", "off"):  # the modules are not on the daemon's CPU: 95 % is not reached
        _, findings = verdict(good_machine(chain_cpu=apart))
        assert next(f for f in findings if "RT throttling" in f.what).level == "ok"


def test_the_floor_measures_a_real_clock() -> None:
    fl = measure_floor(PERIOD, 0.2, 0)
    assert fl.scheduling == "normal" and fl.seconds == pytest.approx(0.2)
    assert 0.0 <= fl.p50_s <= fl.p99_s <= fl.p999_s <= fl.max_s


def test_the_real_time_floor_runs_where_the_daemon_would() -> None:
    """Under 'host' the daemon's thread is pinned to the last CPU, so its floor is too; the
    process's own affinity is given back afterwards (the doctor measures more after it)."""
    allowed = os.sched_getaffinity(0)
    if len(allowed) < 2:
        pytest.skip(f"one CPU here ({sorted(allowed)}): 'host' pins nothing")
    try:
        pinned = measure_floor(PERIOD, 0.05, 50, chain_cpu="host")
    except RealtimeUnavailable as exc:
        pytest.skip(f"SCHED_FIFO refused here: {exc}")
    assert pinned.cpus == (max(allowed),)
    assert pinned.scheduling == f"SCHED_FIFO 50 on CPU {max(allowed)}"
    assert os.sched_getaffinity(0) == allowed
    free = measure_floor(PERIOD, 0.05, 50, chain_cpu="off")
    assert free.cpus == tuple(sorted(allowed)) and free.scheduling == "SCHED_FIFO 50"
    assert measure_floor(PERIOD, 0.05, 0, chain_cpu="host").cpus == tuple(sorted(allowed))  # normal: free


def test_machine_readings_are_among_the_known_values() -> None:
    assert preemption_model() in ("none", "voluntary", "full", "rt", "unknown", "lazy", "dynamic")
    assert thp_mode() in ("always", "madvise", "never", "unknown")


def test_doctor_command_prints_a_verdict_and_writes_json(tmp_path: Path) -> None:
    out = tmp_path / "doctor.json"
    r = subprocess.run(
        [sys.executable, "-m", "service.cli", "doctor", "--seconds", "1", "--json", str(out)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert r.returncode in (0, 1), r.stderr
    assert "verdict:" in r.stdout and "floor, normal" in r.stdout
    data = json.loads(out.read_text())
    assert data["hold"] == (r.returncode == 0)
    assert data["facts"]["cpus"] >= 1 and data["findings"]


def test_the_floor_is_measured_with_the_cpus_kept_awake_as_asked() -> None:
    kept = measure_floor(PERIOD, 0.05, 0, keep_cpus_awake="on")
    assert kept.scheduling == "normal + pollers"
    assert measure_floor(PERIOD, 0.05, 0, keep_cpus_awake="off").scheduling == "normal"


def test_floor_only_prints_json_for_the_bench() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "service.cli", "doctor", "--floor-only", "0.2", "--rt-priority", "0"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    fl = json.loads(r.stdout.strip().splitlines()[-1])
    assert fl["scheduling"] == "normal" and fl["p99_s"] >= 0


def test_the_floor_s_jitter_is_the_period_s_as_the_daemon_s_statistics_measure_it() -> None:
    """Every wake-up equally late is no jitter at all; lateness that alternates is, twice over."""
    start = np.arange(1000) * PERIOD
    steady = Floor.of("x", np.full(1000, 30e-6), PERIOD, start + 30e-6)
    assert steady.p99_s == pytest.approx(30e-6) and steady.jitter_p99_s == pytest.approx(0.0, abs=1e-12)
    late = np.where(np.arange(1000) % 2 == 0, 0.0, 30e-6)
    alternating = Floor.of("x", late, PERIOD, start + late)
    assert alternating.jitter_p99_s == pytest.approx(30e-6)
    assert math.isnan(Floor.of("x", late, PERIOD).jitter_p99_s)  # no wake times, no jitter


def test_cpus_that_change_speed_warn_with_the_figure_and_never_fail() -> None:
    steady = [CpuSpeed(0, 50, 2e-3, 2.1e-3, 2.3e-3), CpuSpeed(1, 50, 2e-3, 2.0e-3, 2.2e-3)]
    hold, findings = verdict(good_machine(cpu_speed=steady))
    assert hold and next(f for f in findings if f.what.startswith("CPU speed")).level == "ok"
    swinging = [steady[0], CpuSpeed(1, 50, 2e-3, 3.4e-3, 3.5e-3)]  # the reference VM's slow phase
    hold, findings = verdict(good_machine(cpu_speed=swinging))
    speed = next(f for f in findings if f.what.startswith("CPU speed"))
    assert hold and speed.level == "warn" and "1.75x" in speed.what and "CPU 1" in speed.what
    assert "headroom" in speed.fix


def test_the_cpu_speed_is_measured_on_every_cpu_and_the_affinity_restored() -> None:
    import os

    before = os.sched_getaffinity(0)
    speeds = measure_cpu_speed(0.2, every_s=0.001)
    assert [c.cpu for c in speeds] == sorted(before) and os.sched_getaffinity(0) == before
    for c in speeds:
        assert c.samples >= 5 and 0.0 < c.best_s <= c.p50_s <= c.p90_s and c.spread >= 1.0

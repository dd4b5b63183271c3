"""check-module against the emulator: the real twin passes every clause; each deliberately wrong
twin, and each fault the emulator can inject, fails exactly the clauses it breaks.

The emulator runs in `sync` time in a thread on python-can's `virtual` bus and the prober sends
each SYNC once the last is answered (the module's clock is the SYNCs, so timing figures are in
periods, as on hardware paced at 1 kHz). One CLI run goes through the userspace hub.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from support import CLI, CONFIG, ROOT, user_chain, wait_until

from drivers.bus import BusConfig, open_bus
from drivers.codec import CurrentCmd
from drivers.conformance import CheckResult, Prober, Suite, Verdict
from drivers.identity import ModuleIdentity
from drivers.protocol import ModuleState, NmtCommand
from service.config import load_config
from service.harness.lockstep import make_emulator
from virtual_bus.device import FirmwareTwin
from virtual_bus.emulator import Emulator

_chan = itertools.count()
MOTION = {
    "ENABLE reported at once",
    "cycle 4: command acts at the next SYNC",
    "cycle 4: stale command ignored, STALE_COMMAND",
    "cycle 4: one cycle of slack",
    "cycle 1: seq wraps at 65536",
    "current limit: clamped, OVERCURRENT",
    "watchdog: 20 ms without a command",
    "ESTOP latched until CLEAR_FAULT",
}


@contextmanager
def _emulator(*overrides: str, paced: bool = False) -> Iterator[tuple[Emulator, Prober]]:
    cfg = load_config(CONFIG, ["emulator.settle_s=0.0", "emulator.nodes=[1]", *overrides])
    channel = f"check-module-{os.getpid()}-{next(_chan)}"
    emu_bus, host = open_bus(BusConfig("virtual", channel)), open_bus(BusConfig("virtual", channel))
    emu = make_emulator(cfg, emu_bus)
    stop = threading.Event()
    emu.boot()
    th = threading.Thread(target=emu.run, args=(stop,), daemon=True)
    th.start()
    try:
        yield emu, Prober(host, 1, paced=paced)
    finally:
        stop.set()
        th.join(5)
        emu.arm.close()
        host.shutdown()
        emu_bus.shutdown()


def _run(
    emu: Emulator, p: Prober, *, motion: bool = True, expected: ModuleIdentity | None = None
) -> list[CheckResult]:
    results = Suite(1, current_limit_a=1.5, expected=expected, allow_motion=motion).run(p)
    assert emu.twins[0].state is not ModuleState.ENABLED  # always left disabled
    return results


def _failed(results: list[CheckResult]) -> set[str]:
    return {r.name for r in results if r.verdict is Verdict.FAIL}


def test_the_emulated_module_keeps_every_clause() -> None:
    with _emulator() as (emu, p):
        results = _run(emu, p, expected=load_config(CONFIG).modules[0].identity())
    assert len(results) == 15
    assert _failed(results) == set(), [r for r in results if r.verdict is Verdict.FAIL]
    assert all(r.verdict is Verdict.PASS for r in results)
    watchdog = next(r for r in results if r.name.startswith("watchdog"))
    assert "EMCY WATCHDOG 2" in watchdog.measured or "EMCY WATCHDOG 19" in watchdog.measured


def test_without_motion_nothing_is_ever_enabled() -> None:
    with _emulator() as (emu, p):
        results = _run(emu, p, motion=False)
        assert all(t.new is not ModuleState.ENABLED for t in emu.transitions)
    assert {r.name for r in results if r.verdict is Verdict.SKIP} == MOTION
    assert _failed(results) == set()


class _IgnoresEnable(FirmwareTwin):
    def _on_nmt(self, command: NmtCommand, now_s: float, out: list) -> None:  # type: ignore[type-arg]
        if command is not NmtCommand.ENABLE:
            super()._on_nmt(command, now_s, out)


class _AppliesStaleCommands(FirmwareTwin):
    def _on_current_cmd(self, cmd: CurrentCmd) -> None:
        latest, self.latest_sync_seq = self.latest_sync_seq, cmd.seq  # any sequence goes ...
        try:
            super()._on_current_cmd(cmd)  # ... the rest (state, limit) as the real module
        finally:
            self.latest_sync_seq = latest


def _twin_class(emu: Emulator, cls: type[FirmwareTwin]) -> None:
    emu.twins[0].__class__ = cls  # the same module with one behaviour changed (no state of its own)


def test_a_module_that_ignores_enable_fails_every_motion_check_and_only_those() -> None:
    with _emulator() as (emu, p):
        _twin_class(emu, _IgnoresEnable)
        assert _failed(_run(emu, p)) == MOTION


def test_a_module_that_applies_stale_commands_fails_the_stale_check_only() -> None:
    with _emulator() as (emu, p):
        _twin_class(emu, _AppliesStaleCommands)
        assert _failed(_run(emu, p)) == {"cycle 4: stale command ignored, STALE_COMMAND"}


def test_a_40_ms_watchdog_fails_the_watchdog_check_with_its_time() -> None:
    with _emulator("emulator.watchdog_ms=40") as (emu, p):
        results = _run(emu, p)
    assert _failed(results) == {"watchdog: 20 ms without a command"}
    assert "no WATCHDOG EMCY within 30 ms" in next(
        r.measured for r in results if r.name.startswith("watchdog")
    )


def test_announce_only_at_boot_fails_the_announce_period_check_only() -> None:
    with _emulator() as (emu, p):
        emu.twins[0].announce_period_s = 1e9
        assert _failed(_run(emu, p, motion=False)) == {"ANNOUNCE once per second"}


def test_a_module_of_another_identity_fails_the_identity_check_only() -> None:
    other = ModuleIdentity(51.0, 2000, 17, 0.321)
    with _emulator() as (emu, p):
        assert _failed(_run(emu, p, motion=False, expected=other)) == {
            "ANNOUNCE: protocol version and identity"
        }


@pytest.mark.parametrize(
    "fault", ["drop_feedback:node=1,at=0,duration=100", "unplug:node=1,at=0,duration=100"]
)
def test_a_module_that_never_answers_fails_one_check_and_the_rest_do_not_run(fault: str) -> None:
    with _emulator(f'emulator.faults=["{fault}"]') as (emu, p):
        results = _run(emu, p)
    assert [(r.name, r.verdict) for r in results] == [("the node answers SYNC", Verdict.FAIL)]


@pytest.mark.wall_time  # paced against the wall clock: a stall reads as a late reply
def test_replies_two_periods_late_fail_the_feedback_check_only() -> None:
    # paced (a SYNC per millisecond of wall time): unpaced, every SYNC would wait out its reply timeout
    fault = 'emulator.faults=["delay_feedback:node=1,at=0,duration=100,delay=0.002"]'
    with _emulator(fault, paced=True) as (emu, p):
        p.settle = lambda limit_s=2.0: True  # type: ignore[method-assign]  # late replies never settle
        results = _run(emu, p, motion=False)
    assert _failed(results) == {"cycle 2: FEEDBACK carries its SYNC's seq"}


def test_a_module_latched_in_overtemperature_fails_what_needs_it_disabled_or_enabled() -> None:
    with _emulator('emulator.faults=["overtemperature:node=1,at=0,duration=100"]') as (emu, p):
        results = _run(emu, p)
    assert _failed(results) == MOTION | {
        "DISABLED ignores CURRENT_CMD",
        "foreign frames and wrong DLC ignored",
    }


def test_encoder_faults_are_the_hosts_to_find_not_the_modules() -> None:
    """A stuck encoder is invisible to the module itself (the host's plausibility check finds it)."""
    with _emulator('emulator.faults=["encoder_stuck:node=1,at=0,duration=100"]') as (emu, p):
        assert _failed(_run(emu, p)) == set()


def _ctrl_c_deliverable() -> None:
    """In the child: SIGINT as a terminal would deliver it. WHY: a shell starts a background job
    (`make test &`, a CI runner's script) with SIGINT ignored, children inherit that, and Python
    then installs no KeyboardInterrupt handler, so the Ctrl-C below never arrived: 15 of 15
    tries ran to the end on a clean-clone CI run started that way."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.wall_time
def test_cli_through_the_hub_passes_writes_json_and_ctrl_c_leaves_the_module_disabled(tmp_path: Path) -> None:
    # the normal scheduler for all (the subject is the CLI's output and its Ctrl-C, not real time)
    with user_chain(tmp_path, rt_priority=0) as port:
        check = [*CLI, "check-module", "--node", "1", "--allow-motion", "--set", f"bus.port={port}"]
        check += ["--rt-priority", "0"]
        out = tmp_path / "checks.json"
        # unpaced (the chain's emulator runs in sync time): the clauses' timing is the unit tests'
        # (and the paced one's above); here a stalled VM must not fail a test of the CLI
        r = subprocess.run(
            [*check, "--fast", "--json", str(out)], capture_output=True, text=True, cwd=ROOT, timeout=120
        )
        assert r.returncode == 0, r.stdout + r.stderr
        assert "15/15 run checks passed" in r.stdout
        rows = json.loads(out.read_text())
        assert len(rows) == 15 and {row["verdict"] for row in rows} == {"PASS"}
        # Ctrl-C while the (paced, slower) motion checks run: the module must end DISABLED. The
        # interrupt goes out when the first motion check's line is read; on a loaded machine the
        # remaining checks (a few hundred ms) can end before it lands, so the run is repeated
        # until one is interrupted (each must leave the module disabled either way).
        interrupted = 0
        for _ in range(5):
            p = subprocess.Popen(
                check,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
                cwd=ROOT,
                preexec_fn=_ctrl_c_deliverable,
            )
            assert p.stdout is not None
            for line in p.stdout:
                if "ENABLE reported at once" in line:
                    break
            p.send_signal(signal.SIGINT)
            code = p.wait(30)
            rest = p.stdout.read()
            if code == 130:  # interrupted (mrm-hil's exit for Ctrl-C): nothing ran after it
                assert sum("PASS" in line or "FAIL" in line for line in rest.splitlines()) == 0, rest
                interrupted += 1
                break
            assert code in (0, 1) and "run checks passed" in rest, rest  # it finished first
        assert interrupted == 1, "no run was interrupted during its motion checks in 5 tries"
        scan = [*CLI, "scan", "--set", f"bus.port={port}"]
        wide = {**os.environ, "COLUMNS": "200"}  # the table's state column in full
        seen: list[str] = []

        def node_1_disabled() -> bool:
            seen.append(
                subprocess.run(scan, capture_output=True, text=True, cwd=ROOT, timeout=60, env=wide).stdout
            )
            return any(line.startswith("│    1 ") and "DISABLED" in line for line in seen[-1].splitlines())

        try:
            wait_until(node_1_disabled, 30, "module 1 to report DISABLED after Ctrl-C")
        except AssertionError as exc:
            raise AssertionError(f"{exc}; scan said:\n{seen[-1]}") from None

"""Remote commands, applied by the loop at a cycle boundary (never from a Zenoh thread).

Validation of the payload already happened in service.telemetry.commands; here are
the rules that depend on the robot's state: a new controller or trajectory only
while disabled (a reference or law must never jump under power), enable refused
in FAULT. The inbox is drained after each cycle's commands are out, so an ESTOP
reaches the modules within one period of arriving.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol

from service.controllers.base import Controller
from service.controllers.params import TrajectoryParams
from service.loop import ControlLoop, EnableRefused, RobotState
from service.telemetry.commands import Command, ControllerArgs, Verb
from service.trajectory import SineTrajectory


class Answerable(Protocol):
    """A command waiting for the loop's verdict (a PendingCommand, or one forwarded by the worker)."""

    @property
    def command(self) -> Command: ...

    def reply(self, ok: bool, error: str | None = None) -> None: ...


class CommandSource(Protocol):
    def drain(self) -> Sequence[Answerable]: ...


class RemoteCommands:
    def __init__(self, inbox: CommandSource, make_controller: Callable[[str], Controller]) -> None:
        self.inbox = inbox
        self.make_controller = make_controller
        self.applied = 0
        self.refused = 0

    def __call__(self, loop: ControlLoop) -> None:
        for pending in self.inbox.drain():
            ok, error = self._apply(loop, pending)
            self.applied += ok
            self.refused += not ok
            pending.reply(ok, error)

    def _apply(self, loop: ControlLoop, pending: Answerable) -> tuple[bool, str | None]:
        cmd = pending.command
        if cmd.verb is Verb.ESTOP:
            loop.estop("estop (remote command)")
            return True, None
        if cmd.verb is Verb.DISABLE:
            loop.disable("disable (remote command)")
            return True, None
        if cmd.verb is Verb.ENABLE:
            try:
                loop.request_enable()
            except EnableRefused as exc:  # the wire's {"ok": false, "error": ...}
                return False, str(exc)
            return True, None
        if cmd.verb is Verb.CLEAR:
            loop.clear()
            return True, None
        if loop.state is RobotState.ENABLED:
            return False, f"{cmd.verb.value}: only while disabled (disable first)"
        if cmd.verb is Verb.CONTROLLER and isinstance(cmd.args, ControllerArgs):
            loop.controller = self.make_controller(cmd.args.name)
            loop.sink.event("state", f"controller → {cmd.args.name}", controller=cmd.args.name)
            loop.publish_status()
            return True, None
        if cmd.verb is Verb.TRAJECTORY and isinstance(cmd.args, TrajectoryParams):
            loop.trajectory = SineTrajectory.from_params(cmd.args)
            loop.sink.event("state", "new trajectory", **cmd.args.model_dump())
            return True, None
        return False, f"{cmd.verb.value}: malformed command"

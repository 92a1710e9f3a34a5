"""The motion runner of a scan session: the runner's cycles with the session's pause, abort and trip checks."""

from __future__ import annotations

import threading

import numpy as np

from rus_service.control.motion import Primitive
from rus_service.control.runner import run_primitive
from rus_service.scan_state import ScanState, ScanStateMachine
from rus_service.session_types import SessionAborted, SessionFault


class ProcedureRunner:
    """The motion runner with the session's pause/abort/trip checks between cycles."""

    def __init__(self, runner, sm: ScanStateMachine, abort: threading.Event, resume: threading.Event):
        self.runner = runner
        self.sm = sm
        self.abort = abort
        self.resume = resume
        self.recorders = runner.recorders
        self.held_s = 0.0  # robot time spent holding in PAUSED
        # watch(t_s) before every cycle the session commands (robot time, s): the session's own sensing at its
        # rate (the respiration estimate's frames); apart from the runner's recorders, which record every cycle
        self.watchers: list = []

    @property
    def active_s(self) -> float:
        """Robot time [s] outside PAUSED holds: the clock of a motion's time budget, which a pause must not use up."""
        return self.runner.t_s - self.held_s

    @property
    def core(self):
        return self.runner.core  # follows a tool change

    @property
    def t_s(self) -> float:
        return self.runner.t_s

    def observation(self):
        return self.runner.observation()

    def bias_ft(self, duration_s: float = 0.2) -> None:
        self.runner.bias_ft(duration_s)

    def _raise_on_trip(self) -> None:
        trip = self.core.supervisor.trip
        if trip is not None:
            raise SessionFault(f"{trip.reason.value}: {trip.detail}")

    def checkpoint(self, T_hold: np.ndarray) -> None:
        self._raise_on_trip()  # a trip or an abort first: the watchers' sensing never delays the safe stop
        if self.abort.is_set():
            raise SessionAborted("operator abort")
        for watch in self.watchers:
            watch(self.runner.t_s)
        while self.sm.state == ScanState.PAUSED:  # hold still; the primitive is frozen
            if self.abort.is_set():
                raise SessionAborted("operator abort while paused")
            t0 = self.runner.t_s
            self.runner.cycle(T_hold)
            self.held_s += self.runner.t_s - t0
            self._raise_on_trip()
            self.resume.wait(0.0)

    def cycle(self, T: np.ndarray):
        self.checkpoint(T)
        return self.runner.cycle(T)

    def run(self, primitive: Primitive, max_s: float, on_cycle=None) -> str:
        """Run a primitive to its outcome (`run_primitive`) with the checkpoint between cycles and after the
        outcome; its time budget max_s counts `active_s` (a pause does not use it up). on_cycle(out) after
        every cycle."""
        return run_primitive(
            self.runner, primitive, max_s, clock=lambda: self.active_s, checkpoint=self.checkpoint, on_cycle=on_cycle
        )

"""The motion runner: what the scan procedure drives, whatever executes the control cycles; and the one
loop that runs a motion primitive to its outcome (`run_primitive`).

A runner has `core` (the control core, or a view of one in another process: `supervisor.trip`,
`controller.T_base_tool_d`, `model`, `set_gains`, `request_estop`, `reset`), `cycle(T_base_tool_d)`
(one control cycle towards a target pose, base frame, m; returns a `CycleOutput`), `t_s` (robot time,
s), `recorders` (callables `record(snapshot, out)` run after every cycle; `snapshot` has `t_s`, `q`
(rad) and `tau_measured` (Nm)), `last_compute_s` (wall time of the last cycle's control computation, s),
`last_compute_cpu_s` (the same computation's CPU time on its thread, s, which other processes' load does
not inflate; None where it is not measured), `bias_ft(duration_s)`, `q()` and `tool_changed(tool)`.
Implementations: `rus_service.control.lockstep.LockstepRunner` (the control core in-process, one cycle
per physics step of a simulated cell) and `rus_service.control.rt_runner.RTRunner` (the real-time
control process over shared memory: the real robot, or the cell behind the wire-level emulators).
`PrimitiveRunner` holds what they share: running motion primitives on top of `cycle`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from rus_service.control.motion import MotionObservation, Primitive

if TYPE_CHECKING:
    from rus_service.control.core import CycleOutput


def run_primitive(
    runner: Any,
    primitive: Primitive,
    max_s: float,
    *,
    clock: Callable[[], float] | None = None,
    checkpoint: Callable[[np.ndarray], None] | None = None,
    on_cycle: Callable[[CycleOutput], None] | None = None,
) -> str:
    """Run `primitive` on `runner` to its outcome, one control cycle per target it gives.

    Before every cycle (and once more after the outcome) `checkpoint(T)` runs with the target of the last
    cycle (base frame, m; the controller's target before the first): the place for the caller's pause,
    abort and trip checks, which may hold there or raise. Then a latched trip ends the run in
    "tripped:<reason>", and `clock()` (robot time, s; default the runner's `t_s`) past its value at the
    start + max_s in "timeout" (math.inf: no time budget). After every cycle `on_cycle(out)` runs with its
    `CycleOutput`: the place for per-cycle work (B-mode frames, fan decisions), which may itself run motions.
    """
    clock = clock or (lambda: runner.t_s)
    t_end = clock() + max_s
    T = runner.core.controller.T_base_tool_d
    while primitive.outcome is None:
        if checkpoint is not None:
            checkpoint(T)
        trip = runner.core.supervisor.trip
        if trip is not None:
            return f"tripped:{trip.reason.value}"
        if clock() >= t_end:
            return "timeout"
        T = primitive.update(runner.observation())
        out = runner.cycle(T)
        if on_cycle is not None:
            on_cycle(out)
    if checkpoint is not None:
        checkpoint(T)
    return primitive.outcome


class PrimitiveRunner:
    """Motion primitives on top of `cycle`; subclasses provide `core`, `cycle`, `t_s`, `dt_s` (s per
    cycle) and `last`."""

    last: CycleOutput | None = None  # the CycleOutput of the newest cycle, None before the first
    core: Any
    dt_s: float
    cycle: Callable[..., CycleOutput]

    @property
    def t_s(self) -> float:
        """Robot time (s)."""
        raise NotImplementedError

    def observation(self) -> MotionObservation:
        out = self.last
        if out is None:
            out = self.cycle(self.core.controller.T_base_tool_d)
        return MotionObservation(self.t_s, out.T_base_tool, out.wrench_tool)

    def run(self, primitive: Primitive, max_s: float, on_cycle: Callable[[CycleOutput], None] | None = None) -> str:
        """Run a primitive to its outcome (`run_primitive`): "tripped:<reason>" if the supervisor trips,
        "timeout" past max_s (s of robot time); on_cycle(out) after every cycle."""
        return run_primitive(self, primitive, max_s, on_cycle=on_cycle)

    def hold(self, duration_s: float) -> None:
        """Hold the current target for duration_s of robot time."""
        T = self.core.controller.T_base_tool_d.copy()
        for _ in range(int(round(duration_s / self.dt_s))):
            self.cycle(T)

"""Lock-step, in-process: one control cycle per physics step of a simulated cell.

Deterministic and as fast as the machine allows; for tests, evaluation and data generation. The
control path is the real one (estimation, impedance, safety supervisor, torque guard); only the
wire (FRI, Net F/T) is left out — the wire-level emulators cover that path.
"""

from __future__ import annotations

import time

import numpy as np

from rus_service.control.core import ControlCore, CycleInput, CycleOutput
from rus_service.control.runner import PrimitiveRunner


class LockstepRunner(PrimitiveRunner):
    def __init__(self, cell, core: ControlCore):
        self.cell = cell
        self.core = core
        self.dt_s = cell.dt_s
        self._ft_seq = None
        self._ft_t_s = 0.0
        self.last: CycleOutput | None = None
        self.last_compute_s = 0.0  # wall time of the last control cycle's computation, s
        self.last_compute_cpu_s = 0.0  # its CPU time on this thread, s (preemption not counted)
        self.recorders: list = []

    @property
    def t_s(self) -> float:
        return self.cell.arm_snapshot().t_s

    def cycle(self, T_base_tool_d: np.ndarray) -> CycleOutput:
        """Refresh the target (and heartbeat), run one control cycle, step the cell."""
        snap = self.cell.arm_snapshot()
        ft = self.cell.ft_reading()
        if ft.ft_sequence != self._ft_seq:
            self._ft_seq = ft.ft_sequence
            self._ft_t_s = snap.t_s
        self.core.set_target(T_base_tool_d, snap.t_s)
        self.core.heartbeat(snap.t_s)
        start_ns, start_cpu_ns = time.perf_counter_ns(), time.thread_time_ns()
        out = self.core.cycle(CycleInput(snap.t_s, snap.q, ft.wrench, self._ft_t_s, ft_saturated=ft.saturated))
        self.last_compute_cpu_s = (time.thread_time_ns() - start_cpu_ns) * 1e-9
        self.last_compute_s = (time.perf_counter_ns() - start_ns) * 1e-9
        self.cell.command_torque(out.tau_nm)
        self.cell.step()
        self.last = out
        for record in self.recorders:
            record(snap, out)
        return out

    def bias_ft(self, duration_s: float = 0.2) -> None:
        """Hold still in free space and take the F/T bias from the mean of the readings (the noise of one
        sample would otherwise become a force offset)."""
        readings = []
        self.recorders.append(lambda snap, out: readings.append(self.cell.ft_reading().wrench))
        try:
            self.hold(duration_s)
        finally:
            self.recorders.pop()
        self.core.bias_ft(np.mean(readings, axis=0), self.cell.arm_snapshot().q)

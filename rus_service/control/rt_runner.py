"""The motion runner over the real-time control process (`rus_service.control.runner` has the shape).

`RTRunner` drives `RTControlHandle`: every `cycle(T_base_tool_d)` streams the target (with a heartbeat)
through shared memory and returns the state of the next control cycle the real-time process ran.
What the procedure reads of the control core (`core.supervisor.trip`, `core.controller.T_base_tool_d`,
`core.model`, ...) is a view built from the process's state record; what it asks (`set_gains`,
`request_estop`, `reset`, a tool change, an F/T bias) goes through the command record and is confirmed
by the loop's `applied_*` counters.

Who advances the robot:
- the real robot (or an emulator in real time): the robot's clock. `cycle` waits for the next cycle.
  Between calls (a registration, a wait for the operator) the loop's stale-target watchdog would trip;
  `keep_alive=True` runs a thread that re-streams the last target and a heartbeat whenever no cycle ran
  for `KEEP_ALIVE_PERIOD_S`: the loop then holds where the application last asked, and the watchdogs
  still trip if this process dies or its threads stop. Once a trip is latched, or the application asked
  for an e-stop or a fault stop (`hold_only`), it sends heartbeats only: the loop's safe stop holds the
  tool where its retract ended, never where the last scan target was.
- a lock-step simulation: `step`, a callable that runs one robot cycle (the FRI emulator sends its
  monitoring message, the loop answers, the cell steps). Robot time then advances only in `cycle`, so
  a long computation of the application (registration, a wait for the operator) does not age the
  target; the loop is started with `robot_timeout_s=None` for that.

Robot time: the loop's clock (s since its first FRI message) plus `time_offset_s`, so that the
runner's `t_s` is on the same clock as the devices' timestamps (the simulated cell's time in
simulation).
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from rus_service.control.core import CycleOutput
from rus_service.control.impedance import ImpedanceGains
from rus_service.control.robot_model import RobotModel
from rus_service.control.rt_process import RTControlHandle, RTState, Termination
from rus_service.control.runner import PrimitiveRunner
from rus_service.control.safety import SafetyLimits, Trip

REQUEST_CYCLES = 2000  # cycles a request (reset, tool change, bias) may take to be applied
KEEP_ALIVE_PERIOD_S = 0.02  # real time: re-stream the last target when no cycle ran for this long


class RTLoopEnded(RuntimeError):
    """The real-time process ended (its termination reason is in the message) or stopped answering."""


@dataclass(frozen=True)
class CycleSnapshot:
    """What a recorder gets of the robot each cycle: robot time (s), joint angles (rad), measured joint
    torques (Nm)."""

    t_s: float
    q: np.ndarray
    tau_measured: np.ndarray


class RTSupervisorView:
    """The real-time process's safety supervisor as the last state record shows it."""

    def __init__(self, runner: RTRunner, limits: SafetyLimits):
        self._runner = runner
        self.limits = limits
        self.estop_requested = False  # asked by this application, until a reset

    @property
    def trip(self) -> Trip | None:
        st = self._runner.state
        if st.trip is None:
            return None
        return Trip(st.trip, st.trip_t_s + self._runner.time_offset_s, "latched by the real-time process")

    @property
    def tripped(self) -> bool:
        return self._runner.state.trip is not None

    @property
    def max_force_since_trip_n(self) -> float:
        return self._runner.state.max_force_since_trip_n


class RTControllerView:
    """The controller's target as this application streams it (base frame, m), and its null-space posture as
    the loop's state record shows it (rad)."""

    def __init__(self, runner: RTRunner, T_base_tool_d: np.ndarray):
        self._runner = runner
        self.T_base_tool_d = T_base_tool_d

    @property
    def q_posture(self) -> np.ndarray:
        """(7,) the null-space posture the loop's controller moves to, rad."""
        return self._runner.state.q_posture.copy()


class RTCoreView:
    """The control core of the real-time process, seen and commanded from the application."""

    def __init__(self, runner: RTRunner, model: RobotModel, limits: SafetyLimits, T_base_tool_d: np.ndarray):
        self._runner = runner
        self.model = model
        self.supervisor = RTSupervisorView(runner, limits)
        self.controller = RTControllerView(runner, T_base_tool_d)

    def set_gains(self, gains: ImpedanceGains, blend_s: float = 0.5) -> None:
        """New impedance gains, blended over blend_s (s); ignored by the loop while a trip is latched."""
        self._runner.handle.set_gains(gains, blend_s)

    def request_estop(self) -> None:
        """Latched by the loop at its next cycle."""
        self.supervisor.estop_requested = True
        self._runner.hold_only.set()
        self._runner.handle.request_estop()

    def request_fault(self, detail: str = "application fault") -> None:
        """The application failed: the loop latches application_fault at its next cycle and runs the safe
        stop; from now on the keep-alive sends heartbeats only, never the last target (detail stays with the
        application: the loop's trip names the reason)."""
        self._runner.hold_only.set()
        self._runner.handle.request_fault()

    def set_posture(self, q_posture: np.ndarray, blend_s: float = 0.0) -> None:
        """A new null-space posture (7,) rad blended over blend_s (s), confirmed by the loop; ValueError naming
        the field if it refuses (out of its bounds, or a trip is latched: ControlCore.set_posture)."""
        runner = self._runner
        refused = runner.state.commands_refused
        seq = runner.handle.set_posture(q_posture, blend_s)
        st = runner.advance_until(lambda s: s.applied_posture_seq >= seq, "posture", self.controller.T_base_tool_d)
        if st.commands_refused > refused:
            why = f"the {st.trip.value} trip is latched" if st.trip is not None else "out of its bounds"
            raise ValueError(f"q_posture: the real-time process refused it ({why}: impedance.check_posture)")

    def set_max_force(self, max_force_n: float) -> None:
        """A new contact-force trip (N), confirmed by the loop; ValueError with the reason if it refuses
        (a trip is latched, or the contact force is at or above it)."""
        runner = self._runner
        refused = runner.state.commands_refused
        seq = runner.handle.set_max_force(max_force_n)
        st = runner.advance_until(lambda s: s.applied_limits_seq >= seq, "force limit")
        if st.commands_refused > refused or st.max_force_n != max_force_n:
            force = float(np.linalg.norm(st.wrench_tool[:3]))
            why = (
                f"the {st.trip.value} trip is latched" if st.trip is not None else f"the contact force is {force:.2f} N"
            )
            raise ValueError(f"max_force_n: the real-time process refused {max_force_n:.2f} N ({why})")
        self.supervisor.limits = dataclasses.replace(self.supervisor.limits, max_force_n=float(max_force_n))

    def reset(self, t_s: float | None = None) -> None:
        """Reset a latched trip and hold where the tool is; raises ValueError if the loop refuses (the
        tripping condition persists). t_s is unused: the loop resets at its own time."""
        runner = self._runner
        refused = runner.state.reset_refused
        seq = runner.handle.reset()
        st = runner.advance_until(lambda s: s.applied_reset_seq >= seq, "reset")
        if st.reset_refused > refused:
            raise ValueError(f"reset refused by the real-time process: {st.trip.value if st.trip else 'trip'} persists")
        self.supervisor.estop_requested = False
        runner.hold_only.clear()
        self.controller.T_base_tool_d = st.T_base_tool.copy()


class RTRunner(PrimitiveRunner):
    """Runner over a started `RTControlHandle` whose loop already commands the robot.

    step: one robot cycle (lock-step simulation) or None (the robot's own clock). cycle_timeout_s: how
    long (wall clock) a cycle may take before RTLoopEnded. keep_alive: real time only, see the module
    docstring; `close()` stops it. One thread drives the runner at a time (`cycle` holds a lock, so an
    RPC thread's reset and the session thread do not interleave).
    """

    def __init__(
        self,
        handle: RTControlHandle,
        step: Callable[[], None] | None = None,
        time_offset_s: float = 0.0,
        cycle_timeout_s: float = 2.0,
        keep_alive: bool = False,
    ):
        if keep_alive and step is not None:
            raise ValueError("keep_alive is for a robot with its own clock (step=None)")
        self.handle = handle
        self._step = step
        self.time_offset_s = float(time_offset_s)
        self.cycle_timeout_s = float(cycle_timeout_s)
        self.dt_s = 1e-3
        self.recorders: list = []
        self.last: CycleOutput | None = None
        self._lock = threading.RLock()
        self._models = {handle.config.tool: RobotModel(handle.config.tool)}
        self.state: RTState = handle.state()
        if not self.state.commanding:
            raise RTLoopEnded("the real-time process is not commanding the robot")
        self.core = RTCoreView(self, self._model(self.state.tool), handle.config.limits, self.state.T_base_tool.copy())
        self._seen_trip = self.state.trip
        self._closed = threading.Event()
        self.hold_only = threading.Event()  # after an e-stop or a fault: the keep-alive sends heartbeats only
        self._keeper = None
        if keep_alive:
            self._keeper = threading.Thread(target=self._keep_alive, name="rt-keep-alive", daemon=True)
            self._keeper.start()

    def _keep_alive(self) -> None:
        handle = self.handle
        while not self._closed.wait(KEEP_ALIVE_PERIOD_S):
            if not self._lock.acquire(blocking=False):
                continue  # a cycle is running: the application is streaming
            try:
                if self._closed.is_set() or handle.closed:
                    return
                if self.hold_only.is_set() or handle.state().trip is not None:
                    handle.heartbeat()  # the loop keeps its safe stop; no target after a fault
                else:
                    handle.set_target(self.core.controller.T_base_tool_d)
            finally:
                self._lock.release()

    def close(self) -> None:
        """Stop the keep-alive thread (the loop's watchdogs then see the application go quiet)."""
        self._closed.set()
        if self._keeper is not None:
            self._keeper.join(1.0)

    def _model(self, tool: str) -> RobotModel:
        if tool not in self._models:
            self._models[tool] = RobotModel(tool)
        return self._models[tool]

    @property
    def t_s(self) -> float:
        return self.state.t_s + self.time_offset_s

    @property
    def last_compute_s(self) -> float:
        """Wall time of the real-time process's last control computation, s (its state record)."""
        return self.state.compute_us * 1e-6

    @property
    def last_compute_cpu_s(self) -> None:
        """Not measured: the real-time process reports wall time only."""
        return None

    def q(self) -> np.ndarray:
        return self.state.q.copy()

    def cycle(self, T_base_tool_d: np.ndarray) -> CycleOutput:
        """Stream the target (and a heartbeat); return the next control cycle's output."""
        with self._lock:
            T = np.asarray(T_base_tool_d, dtype=float)
            self.handle.set_target(T)
            self.core.controller.T_base_tool_d = T.copy()
            return self._next_cycle()

    def advance_until(
        self, done: Callable[[RTState], bool], what: str, T_base_tool_d: np.ndarray | None = None
    ) -> RTState:
        """Run cycles until done(state): streaming T_base_tool_d, or with None a heartbeat only (the loop holds
        its target); RTLoopEnded after REQUEST_CYCLES."""
        with self._lock:
            for _ in range(REQUEST_CYCLES):
                if done(self.state):
                    return self.state
                if T_base_tool_d is None:
                    self.handle.heartbeat()
                    self._next_cycle()
                else:
                    self.cycle(T_base_tool_d)
            if done(self.state):
                return self.state
            raise RTLoopEnded(f"the real-time process did not apply the {what} within {REQUEST_CYCLES} cycles")

    def _next_cycle(self) -> CycleOutput:
        before = self.state.cycle
        if self._step is not None:
            self._step()
        st = self.handle.wait_for_cycle(before, timeout_s=self.cycle_timeout_s, poll_s=2e-5)
        if st.termination != Termination.RUNNING:
            raise RTLoopEnded(f"the real-time process ended: {st.termination.name.lower()}")
        if st.cycle <= before:
            raise RTLoopEnded(f"no control cycle within {self.cycle_timeout_s} s")
        self.state = st
        new_trip = None
        if st.trip is not None and self._seen_trip is None:
            new_trip = self.core.supervisor.trip
        self._seen_trip = st.trip
        out = CycleOutput(st.tau_nm, st.T_base_tool, st.v_base_tool, st.wrench_tool, new_trip)
        self.last = out
        if self.recorders:
            snapshot = CycleSnapshot(st.t_s + self.time_offset_s, st.q, st.tau_measured_nm)
            for record in self.recorders:
                record(snapshot, out)
        return out

    def bias_ft(self, duration_s: float = 0.2) -> None:
        """Hold still while the loop averages fresh F/T samples for the bias (tool in free space).
        duration_s is what the loop's averaging takes (rt_loop.BIAS_FT_SAMPLES at 1 kHz)."""
        seq = self.handle.bias_ft()
        self.advance_until(lambda s: s.applied_bias_ft_seq >= seq, "F/T bias", self.core.controller.T_base_tool_d)

    def tool_changed(self, tool: str) -> None:
        """The tool was exchanged (in free space): the loop controls `tool` from now on, holding it where it
        is; then a new F/T bias (the new tool's load)."""
        seq = self.handle.set_tool(tool)
        refused = self.state.commands_refused
        st = self.advance_until(lambda s: s.applied_tool_seq >= seq, "tool change")
        if st.commands_refused > refused or st.tool != tool:
            raise ValueError(f"the real-time process refused the change to the {tool} (a trip is latched?)")
        self.core.model = self._model(tool)
        self.core.controller.T_base_tool_d = st.T_base_tool.copy()
        self.last = None
        self.bias_ft()

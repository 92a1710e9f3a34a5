"""The simulator's session factory for `rus daemon --sim` (`rus_service.session_factory.SessionFactory`).

Each session builds the simulated cell with the phantom of `[sim]` at a seeded random pose and drives it in
lock-step. With `[sim] transport = "wire"` (the default) the cell sits behind the FRI and Net F/T emulators
and the real-time control process runs the real FRI client and Net F/T driver against them
(`sim_backend.sessions.wire_session`); the factory keeps that wire until the next session or shutdown, so
that `estop.reset` still reaches the loop. With "inprocess" the control core (impedance, safety supervisor,
torque guard) runs in the daemon's process, without the wire. The cell simulates the fidelity profile of
`[sim] fidelity` (sim_backend/fidelity; resolved when the factory is made, so a bad profile stops the daemon
at start, naming the key), and every session's meta (report, MCAP event SESSION_RIG) carries it. Registered
as the entry point `rus.session_factories: sim`.
"""

from __future__ import annotations

from rus_service.config import Config
from rus_service.hardware_session import safety_limits_from
from rus_service.session_factory import KeepsLastRig, SessionRig
from rus_service.template_bundle import TemplateBundle
from rus_service.templates.library import load_named_template, template_names
from sim_backend.cell.breathing import Breathing
from sim_backend.cell.phantom import PRESET_NAMES
from sim_backend.eval.truth import session_metrics, truth_from_phantom
from sim_backend.fidelity.profile import load_profile
from sim_backend.phantom_template import build_template_bundle


class CellTruth:
    """The simulated cell's truth of one session (`rus_service.session_factory.SessionTruth`)."""

    def __init__(self, cell):
        self.cell = cell
        # its own copy of the cell's breath sequence (the same spec and seed: the same breaths), so that the
        # daemon's thread never draws breaths in the cell's
        b = cell.breathing
        self._breathing = None if b is None else Breathing(b.spec, cell.config.seed)

    def metrics(self, template: TemplateBundle, result) -> dict:
        return session_metrics(self.cell, template, result)

    def report_truth(self, template: TemplateBundle, result) -> dict:
        return truth_from_phantom(self.cell.phantom, template, result)

    def stream(self, t_s: float) -> list[tuple[str, dict]]:
        """`sim/breathing_truth` at robot time t_s (none for a still chest): the chest's true displacement
        from end-exhale and velocity (base frame) and phase (sim_backend.cell.breathing; coughs not included)."""
        if self._breathing is None:
            return []
        d, v, phase = self._breathing.state(max(0.0, t_s))
        R = self.cell.phantom.T_base_phantom[:3, :3]
        msg = {"t_s": t_s, "displacement_m": (R @ d).tolist(), "velocity_m_s": (R @ v).tolist(), "phase": phase}
        return [("breathing_truth", msg)]


class SimSessionFactory(KeepsLastRig):
    simulation = True

    def __init__(self, config: Config):
        self.config = config
        self.default_template_name = config.sim.phantom
        self.fidelity = load_profile(config.sim.fidelity)

    def start(self) -> None:
        """Nothing lives longer than a session in simulation."""

    def check_start(self, corners_source: str) -> None:
        """The simulated cell has its RGB-D camera and a commanding robot at every session start."""

    def open(self, seed: int, random_pose: bool, put_state) -> SessionRig:
        sim = self.config.sim
        meta = {"seed": seed, "phantom": sim.phantom, "random_pose": random_pose, "fidelity": self.fidelity.meta()}
        if sim.transport == "inprocess":
            from sim_backend.sessions.sim_session import build_sim_session

            cell, runner, devices = build_sim_session(
                sim.phantom,
                seed,
                random_pose,
                realtime=not sim.lockstep,
                limits=safety_limits_from(self.config),
                fidelity=self.fidelity,
            )
            return SessionRig(runner, devices, CellTruth(cell), meta)
        from sim_backend.sessions.wire_session import build_wire_session

        self.close_rig()
        wire = build_wire_session(
            sim.phantom,
            seed,
            random_pose,
            limits=safety_limits_from(self.config),
            fri_version=self.config.fri.version,
            busy_poll=sim.rt_busy_poll,
            fidelity=self.fidelity,
        )
        # the robot waits for the real-time process's answer every cycle: the state is put then
        wire.robot.fri.while_waiting = put_state
        self.rig = SessionRig(
            wire.runner, wire.devices, CellTruth(wire.cell), meta, puts_state_while_waiting=True, release=wire.close
        )
        return self.rig

    def depth_corners(self, seed: int, random_pose: bool):
        """The corners (4, 3; base, m) the session of `seed` would take from the RGB-D camera (its cell built
        for the image alone): what `placement.check` with corners_source "rgbd" checks."""
        from rus_service.procedure import rgbd_corners
        from sim_backend.sessions.sim_session import SimDevices, build_sim_cell

        cell = build_sim_cell(self.config.sim.phantom, seed, random_pose)
        try:
            return rgbd_corners(SimDevices(cell).depth_points_base())
        finally:
            cell.arm.close()

    def template(self, name: str) -> TemplateBundle:
        """Template `name` of the templates folder (`[template] dir`, as on the robot PC; `rus template export`
        writes the phantoms' there), else the phantom preset's template built in memory; either with the
        fidelity profile's annotation error (none at ideal)."""
        from sim_backend.fidelity.errors import annotate_template

        folder = self.config.template.dir
        if name in template_names(folder):
            return annotate_template(load_named_template(folder, name), self.fidelity, self.config.sim.seed)
        if name not in PRESET_NAMES:
            raise ValueError(
                f"unknown template {name!r}: no {name}.json in the templates folder {folder} "
                f"(template.dir) and not a phantom preset {list(PRESET_NAMES)}"
            )
        return annotate_template(build_template_bundle(name), self.fidelity, self.config.sim.seed)

    def status(self) -> dict:
        return {"fidelity": self.fidelity.name}

    def health(self) -> dict:
        """No device outlives a session in simulation."""
        return {}

    def supervise(self, session_running: bool, on_event) -> None:
        """Nothing long-lived to restart."""

    def close(self) -> None:
        self.close_rig()

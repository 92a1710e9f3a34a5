"""The cell a daemon runs its sessions on, chosen at the entry point: the robot PC's hardware, or a simulator.

The daemon knows nothing of either. `rus daemon --config FILE` builds a
`hardware_session.HardwareSessionFactory`; `rus daemon --sim` asks for the factory registered under the
entry-point group `rus.session_factories` by the name "sim" (the simulator's package registers it), so the
product never imports the simulator. A factory:

- `start()`: the devices that live as long as the daemon (the robot PC's real-time process);
- `check_start(corners_source)`: refuses, with InvalidState-worthy text (ValueError), a session this cell
  cannot start now (the robot not commanding, RGB-D corners without a camera);
- `open(seed, random_pose, put_state)`: one session's `SessionRig` (runner, devices, and in simulation
  the truth). `put_state` is the daemon's "put the queued state now"; a rig whose robot waits for the
  real-time process every cycle calls it then (`puts_state_while_waiting`);
- `template(name)`: a named template of this cell (the simulator's phantom presets; on the robot PC a
  bundle file), `default_template_name`, and `close()`;
- `health()`: the long-lived devices' health by name (`lifecycle.DeviceHealth`; `status` lists them and the
  systemd watchdog is fed only while they are healthy), and `supervise(session_running, on_event)`, called
  by the daemon every few hundred ms: restart what ended (the robot PC's real-time process once the robot
  closed its FRI session), reporting through `on_event(level, code, message)`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any, Protocol

from rus_service.template_bundle import TemplateBundle

FACTORY_GROUP = "rus.session_factories"


class SessionTruth(Protocol):
    """What a simulated cell knows and a real one never does: the session's errors and true geometry."""

    def metrics(self, template: TemplateBundle, result) -> dict: ...

    def report_truth(self, template: TemplateBundle, result) -> dict: ...

    def stream(self, t_s: float) -> list[tuple[str, dict]]:
        """(bus topic, message) of the cell's true state at robot time t_s, published by the daemon while a
        session runs, for evaluation only (the simulator's `sim/` topics, e.g. breathing_truth)."""
        ...


@dataclass
class SessionRig:
    """One session's runner (control.runner.Runner shape) and devices (the procedure's devices), and what the
    session holds open: `release` (the simulator's wire, the robot PC's grabber and camera), run by `close()`."""

    runner: Any
    devices: Any
    truth: SessionTruth | None = None
    meta: dict = field(default_factory=dict)  # report identity: seed, phantom, ...
    puts_state_while_waiting: bool = False
    release: Callable[[], object] | None = None  # None: the session holds nothing open

    def close(self) -> None:
        """Release what the session holds open, once (a second call does nothing)."""
        release, self.release = self.release, None
        if release is not None:
            release()


class KeepsLastRig:
    """A factory's last session rig, kept open until the next session or shutdown, so that the loop holds where
    the session left the robot (and `estop.reset` still reaches it)."""

    rig: SessionRig | None = None

    def close_rig(self) -> None:
        """Close the last session's rig (nothing if none), dropped first so that its cell, runner and devices
        are released before the next session is built."""
        rig, self.rig = self.rig, None
        if rig is not None:
            rig.close()


class SessionFactory(Protocol):
    simulation: bool
    default_template_name: str | None

    def start(self) -> None: ...

    def check_start(self, corners_source: str) -> None: ...

    def open(self, seed: int, random_pose: bool, put_state: Callable[[], None]) -> SessionRig: ...

    def template(self, name: str) -> TemplateBundle: ...

    def status(self) -> dict: ...

    def health(self) -> dict: ...

    def supervise(self, session_running: bool, on_event: Callable[[str, str, str], None]) -> None: ...

    def close(self) -> None: ...


def registered_factory(name: str, config) -> SessionFactory:
    """The session factory registered as `name` in the `rus.session_factories` entry points, built for `config`."""
    found = [ep for ep in entry_points(group=FACTORY_GROUP) if ep.name == name]
    if not found:
        raise RuntimeError(
            f"no session factory {name!r} is installed (entry points {FACTORY_GROUP!r}); "
            "the simulator comes with the 'sim' extra: pip install 'rus-service[sim]'"
        )
    try:
        factory_class = found[0].load()
    except ImportError as exc:
        raise RuntimeError(f"session factory {name!r} cannot be loaded: {exc} (install the 'sim' extra)") from None
    return factory_class(config)

"""`rus daemon`: the long-running service on the robot PC (or in simulation with `--sim`).

It owns one Zenoh session (embedded, peer mode: no router needed), declares the liveliness token,
answers the RPC of `docs/interfaces.md` (rpc.RpcServer), publishes the robot state, the scan state and
progress, clouds, paths, ultrasound frames and events, starts the MCAP recorder in its own process,
and runs each scan session (`procedure.ScanProcedure`) in a worker thread (its robot state and control
batches go through a `bus.DeferredPublisher`, put while a lock-step robot waits for the real-time
process, else at once). The e-stop key stops the robot from Zenoh's receive thread at once. systemd:
READY=1 once serving, WATCHDOG=1 from the application loop (the same loop that publishes the
heartbeat), STOPPING=1 on SIGTERM, after which a running session is aborted (safe retract) and the
logs are closed.

The cell is a `session_factory.SessionFactory` chosen at the entry point: on the robot PC
(`--config` without `--sim`) `hardware_session.HardwareSessionFactory` (the real-time process started
once, for the daemon's lifetime; per session the V4L2 grabber, corners from the operator or the RGB-D
camera of `[rgbd]`); with `--sim` the simulator's factory, registered as an entry point, which this
package never imports. Only a simulated cell has a truth, and only then does the report carry metrics.

Access (rus_service.auth, docs/interfaces.md): every RPC but `status` / `params.get` needs a caller whose
credentials the `[auth]` store proves; `estop.reset` and `tool.confirm` only from the station endpoint
(`[auth] station_listen`, a second Zenoh session linked to nothing else). Without a credential store the
daemon refuses to start unless `insecure` (--insecure), which accepts every caller unverified and
requires loopback-only endpoints. Each controlling or refused request is published on `audit` (the
recorder logs it). `session.start` takes the lease (rus_service.lease) for its caller; when the
holder's heartbeat lapses a running session is paused (held in place) and, `[auth] hold_timeout_s`
later, aborted (retract), unless the holder is back. No hold lasts without end: a session PAUSED for
`[control] pause_timeout_s`, whatever paused it, is aborted (retract) with the reason named (`_bound_hold`).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import ctypes
import json
import os
import signal
import socket
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np

from rus_service.auth import Authenticator, is_local_endpoint, load_credentials
from rus_service.bus import (
    BusConfig,
    DeferredPublisher,
    Heartbeat,
    TopicPublisher,
    UsImagePublisher,
    declare_alive,
    open_session,
    subscribe_estop,
)
from rus_service.config import CONTROL_RATE_HZ, Config
from rus_service.lease import Lease, LeaseRefused
from rus_service.lifecycle import DeviceHealth, ProcessSupervisor, SessionOutcome, SessionOutcomes, claim_run
from rus_service.perception.ultrasound import T_probe_image
from rus_service.procedure import ScanProcedure
from rus_service.rpc import (
    FORCE_LIMIT_MARGIN_N,
    TUNABLE_PARAMS,
    AuditQueue,
    Forbidden,
    InvalidParams,
    InvalidState,
    OperationProgress,
    RpcServer,
    current_caller,
)
from rus_service.scan_state import PAUSABLE, InvalidTransition, ScanState, ScanStateMachine, Transition
from rus_service.session_factory import SessionFactory
from rus_service.session_types import SessionFault, SessionOptions
from rus_service.template_bundle import TemplateBundle

TRUTH_EVERY_CYCLES = 40  # a simulated cell's truth stream (SessionTruth.stream) at 25 Hz of robot time
CONTROL_BATCH_CYCLES = 100  # the 1 kHz control data in 10 Hz batches
# what the session thread queued is put in 50 Hz bursts: every put wakes Zenoh's transmit thread and the
# subscribers' (the recorder's) on this host, so fewer, fuller wake-ups leave the session thread more CPU;
# a burst holds a message at most 19 ms of robot time, within the live view's 50 ms latency budget (issue 17)
PUT_EVERY_CYCLES = 20
HEARTBEAT_PERIOD_S = 0.2
PREVIOUS_WORKER_WAIT_S = 10.0  # session.start waits this long for the last session's report, then refuses
SUPERVISE_PERIOD_S = 0.2  # the recorder and the cell's devices are checked this often
RECORDER_FIRST_START_S = 20.0  # session.start waits this long for the daemon's first recorder to come up


def sd_notify(message: str) -> None:
    """systemd's notification protocol (no-op outside systemd)."""
    address = os.environ.get("NOTIFY_SOCKET")
    if not address:
        return
    if address.startswith("@"):
        address = "\0" + address[1:]
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        s.connect(address)
        s.sendall(message.encode())


class StartRefused(ValueError):
    """The daemon may not start: no credentials without --insecure, --insecure off loopback, or a station
    socket another daemon holds."""


def access_problem(config: Config, insecure: bool) -> str | None:
    """Why a daemon with `config` may not start (None: it may). Without a credential store only
    --insecure starts it, and then every Zenoh endpoint it listens on or connects to must be loopback."""
    if config.auth.credentials_file and not insecure:
        return None
    if not insecure:
        return (
            "no credentials configured: set [auth] credentials_file (rus auth add-user), or run with --insecure "
            "(no authentication, loopback endpoints only)"
        )
    endpoints = _zenoh_endpoints(config.bus)
    if not endpoints:
        return "--insecure needs explicit loopback listen endpoints (--listen tcp/127.0.0.1:PORT)"
    wide = [ep for ep in endpoints if not is_local_endpoint(ep)]
    if wide:
        return f"--insecure binds loopback only; refusing the non-loopback endpoint(s) {', '.join(wide)}"
    return None


def _zenoh_endpoints(bus: BusConfig) -> list[str]:
    """Every listen and connect endpoint the session of `bus` would use (its config file's included)."""
    import json

    cfg = bus.to_zenoh_config()
    out: list[str] = []
    for name in ("listen/endpoints", "connect/endpoints"):
        value = json.loads(cfg.get_json(name))
        for item in value.values() if isinstance(value, dict) else [value]:
            out += list(item) if isinstance(item, list) else []
    return out


def _clear_stale_socket(endpoint: str) -> None:
    """Remove the unix socket file of `endpoint` if a crashed daemon left it and nobody listens on it."""
    proto, _, path = endpoint.partition("/")
    if proto != "unixsock-stream" or not os.path.exists(path):
        return
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        try:
            s.connect(path)
        except ConnectionRefusedError:
            os.unlink(path)
            return
        except OSError:
            return
    raise StartRefused(f"auth.station_listen: {path} is in use (another daemon runs on this cell?)")


class Daemon:
    def __init__(self, config: Config, out_dir: Path, factory: SessionFactory, *, insecure: bool = False):
        problem = access_problem(config, insecure)
        if problem:
            raise StartRefused(problem)
        self.insecure = insecure
        self.authenticator = Authenticator(
            None if insecure else load_credentials(config.auth.credentials_file),
            max_clock_skew_s=config.auth.max_clock_skew_s,
        )
        self.lease = Lease(config.auth.lease_timeout_s)
        self._lease_lost_at: float | None = None
        self._pause_seen: Transition | None = None  # the PAUSED transition `_bound_hold` times, and since when
        self._paused_at = 0.0
        self.config = config
        # joints, tool pose, wrench and safety every n-th control cycle ([publish] state_rate_hz, checked to divide it)
        self._state_every_cycles = max(1, round(CONTROL_RATE_HZ / config.publish.state_rate_hz))
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.run_id = claim_run(self.out_dir)  # this start's session folders and logs: never an earlier one's
        self.outcomes = SessionOutcomes()  # the last sessions' outcomes and reports, for session.report
        self.factory = factory
        self.sim = factory.simulation
        self.robot = config.bus.robot
        self.sm = ScanStateMachine()
        self.sm.listeners.append(self._on_transition)
        self.params = {name: self._default_param(name) for name in TUNABLE_PARAMS}
        self.corners: np.ndarray | None = None
        self.template: TemplateBundle | None = None
        self.template_name = factory.default_template_name
        self.procedure: ScanProcedure | None = None
        self.worker: threading.Thread | None = None
        self.operation_id: str | None = None
        self.progress = {"stage": "IDLE", "fraction": 0.0, "message": ""}
        self.awaiting_tool: str | None = None
        self._tool_confirmed = threading.Event()
        self.tool = "indenter"
        self.report_dir: str | None = None
        self.session_count = 0
        self._stop = threading.Event()
        self._lock = threading.RLock()
        self._cycle = 0
        self._control_batch: dict[str, list] = {}
        self._truth = None  # the running session's SessionTruth (simulation only): its stream is published
        self.session = open_session(config.bus)
        pub = lambda topic: TopicPublisher(self.session, self.robot, topic)  # noqa: E731
        self.pubs = {
            t: pub(t)
            for t in (
                "joints",
                "tool_pose",
                "wrench",
                "safety",
                "control",
                "scan_state",
                "tactile_cloud",
                "template_registered",
                "path_planned",
                "path_mapped",
                "events",
                "audit",
                "respiration",
                "breathing_truth",
            )
        }
        self.state_publisher = DeferredPublisher()  # the session thread's 100 Hz state and control batches
        self._flush_at_submit = True  # False while a lock-step wire robot puts it (SessionRig.puts_state_while_waiting)
        self.us_pub = UsImagePublisher(self.session, self.robot, max_rate_hz=config.publish.image_rate_hz)
        self.progress_pub = TopicPublisher(self.session, self.robot, "scan_progress")
        self._progress: OperationProgress | None = None  # the running session's operation
        self.heartbeat = Heartbeat(self.session, self.robot)
        self.alive = declare_alive(self.session, self.robot)
        self.estop_sub = subscribe_estop(self.session, self.robot, self._on_estop)
        self.audit = AuditQueue(self.pubs["audit"])
        self.recorder: ProcessSupervisor | None = None
        self.bus_health = DeviceHealth(detail="serving")
        self._supervisor: threading.Thread | None = None
        # Reports are drawn in one long-lived thread: matplotlib caches its fonts (open files) per thread id,
        # so a report drawn in each session's own thread would leave that session's fonts behind.
        self._report_writer = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="report-writer")
        self._report_writer.submit(lambda: None)  # its thread starts now, not in the first session
        # The RPC servers last: they answer from the moment they exist, so everything a handler reads is set.
        self.station_session = self.station_rpc = None
        self.rpc = RpcServer(
            self.session, self.robot, self._handlers(), authenticator=self.authenticator, on_audit=self.audit.submit
        )
        if config.auth.station_listen:
            _clear_stale_socket(config.auth.station_listen)
            self.station_session = open_session(
                BusConfig(robot=self.robot, mode="peer", listen=(config.auth.station_listen,), multicast_scouting=False)
            )
            self.station_rpc = RpcServer(
                self.station_session,
                self.robot,
                self._handlers(),
                authenticator=self.authenticator,
                station=True,
                on_audit=self.audit.submit,
            )

    # --- life cycle ---------------------------------------------------------------------------------

    def start_recorder(self) -> None:
        if not self.config.recording.enabled:
            return
        from rus_service.recording.recorder import start_recorder_process
        from rus_service.recording.writer import RotationPolicy

        rec = self.config.recording
        endpoints = [e for e in self.config.bus.listen] or list(self.config.bus.connect)
        self.recorder = ProcessSupervisor(
            "recorder",
            "RECORDER",
            lambda: start_recorder_process(
                self.robot,
                endpoints,
                self.out_dir / "log",
                flush_period_s=rec.flush_period_s,
                rotation=RotationPolicy(max_bytes=int(rec.max_mb * 2**20), max_duration_s=rec.max_minutes * 60.0),
                prefix=f"session_{self.run_id}",
                user=rec.user or None,
                password=rec.password or None,
            ),
            alive=lambda r: r.alive,
            ended=lambda r: r.exit_reason(),
            stop=lambda r: r.stop(),
            on_event=self.event,
        )
        self.recorder.start()  # if it cannot start, the supervision retries; status and events say why

    def start_devices(self) -> None:
        """The cell's long-lived devices (the robot PC's real-time process; raises, naming the cause)."""
        self.factory.start()
        if not self.sim:
            self.event("info", "RT_STARTED", f"real-time process up, FRI client on {self.factory.fri_address}")

    def serve_forever(self) -> bool:
        """The application loop: heartbeat, and the systemd watchdog while the devices are healthy (or being
        restarted, `lifecycle.RESTART_GRACE_S`), until SIGTERM/SIGINT or `stop()`."""
        sd_notify("READY=1")
        if self.insecure:
            warning = (
                "INSECURE: no authentication, every caller has every role (--insecure); loopback endpoints "
                "only. Never run a cell like this."
            )
            print(f"rus daemon: WARNING: {warning}", file=sys.stderr, flush=True)
            self.event("warning", "INSECURE", warning)
        self.event(
            "info",
            "DAEMON_READY",
            f"serving robot {self.robot!r} ({'simulation' if self.sim else 'hardware'}), run {self.run_id}",
        )
        self._supervisor = threading.Thread(target=self._supervise, name="device-supervisor", daemon=True)
        self._supervisor.start()
        while not self._stop.wait(HEARTBEAT_PERIOD_S):
            try:
                self.heartbeat.beat(time.monotonic())
                self.bus_health.set(True, "serving")
            except Exception as exc:  # noqa: BLE001 - a bus that cannot put: unhealthy, never fatal here
                self.bus_health.set(False, f"heartbeat put failed: {exc}")
            self._check_lease()
            if self.watchdog_ok():
                sd_notify("WATCHDOG=1")
        return self.shutdown()

    def _check_lease(self, now: float | None = None) -> None:
        """Heartbeat loss of the lease holder while a session runs: pause (hold in place, the contact force
        kept) at once; the hold is bounded (`_bound_hold`): aborted (retract along the tool axis, then IDLE)
        after [auth] hold_timeout_s unless the holder's heartbeat comes back first (then the session stays
        paused for them to resume, within [control] pause_timeout_s like any pause)."""
        now = time.monotonic() if now is None else now
        if not self.sm.running or not self.lease.lapsed():
            self._lease_lost_at = None
        elif self._lease_lost_at is None:
            self._lease_lost_at = now
            holder, hold_s = self.lease.holder, self.config.auth.hold_timeout_s
            held = self.sm.state in PAUSABLE
            if held:
                self.sm.pause(f"heartbeat of {holder!r} lost: holding, retract in {hold_s} s")
            self.event(
                "error",
                "HEARTBEAT_LOST",
                f"lease holder {holder!r} stopped sending heartbeats "
                f"({self.lease.timeout_s} s): {'holding' if held else 'continuing'}"
                f" in {self.sm.state.value}, retract in {hold_s} s",
            )
        self._bound_hold(now)

    def _bound_hold(self, now: float) -> None:
        """Every hold ends: a running session is aborted (`session.abort`'s retract along the tool axis, then
        IDLE, the reason on `scan_state` and in the report) once [auth] hold_timeout_s have passed since its
        lease holder's heartbeat lapsed, or once it has been PAUSED for [control] pause_timeout_s, whatever
        paused it (the operator, the recorder down, a lapsed heartbeat that came back); the first bound due
        acts. `now`: monotonic s (the application loop's, every HEARTBEAT_PERIOD_S: a pause's start is
        seen at most that late)."""
        paused = self.sm.history[-1] if self.sm.state == ScanState.PAUSED and self.sm.history else None
        if paused is not self._pause_seen:  # a new pause (or none): its clock starts now
            self._pause_seen, self._paused_at = paused, now
        bounds = []
        if self._lease_lost_at is not None:
            holder, hold_s = self.lease.holder, self.config.auth.hold_timeout_s
            bounds.append(
                (
                    self._lease_lost_at + hold_s,
                    f"heartbeat of {holder!r} lost for {hold_s} s: retract",
                    "HEARTBEAT_RETRACT",
                    f"no heartbeat from {holder!r} for {hold_s} s after the hold: retracting",
                )
            )
        if paused is not None:
            pause_s = self.config.control.pause_timeout_s
            bounds.append(
                (
                    self._paused_at + pause_s,
                    f"hold timeout: paused for {pause_s} s ({paused.reason}): retract",
                    "HOLD_TIMEOUT",
                    f"the session held for {pause_s} s (control.pause_timeout_s) without a "
                    f"resume: retracting (paused: {paused.reason})",
                )
            )
        due = [b for b in bounds if now >= b[0]]
        if not due or self.sm.state == ScanState.ABORTING or self.procedure is None:
            return
        _, reason, code, message = min(due)
        try:
            self.procedure.request_abort(reason)
        except InvalidTransition:  # it ended meanwhile: nothing to retract
            return
        self._tool_confirmed.set()
        self.event("error", code, message)

    # --- supervision --------------------------------------------------------------------------------

    def devices_health(self) -> dict[str, DeviceHealth]:
        """Each supervised device's health: the bus, the recorder (if enabled), the cell's (the robot PC's
        real-time process)."""
        devices = {"bus": self.bus_health}
        if self.recorder is not None:
            devices["recorder"] = self.recorder.health
        elif self.config.recording.enabled:  # the RPC servers answer before the recorder has started
            devices["recorder"] = DeviceHealth(healthy=False, detail="not started yet")
        devices.update(self.factory.health())
        return devices

    def watchdog_ok(self) -> bool:
        now = time.monotonic()
        return all(h.feeds_watchdog(now) for h in self.devices_health().values())

    def _recording_down(self) -> str | None:
        """Why the session cannot be recorded now (None: it can, or recording is off)."""
        if self.recorder is None or self.recorder.health.healthy:
            return None
        return self.recorder.health.detail

    def _supervise(self) -> None:
        """Restart what died (the recorder; the cell's devices, `factory.supervise`), and hold a running
        session while it cannot be recorded: paused at once in a pausable stage, else as soon as it reaches one."""
        while not self._stop.wait(SUPERVISE_PERIOD_S):
            try:
                if self.recorder is not None:
                    self.recorder.notice()
                    self._hold_unrecorded()  # before the restart, which takes seconds
                    self.recorder.check()
                self.factory.supervise(self.sm.running, self.event)
            except Exception as exc:  # noqa: BLE001 - the supervisor must outlive what it supervises
                self.event("error", "SUPERVISOR_ERROR", repr(exc))

    def _hold_unrecorded(self) -> None:
        """Pause a session in a pausable stage while the recorder is down."""
        down = self._recording_down()
        if down is None or self.sm.state not in PAUSABLE:
            return
        try:
            self.sm.pause(f"recorder down: {down}")
        except InvalidTransition:  # it left the stage meanwhile: the next check pauses it
            return
        self.event(
            "warning",
            "SESSION_PAUSED",
            f"paused while it cannot be recorded ({down}); session.resume once the recorder is back",
        )

    def stop(self) -> None:
        self._stop.set()

    def shutdown(self) -> bool:
        """Abort a running session (safe retract), stop the devices and the recorder, close the bus.
        False if the recorder had to be killed (its last file then needs `rus log recover`)."""
        sd_notify("STOPPING=1")
        if self.procedure is not None and self.sm.running and self.sm.state != ScanState.ABORTING:
            try:
                self.procedure.request_abort()
            except Exception:  # noqa: BLE001 - already ending
                pass
        self._tool_confirmed.set()
        if self.worker is not None:
            self.worker.join(timeout=60.0)
        self.state_publisher.flush()
        self.factory.close()
        self._report_writer.shutdown(wait=True)
        self.event("info", "DAEMON_STOPPED", "shut down")
        clean = True
        if self._supervisor is not None:
            self._supervisor.join(timeout=5.0)
        try:
            if self.recorder is not None:
                time.sleep(0.6)  # let the last messages reach the recorder before it closes
                self.recorder.stop()
        except RuntimeError as exc:  # killed by stop(): the file stays recoverable (rus log recover)
            print(f"rus daemon: {exc}", file=sys.stderr)
            clean = False
        finally:  # an open bus session would keep the process from exiting
            self.close_bus()
        return clean

    def close_bus(self) -> None:
        """Undeclare the RPC servers, publish the last audit messages and close the bus sessions."""
        self.rpc.close()
        if self.station_rpc is not None:
            self.station_rpc.close()
            self.station_session.close()
        self.audit.close()
        self.session.close()

    # --- publishing ---------------------------------------------------------------------------------

    def event(self, level: str, code: str, message: str) -> None:
        self.pubs["events"].publish({"t_s": time.monotonic(), "level": level, "code": code, "message": message})

    def _on_transition(self, tr: Transition) -> None:
        self.pubs["scan_state"].publish(
            {"t_s": time.monotonic(), "state": tr.state.value, "previous": tr.previous.value, "reason": tr.reason}
        )

    def _on_progress(self, stage: str, fraction: float, message: str) -> None:
        self.progress = {"stage": stage, "fraction": float(fraction), "message": message}
        if self._progress is not None:
            self._progress.update(stage, float(fraction), time.monotonic(), message=message)

    def _on_data(self, topic: str, payload: dict) -> None:
        t_s = time.monotonic()
        if topic == "us_image":
            s = self.config.grabber.pixel_spacing_mm * 1e-3
            T_base_probe = np.asarray(payload["T_base_image"], dtype=float)
            T_base_image = T_base_probe @ T_probe_image(payload["image"].shape[1], s)
            self.us_pub.publish(
                payload["image"],
                t_s=float(payload["t_s"]),
                seq=int(payload["seq"]),
                pixel_spacing_m=[s, s],
                T_base_image=T_base_image.tolist(),
            )
            return
        if topic == "path_mapped":
            w = np.asarray(payload["waypoints_m"])
            msg = {
                "t_s": t_s,
                "waypoints_m": w.tolist(),
                "normals": [(-np.asarray(payload["normal_base"])).tolist()] * len(w),
            }
        elif topic == "path_planned":
            msg = {
                "t_s": t_s,
                "waypoints_m": [p for line in payload["lines_base_m"] for p in line],
                "frame": "base",
                "corners_base_m": payload["corners_base_m"],
            }
        else:
            msg = {
                "t_s": t_s,
                **{k: np.asarray(v).tolist() if isinstance(v, np.ndarray) else v for k, v in payload.items()},
            }
            if topic == "tactile_cloud":
                msg["labels"] = ["rib" if i >= 0 else "gap" for i in payload["labels"]]
        self.pubs[topic].publish(msg)

    def _record_cycle(self, snap, out) -> None:
        """Runner recorder: robot state at 100 Hz and the 1 kHz control data in batches."""
        self._cycle += 1
        b = self._control_batch
        b.setdefault("t_batch_s", []).append(snap.t_s)
        b.setdefault("q_rad", []).append(np.asarray(snap.q).tolist())
        b.setdefault("wrench_tool", []).append(out.wrench_tool.tolist())
        b.setdefault("tau_commanded_nm", []).append(out.tau_nm.tolist())
        batch = []
        if self._cycle % CONTROL_BATCH_CYCLES == 0:
            batch.append((self.pubs["control"], {"t_s": snap.t_s, **b}))
            self._control_batch = {}
        if self._cycle % self._state_every_cycles == 0:
            batch += self._state_messages(snap, out)
        if self._truth is not None and self._cycle % TRUTH_EVERY_CYCLES == 0:  # simulation only
            batch += [(self.pubs[topic], msg) for topic, msg in self._truth.stream(snap.t_s)]
        if batch:
            self.state_publisher.submit(batch)
        if self._flush_at_submit:
            self._put_if_due()

    def _put_if_due(self) -> None:
        """Put the queued state every PUT_EVERY_CYCLES robot cycles."""
        if self._cycle % PUT_EVERY_CYCLES == 0:
            self.state_publisher.flush()

    def _state_messages(self, snap, out) -> list:
        """(publisher, message) of joints, tool_pose, wrench and safety for one cycle."""
        t = snap.t_s
        sup = self.procedure.runner.core.supervisor if self.procedure else None
        trip = sup.trip if sup else None
        pubs = self.pubs
        return [
            (
                pubs["joints"],
                {
                    "t_s": t,
                    "q_rad": np.asarray(snap.q).tolist(),
                    "tau_measured_nm": np.asarray(snap.tau_measured).tolist(),
                    "tau_commanded_nm": out.tau_nm.tolist(),
                },
            ),
            (
                pubs["tool_pose"],
                {
                    "t_s": t,
                    "T_base_tool": out.T_base_tool.tolist(),
                    "frame": "base",
                    "child_frame": "tool",
                    "tool": self.tool,
                },
            ),
            (pubs["wrench"], {"t_s": t, "wrench_tool": out.wrench_tool.tolist()}),
            (
                pubs["safety"],
                {
                    "t_s": t,
                    "tripped": trip is not None,
                    "reason": trip.reason.value if trip else None,
                    "detail": trip.detail if trip else "",
                    "limits": {"max_force_n": sup.limits.max_force_n} if sup else {},
                },
            ),
        ]

    # --- e-stop -------------------------------------------------------------------------------------

    def _on_estop(self, msg: dict) -> None:
        proc = self.procedure
        if proc is not None:
            proc.runner.core.request_estop()
        self._tool_confirmed.set()  # a session waiting for a tool change stops too
        self.event("error", "ESTOP", f"e-stop from {msg.get('source', '?')}: {msg.get('reason', '')}")

    # --- RPC ----------------------------------------------------------------------------------------

    def _handlers(self) -> dict:
        leased = self._leased
        return {
            "status": lambda p: self.status(),
            "session.start": leased("session.start", self._session_start),
            "session.pause": leased("session.pause", lambda p: self._transition(self.sm.pause)),
            "session.resume": leased("session.resume", self._session_resume),
            "session.abort": leased("session.abort", self._session_abort),
            "corners.set": leased("corners.set", self._corners_set),
            "template.load": leased("template.load", self._template_load),
            "params.get": lambda p: {
                "params": {
                    n: {
                        "value": self.params[n],
                        "unit": TUNABLE_PARAMS[n][0],
                        "min": TUNABLE_PARAMS[n][1],
                        "max": TUNABLE_PARAMS[n][2],
                    }
                    for n in p.get("names", list(TUNABLE_PARAMS))
                }
            },
            "params.set": leased("params.set", self._params_set),
            "estop.reset": self._estop_reset,
            "tool.confirm": self._tool_confirm,
            "placement.check": self._placement_check,
            "session.heartbeat": self._session_heartbeat,
            "session.release": self._session_release,
            "session.report": self._session_report,
        }

    def _leased(self, method: str, handler):
        """`handler` refused (FORBIDDEN, naming the holder) while another operator holds a fresh lease."""

        def checked(params: dict) -> dict:
            caller = current_caller()
            if caller is not None:
                try:
                    self.lease.check(caller, method)
                except LeaseRefused as exc:
                    raise Forbidden(str(exc)) from None
            return handler(params)

        return checked

    def _session_heartbeat(self, params: dict) -> dict:
        caller = current_caller()
        if caller is None:
            raise InvalidState("session.heartbeat needs an identified caller")
        try:
            timeout_s = self.lease.beat(caller)
        except LeaseRefused as exc:
            raise Forbidden(str(exc)) from None
        return {"holder": caller.user, "timeout_s": timeout_s}

    def _session_release(self, params: dict) -> dict:
        if self.sm.running:
            raise InvalidState(
                f"a running session ({self.sm.state.value}) needs its controlling operator: keep the "
                "heartbeat, or session.abort it first"
            )
        try:
            previous = self.lease.release(current_caller())
        except LeaseRefused as exc:
            raise Forbidden(str(exc)) from None
        return {"released": previous}

    def status(self) -> dict:
        proc = self.procedure
        trip = proc.runner.core.supervisor.trip if proc else None
        devices = self.devices_health()
        return {
            "state": self.sm.state.value,
            "paused_from": self.sm.paused_from.value if self.sm.paused_from else None,
            "fault_reason": self.sm.fault_reason,
            "tool": self.tool,
            "awaiting_tool": self.awaiting_tool,
            "operation_id": self.operation_id,
            "progress": self.progress,
            "operation_ended": self.operation_id is not None and self.outcomes.get(self.operation_id) is not None,
            "safety": {"tripped": trip is not None, "reason": trip.reason.value if trip else None},
            "report_dir": self.report_dir,
            "sessions": self.session_count,
            "template": self.template_name,
            "simulation": self.sim,
            "run": self.run_id,
            "healthy": all(h.healthy for h in devices.values()),
            "devices": {name: h.as_status() for name, h in devices.items()},
            "lease": self.lease.describe(),
            "insecure": self.insecure,
            "station_endpoint": self.station_rpc is not None,
        }

    def _transition(self, fn) -> dict:
        from rus_service.scan_state import InvalidTransition

        try:
            fn()
        except InvalidTransition as exc:
            raise InvalidState(str(exc)) from None
        return {"state": self.sm.state.value}

    def _require_idle(self, what: str) -> None:
        if self.sm.running:
            raise InvalidState(f"{what} is not allowed while a session runs (state {self.sm.state.value})")

    def _session_start(self, params: dict) -> dict:
        from rus_service.scan_state import InvalidTransition

        with self._lock:
            self._require_idle("session.start")
            self._wait_for_previous_worker()
            down = self._recording_down()
            deadline = time.monotonic() + RECORDER_FIRST_START_S
            while down is not None and not self.recorder.ever_started and time.monotonic() < deadline:
                time.sleep(SUPERVISE_PERIOD_S)  # the daemon's first recorder is still coming up
                down = self._recording_down()
            if down is not None:
                raise InvalidState(f"session.start: the session could not be recorded ({down})")
            try:
                self.sm.check_start()
            except InvalidTransition as exc:
                raise InvalidState(str(exc)) from None
            try:
                self.factory.check_start(params["corners_source"])
            except ValueError as exc:
                raise InvalidState(str(exc)) from None
            if self.template is None and self.template_name is None:
                raise InvalidState("no template is loaded: template.load a template of the templates folder first")
            corners = None
            if params["corners_source"] == "operator":
                corners = np.asarray(params["corners_m"], dtype=float) if "corners_m" in params else self.corners
                if corners is None:
                    raise InvalidState(
                        "corners_source 'operator' needs corners: call corners.set first or pass corners_m"
                    )
            seed = int(params.get("seed", self.config.sim.seed + self.session_count))
            random_pose = bool(params.get("phantom_pose_random", self.config.sim.random_pose))
            operation_id = uuid.uuid4().hex[:12]
            self.operation_id = operation_id
            self.report_dir = None
            self._progress = progress = OperationProgress(self.progress_pub, operation_id)
            self.session_count += 1
            session_dir = self.out_dir / f"session_{self.run_id}_{self.session_count:03d}"
            self.worker = threading.Thread(
                target=self._session_worker,
                name="scan-session",
                daemon=True,
                args=(operation_id, progress, session_dir, corners, int(params.get("lines", 8)), seed, random_pose),
            )
            caller = current_caller()
            if caller is not None:
                self.lease.acquire(caller)  # checked by _leased just before, under the RPC lock
            self.worker.start()
            return {
                "accepted": True,
                "operation_id": self.operation_id,
                "lease": {"holder": self.lease.holder, "timeout_s": self.lease.timeout_s},
            }

    def _wait_for_previous_worker(self) -> None:
        """The last session's worker may still write its report after the state machine ended; a new session
        starts only once it is done (InvalidState after PREVIOUS_WORKER_WAIT_S)."""
        worker = self.worker
        if worker is not None and worker is not threading.current_thread():
            worker.join(PREVIOUS_WORKER_WAIT_S)
            if worker.is_alive():
                raise InvalidState(
                    f"the previous session is still writing its report after {PREVIOUS_WORKER_WAIT_S:.0f} s: try again"
                )

    def _session_resume(self, params: dict) -> dict:
        down = self._recording_down()
        if down is not None and self.sm.state == ScanState.PAUSED:
            raise InvalidState(f"session.resume: the session could not be recorded ({down})")
        return self._transition(self.sm.resume)

    def _session_report(self, params: dict) -> dict:
        """The outcome and report of a finished session by operation id (default: the newest finished one)."""
        kept = self.outcomes.ids()
        op = params.get("operation_id", kept[-1] if kept else None)
        outcome = self.outcomes.get(op) if op is not None else None
        if outcome is None:
            if op is not None and op == self.operation_id:
                raise InvalidState(f"session {op} has not ended yet (state {self.sm.state.value})")
            raise InvalidState(
                f"no outcome of session {op} is kept (the last {self.outcomes.keep} are: "
                f"{', '.join(self.outcomes.ids()) or 'none yet'})"
            )
        return outcome.as_result()

    def _session_abort(self, params: dict) -> dict:
        from rus_service.scan_state import InvalidTransition

        proc = self.procedure
        if proc is None or not self.sm.running or self.sm.state == ScanState.ABORTING:
            raise InvalidState(f"nothing to abort in {self.sm.state.value}")
        try:
            proc.request_abort(params.get("reason") or "operator abort")  # the transition's reason
        except InvalidTransition as exc:
            raise InvalidState(str(exc)) from None
        self._tool_confirmed.set()
        return {"state": self.sm.state.value}

    def _corners_set(self, params: dict) -> dict:
        self._require_idle("corners.set")
        self.corners = np.asarray(params["corners_m"], dtype=float)
        return {"corners_m": self.corners.tolist()}

    def _template_load(self, params: dict) -> dict:
        """Load a named template of the cell (the templates folder, `[template] dir`; in simulation also a
        phantom preset); a bad file is refused naming the field, and the loaded template stays."""
        self._require_idle("template.load")
        name = params["name"]
        try:
            template = self.factory.template(name)
        except (ValueError, OSError) as exc:
            raise InvalidState(str(exc)) from None
        self.template, self.template_name = template, name
        return {"template": name, "bone_points": len(self.template.bone_2d_m)}

    def _params_set(self, params: dict) -> dict:
        """Set one tunable for the next session (refused while one runs: a change of a set-point or of the
        force trip mid-contact is never applied). Cross-checked: every force set-point stays
        FORCE_LIMIT_MARGIN_N below the contact-force trip, which stays within `[control] max_force_n`."""
        self._require_idle("params.set")
        name, value = params["name"], float(params["value"])
        new = {**self.params, name: value}
        ceiling = self.config.control.max_force_n
        if new["contact_force_limit_n"] > ceiling:
            raise InvalidParams(
                "value",
                f"contact_force_limit_n: {new['contact_force_limit_n']} N is above the "
                f"cell's configured control.max_force_n, {ceiling} N",
            )
        for setpoint in ("tactile_force_n", "probe_force_n"):
            if new[setpoint] + FORCE_LIMIT_MARGIN_N > new["contact_force_limit_n"]:
                raise InvalidParams(
                    "value",
                    f"{name}: {setpoint} {new[setpoint]} N + {FORCE_LIMIT_MARGIN_N} N margin "
                    f"is above contact_force_limit_n {new['contact_force_limit_n']} N",
                )
        previous, self.params[name] = self.params[name], value
        return {"name": name, "value": value, "previous": previous}

    def _estop_reset(self, params: dict) -> dict:
        proc = self.procedure
        if self.sm.state != ScanState.FAULT:
            raise InvalidState(f"nothing to reset in {self.sm.state.value}")
        if proc is not None:
            try:
                proc.runner.core.reset(proc.runner.t_s)
            except ValueError as exc:
                raise InvalidState(str(exc)) from None
        self.sm.reset("operator reset")
        return {"state": self.sm.state.value}

    def _tool_confirm(self, params: dict) -> dict:
        if self.awaiting_tool is None:
            raise InvalidState("no tool change is pending")
        if params["tool"] != self.awaiting_tool:
            raise InvalidState(f"the session waits for the {self.awaiting_tool!r}, not {params['tool']!r}")
        self._tool_confirmed.set()
        return {"tool": params["tool"]}

    def _placement_check(self, params: dict) -> dict:
        """placement.check (read-only): the motion-plan check of a session on these corners from the robot's
        joint angles (the last session's, or the ready pose), and, if it fails, moves of the phantom that fix
        it (session_plan.placement_advice). Refused while a session runs (PLAN_TACTILE makes the check then):
        the check takes seconds and holds the RPC lock."""
        from rus_service.control.robot_model import Q_READY_RAD, RobotModel
        from rus_service.hardware_session import safety_limits_from
        from rus_service.planning.scan_template import load_scan_template
        from rus_service.session_plan import check_placement, placement_advice

        self._require_idle("placement.check")
        if params.get("corners_source", "operator") == "rgbd":
            depth_corners = getattr(self.factory, "depth_corners", None)
            if depth_corners is None:
                raise InvalidState(
                    "placement.check with rgbd corners needs a cell that can take a depth image "
                    "outside a session (the simulator): pass corners_m or corners.set first"
                )
            seed = int(params.get("seed", self.config.sim.seed + self.session_count))
            corners = depth_corners(seed, bool(params.get("phantom_pose_random", self.config.sim.random_pose)))
        else:
            corners = np.asarray(params["corners_m"], dtype=float) if "corners_m" in params else self.corners
        if corners is None:
            raise InvalidState("no corners: pass corners_m, call corners.set first, or use corners_source 'rgbd'")
        template = self.template
        if template is None and self.template_name is not None:
            template = self.template = self.factory.template(self.template_name)
        if template is None:
            raise InvalidState("no template is loaded: template.load a template bundle first")
        q = self.procedure.runner.runner.q() if self.procedure is not None else Q_READY_RAD
        args = (
            RobotModel("indenter"),
            safety_limits_from(self.config),
            corners,
            load_scan_template(),
            template,
            q,
            self.params["sweep_speed_m_s"],
            self.config.scan.fan_l_adj_mm * 1e-3,
            int(params.get("lines", 8)),
        )
        result = check_placement(*args)
        advice = placement_advice(*args) if not result["feasible"] and params.get("advice", True) else []
        return {
            **result,
            "corners_m": np.asarray(corners).tolist(),
            "q_start_rad": np.asarray(q).tolist(),
            "advice": advice,
        }

    # --- the session --------------------------------------------------------------------------------

    def _default_param(self, name: str) -> float:
        scan = self.config.scan
        defaults = SessionOptions()
        return {
            "tactile_force_n": scan.force_n,
            "probe_force_n": scan.force_n,
            "sweep_speed_m_s": scan.speed_mm_s * 1e-3,
            "us_scan_speed_m_s": defaults.us_speed_m_s,
            "lift_height_m": defaults.lift_m,
            "contact_force_limit_n": self.config.control.max_force_n,
        }[name]

    def _confirm_tool(self, tool: str) -> bool:
        self.awaiting_tool = tool
        self._tool_confirmed.clear()
        self.event("warning", "TOOL_CHANGE_REQUIRED", f"mount the {tool} and confirm with tool.confirm")
        self._tool_confirmed.wait()
        self.awaiting_tool = None
        if self.procedure.runner.core.supervisor.estop_requested:
            raise SessionFault("estop: operator e-stop during the tool change")
        confirmed = not self.procedure.abort_event.is_set() and not self._stop.is_set()
        if confirmed:
            self.tool = tool
        return confirmed

    def _session_worker(self, *args) -> None:
        """The worker thread: one session, then the memory it freed goes back to the OS. The trim comes after
        `_run_session` has returned, when its frame (the result, the report, the truth, the rig) is gone: trimmed
        inside it, a completed session's frames and images stayed resident until the next session's end."""
        self._run_session(*args)
        release_freed_memory()

    def _run_session(
        self,
        operation_id: str,
        progress: OperationProgress,
        session_dir: Path,
        corners,
        lines: int,
        seed: int,
        random_pose: bool,
    ) -> None:
        """One session in the worker thread; its outcome is kept under `operation_id` (session.report) before
        the end is announced, whatever happens."""
        report = None
        first_transition = self.sm.transitions  # this session's transitions come after it
        try:
            if self.template is None:
                self.template = self.factory.template(self.template_name)
            self.procedure = None  # the last session's runner goes now (the factory closes its devices)
            rig = self.factory.open(seed, random_pose, put_state=self._put_if_due)
            self.event("info", "SESSION_RIG", json.dumps(rig.meta, default=str))  # e.g. the simulator's fidelity
            self._flush_at_submit = not rig.puts_state_while_waiting
            self._truth = rig.truth
            runner = rig.runner
            self.tool = "indenter"
            runner.recorders.append(self._record_cycle)
            # the safety trip of this session, in the control core (the real-time loop: through its command record)
            runner.core.set_max_force(self.params["contact_force_limit_n"])
            p = self.params
            options = SessionOptions(
                corners_base=corners,
                force_n=p["tactile_force_n"],
                speed_m_s=p["sweep_speed_m_s"],
                probe_force_n=p["probe_force_n"],
                us_speed_m_s=p["us_scan_speed_m_s"],
                lift_m=p["lift_height_m"],
                lines=lines,
                confirm_tool_change=self._confirm_tool,
                on_progress=self._on_progress,
                on_data=self._on_data,
                respiration_compensation=self.config.scan.respiration_compensation,
                respiration_patch_m=self.config.scan.respiration_patch_mm * 1e-3,
            )
            from rus_service.perception.shipped import load_shipped_classifier

            self.procedure = ScanProcedure(
                runner, rig.devices, self.template, self.sm, options, classifier=load_shipped_classifier()
            )
            result = self.procedure.run()
            self._truth = None  # the truth stream ends with the session (the rig's cell is not kept by it)
            self.state_publisher.flush()
            from rus_service.report import write_session_report

            # metrics against the truth exist in simulation only
            metrics = rig.truth.metrics(self.template, result) if rig.truth is not None else None
            truth = rig.truth.report_truth(self.template, result) if rig.truth is not None else None

            final = "ABORTED" if self.sm.history[-1].previous == ScanState.ABORTING else self.sm.state.value
            meta = {
                "robot": self.robot,
                "operation_id": operation_id,
                "run": self.run_id,
                "final_state": final,
                "reason": self.sm.history[-1].reason,
                "error": result.error,
                "params": {
                    "lines": lines,
                    **{n: {"value": v, "unit": TUNABLE_PARAMS[n][0]} for n, v in self.params.items()},
                },
            }
            meta.update(rig.meta)
            # every transition of this session with its reason (a hold's, an abort's: not only the last one)
            meta["transitions"] = [
                {"previous": t.previous.value, "state": t.state.value, "reason": t.reason}
                for t in self.sm.since(first_transition)
            ]
            report = self._report_writer.submit(
                write_session_report, session_dir, result, self.template, metrics=metrics, meta=meta, truth=truth
            ).result()
            self.report_dir = str(session_dir)
            ok = self.sm.state == ScanState.DONE
            self._keep_outcome(operation_id, final, str(session_dir))
            progress.finish(self.sm.state.value, ok, time.monotonic(), message=self.sm.fault_reason or "")
            self.event("info" if ok else "error", "SESSION_END", f"session ended in {self.sm.state.value}")
        except Exception as exc:  # noqa: BLE001 - a session error must end in FAULT, not kill the daemon
            ended = self.sm.transitions > first_transition and not self.sm.running
            if not ended:  # still running, or it failed before it started (the last session's state)
                # a SessionFault names its cause (a device the factory could not open); anything else is ours
                self.sm.fault(str(exc) if isinstance(exc, SessionFault) else f"internal error: {exc}")
            self.event("error", "SESSION_ERROR", repr(exc))
            if self.outcomes.get(operation_id) is None:
                self._keep_outcome(
                    operation_id,
                    self.sm.state.value,
                    str(session_dir) if report is not None else None,
                    reason=repr(exc),
                )
            progress.finish(self.sm.state.value, False, time.monotonic(), message=repr(exc))
        finally:  # the session's data (frames, sweeps, clouds) is in its report now; the runner stays for a reset
            if self.procedure is not None:
                self.procedure.result = None
            released = self.lease.release()  # the session's end ends its lease
            if released is not None:
                self.event("info", "LEASE_RELEASED", f"session ended: lease of {released!r} released")

    def _keep_outcome(
        self, operation_id: str, final_state: str, report_dir: str | None, reason: str | None = None
    ) -> None:
        self.outcomes.add(
            SessionOutcome(
                operation_id,
                self.sm.state.value,
                final_state,
                reason or self.sm.fault_reason or self.sm.history[-1].reason,
                report_dir,
            )
        )


def release_freed_memory() -> None:
    """Release what a session's end leaves behind: matplotlib's font cache (every font file a report was drawn
    with stays open in it, per drawing thread: a finished report's descriptors), the garbage, then the heap a
    session freed (glibc keeps freed arenas mapped; elsewhere a no-op)."""
    import gc

    font_manager = sys.modules.get("matplotlib.font_manager")
    if font_manager is not None:  # matplotlib clears it the same way in a forked child
        font_manager._get_font.cache_clear()
    gc.collect()
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)


def run_daemon(config: Config, out_dir: Path, factory: SessionFactory, insecure: bool = False) -> int:
    try:
        daemon = Daemon(config, out_dir, factory, insecure=insecure)
    except StartRefused as exc:
        print(f"rus daemon: refusing to start: {exc}", file=sys.stderr)
        return 2
    try:
        daemon.start_devices()
    except (RuntimeError, ValueError) as exc:
        print(f"rus daemon: cannot start the devices: {exc}", file=sys.stderr)
        daemon.shutdown()
        return 1
    daemon.start_recorder()
    signal.signal(signal.SIGTERM, lambda *_: daemon.stop())
    signal.signal(signal.SIGINT, lambda *_: daemon.stop())
    return 0 if daemon.serve_forever() else 1

"""The daemon's configuration: one TOML file, validated strictly.

Every section is a frozen dataclass with documented units; a key that no section knows, a value of the
wrong type or out of range is a `ConfigError` that names the key (`control.max_force_n: ...`).
Unspecified keys take the defaults below, which are the seed paper's values where it has one.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rus_service.bus import BusConfig
from rus_service.control.iiwa7_urdf import DH_D_M, FT_SENSOR_HEIGHT_M, TOOL_LENGTH_M
from rus_service.geometry.transforms import rigid_transform_problem
from rus_service.hal.kinect import DEPTH_MODES
from rus_service.rpc import FORCE_LIMIT_MARGIN_N
from rus_service.seed_paper import SWEEP_FORCE_N, SWEEP_SPEED_M_S

# Where the tool tip can be: KUKA's LBR iiwa 7 R800 data sheet gives a reach of 800 mm, from axis A2 (the
# shoulder, DH d1 = 0.34 m above the base mounting face) to the wrist point (A2-A4-A6: DH d3 + d5 = 0.80 m);
# past the wrist come the flange (d7 = 0.126 m), the ATI Gamma and the longest tool (rus_service.control.
# iiwa7_urdf). A workspace box corner farther than that from A2 is a box the robot cannot fill: a typo
# (+-5 m), not a limit. The controller's own workspace monitoring stays the independent layer.
SHOULDER_BASE_M = (0.0, 0.0, DH_D_M[0])
TOOL_TIP_REACH_M = DH_D_M[2] + DH_D_M[4] + DH_D_M[6] + FT_SENSOR_HEIGHT_M + max(TOOL_LENGTH_M.values())
WATCHDOG_RANGE_S = (0.001, 1.0)  # every watchdog timeout: at least one 1 kHz cycle, at most 1 s
CONTROL_RATE_HZ = 1000.0  # the control loop's rate, one cycle per FRI message (1 ms)
PAUSE_TIMEOUT_RANGE_S = (1.0, 300.0)  # [control] pause_timeout_s: the longest a paused session may hold


class ConfigError(ValueError):
    pass


@dataclass(frozen=True)
class PublishSection:
    # joints, tool pose, wrench, safety, in robot time: every (CONTROL_RATE_HZ / state_rate_hz)-th control cycle,
    # so the rate must divide the control rate (1000 / n Hz)
    state_rate_hz: float = 100.0
    # ultrasound frames on the bus, at most (the recorder keeps what it gets): the procedure takes its frames at
    # 10 Hz of robot time, so the cap stands above that, or it would drop the frames its timing jitter brings closer
    image_rate_hz: float = 20.0


@dataclass(frozen=True)
class FriSection:
    version: str = "2.7"  # 1.11, 1.14, 1.15, 1.16, 2.5, 2.7
    bind_host: str = "0.0.0.0"  # the robot PC's interface on the KONI network (bind it, not 0.0.0.0)
    port: int = 30200
    # the KUKA controller's KONI address: the client takes datagrams only from it (required on the robot PC);
    # controller_port 0: any source port of that host
    controller_host: str = ""
    controller_port: int = 0
    receive_timeout_s: float = 0.1
    busy_poll: bool = False  # spin on the socket (isolated core only: deploy/realtime-host.md)
    realtime_priority: int = 80  # SCHED_FIFO priority of the real-time process; 0: normal scheduling


@dataclass(frozen=True)
class FTSection:
    kind: str = "netft"  # "netft" (UDP RDT) or "serial"
    host: str = "192.168.1.1"  # Net F/T box
    rdt_port: int = 49152
    http_port: int = 80
    mode: str = "realtime"  # "realtime" or "buffered"
    rdt_rate_hz: int = 1000
    serial_port: str = "/dev/ttyUSB0"
    baudrate: int = 38400


@dataclass(frozen=True)
class GrabberSection:
    device: str = "/dev/video0"
    width: int = 1920
    height: int = 1080
    pixel_format: str = "YUYV"
    buffers: int = 3
    pixel_spacing_mm: float = 0.067  # s_h of the seed paper at 40 mm depth


@dataclass(frozen=True)
class ControlSection:
    max_force_n: float = 10.0
    max_tool_speed_m_s: float = 0.10
    workspace_min_m: tuple[float, float, float] = (0.2, -0.4, 0.0)
    workspace_max_m: tuple[float, float, float] = (0.9, 0.4, 0.8)
    ft_timeout_s: float = 0.005
    target_timeout_s: float = 0.2
    heartbeat_timeout_s: float = 1.0
    retract_speed_m_s: float = 0.02
    retract_distance_m: float = 0.03
    # the daemon's bound on a hold (not the loop's): a session PAUSED this long, whatever paused it (the
    # operator, the recorder down, a lapsed heartbeat that came back), is aborted: retract along the tool
    # axis, then IDLE, the reason named. A hold in contact keeps the set-point force on the patient.
    pause_timeout_s: float = 60.0


@dataclass(frozen=True)
class ScanSection:
    force_n: float = SWEEP_FORCE_N  # seed paper: 3.0 N for indenter and probe
    speed_mm_s: float = round(SWEEP_SPEED_M_S * 1e3, 9)  # seed paper's tactile sweep speed (4.86)
    corners_source: str = "rgbd"  # "rgbd" (automatic) or "operator" (corners.set)
    image_offset_s: float = 0.268  # temporal calibration: image stream vs tracking
    force_offset_s: float = 0.032  # F/T stream vs tracking
    fan_l_adj_mm: float = 10.0  # seed paper's L_adj
    # the tactile samples corrected to end-exhale by the respiration estimate (rus_service.perception.respiration);
    # false: as measured (the estimate is still published on state/respiration)
    respiration_compensation: bool = True
    respiration_patch_mm: float = 25.0  # half size of the chest patch the estimate watches, about corner 0, mm


@dataclass(frozen=True)
class RecordingSection:
    enabled: bool = True
    out_dir: str = "/var/lib/rus/sessions"
    flush_period_s: float = 0.5
    max_mb: float = 512.0
    max_minutes: float = 60.0
    user: str = ""  # the recorder's own Zenoh login (deploy/zenoh role `recorder`)
    password: str = ""


@dataclass(frozen=True)
class SimSection:
    phantom: str = "C"  # preset or spec file
    seed: int = 0
    random_pose: bool = True  # the phantom at a random pose on the table
    lockstep: bool = True  # simulated time as fast as possible (False: wall clock)
    # "wire": the real-time control process with the real FRI client and Net F/T driver against the cell's
    # wire-level emulators (lock-step); "inprocess": the control core in the daemon, no wire (faster)
    transport: str = "wire"
    # wire: the real-time process spins on its FRI socket instead of sleeping between robot cycles, which saves
    # a wake-up per lock-step cycle but takes a core for the session (sim_backend.sessions.wire_session.WireSession)
    rt_busy_poll: bool = False
    # the simulator's fidelity profile: "ideal", "bench" or a profile TOML file (resolved by the simulator,
    # sim_backend/fidelity; a plain string here)
    fidelity: str = "ideal"


@dataclass(frozen=True)
class AuthSection:
    """Who may call the daemon's RPC (rus_service.auth; docs/interfaces.md, "Authentication and roles").

    A daemon without `credentials_file` refuses to start unless run with --insecure (loopback only).
    """

    credentials_file: str = ""  # hashed credential store (`rus auth add-user`); "" = none
    # the cell's station endpoint: estop.reset / tool.confirm and station credentials only arrive here; a unix
    # socket or a loopback endpoint ("" = no station: those methods cannot be called)
    station_listen: str = ""
    lease_timeout_s: float = 2.0  # the lease lapses this long after the holder's last heartbeat
    hold_timeout_s: float = 10.0  # a session whose lease lapsed holds this long, then retracts (abort)
    max_clock_skew_s: float = 30.0  # a request's timestamp may differ this much from the robot PC's clock

    def __post_init__(self) -> None:
        for name, lo, hi in (
            ("lease_timeout_s", 0.2, 60.0),
            ("hold_timeout_s", 0.0, 300.0),
            ("max_clock_skew_s", 1.0, 300.0),
        ):
            if not lo <= getattr(self, name) <= hi:
                raise ConfigError(f"auth.{name}: must be within [{lo}, {hi}], got {getattr(self, name)!r}")
        if self.station_listen:
            from rus_service.auth import is_local_endpoint

            if not is_local_endpoint(self.station_listen):
                raise ConfigError(
                    f"auth.station_listen: must be a unix socket (unixsock-stream/PATH) or a loopback "
                    f"endpoint (tcp/127.0.0.1:PORT), got {self.station_listen!r}"
                )


@dataclass(frozen=True)
class TemplateSection:
    """The cell's templates folder (rus_service.templates.library: `<dir>/<name>.json`, docs/template-format.md)."""

    dir: str = "/var/lib/rus/templates"
    default: str = ""  # the template a session uses without template.load ("": none)


SIM_TRANSPORTS = ("wire", "inprocess")  # [sim] transport (see SimSection)
Row4 = tuple[float, float, float, float]
_UNSET_POSE: tuple[Row4, Row4, Row4, Row4] = ((0.0,) * 4,) * 4


@dataclass(frozen=True)
class RgbdSection:
    """The RGB-D camera above the cell, for automatic corners (scan.corners_source = "rgbd") on the robot PC."""

    kind: str = "none"  # "none" or "azure_kinect" (pyk4a, the optional extra)
    device_id: int = 0  # SDK device index
    depth_mode: str = "NFOV_UNBINNED"  # an Azure Kinect depth mode (rus_service.hal.kinect.DEPTH_MODES)
    # the depth camera's pose in the robot base frame (4x4 rows, m), from the hand-eye calibration; required
    # with a camera
    T_base_camera: tuple[Row4, Row4, Row4, Row4] = _UNSET_POSE


@dataclass(frozen=True)
class Config:
    bus: BusConfig = field(
        default_factory=BusConfig
    )  # [bus]: rus_service.bus.BusConfig (robot name, endpoints, auth, TLS)
    publish: PublishSection = field(default_factory=PublishSection)
    fri: FriSection = field(default_factory=FriSection)
    ft: FTSection = field(default_factory=FTSection)
    grabber: GrabberSection = field(default_factory=GrabberSection)
    control: ControlSection = field(default_factory=ControlSection)
    scan: ScanSection = field(default_factory=ScanSection)
    recording: RecordingSection = field(default_factory=RecordingSection)
    sim: SimSection = field(default_factory=SimSection)
    rgbd: RgbdSection = field(default_factory=RgbdSection)
    auth: AuthSection = field(default_factory=AuthSection)
    template: TemplateSection = field(default_factory=TemplateSection)


_CHOICES = {
    "fri.version": ("1.11", "1.14", "1.15", "1.16", "2.5", "2.7"),
    "ft.kind": ("netft", "serial"),
    "ft.mode": ("realtime", "buffered"),
    "grabber.pixel_format": ("YUYV", "NV12", "BGR3", "RGB3", "GREY"),
    "scan.corners_source": ("rgbd", "operator"),
    "rgbd.kind": ("none", "azure_kinect"),
    "rgbd.depth_mode": DEPTH_MODES,
    "sim.transport": SIM_TRANSPORTS,
}
_RANGES = {
    "fri.port": (1, 65535),
    "fri.controller_port": (0, 65535),
    "ft.rdt_port": (1, 65535),
    "ft.http_port": (1, 65535),
    "ft.rdt_rate_hz": (1, 7000),
    "grabber.buffers": (2, 4),
    "control.max_force_n": (0.5, 30.0),
    "control.max_tool_speed_m_s": (0.001, 0.5),
    "scan.force_n": (0.5, 10.0),
    "scan.speed_mm_s": (0.5, 30.0),
    "publish.state_rate_hz": (1.0, 1000.0),
    "publish.image_rate_hz": (0.1, 60.0),
    "recording.flush_period_s": (0.05, 1.0),
    "scan.fan_l_adj_mm": (0.0, 30.0),
    "scan.respiration_patch_mm": (10.0, 50.0),  # holds both edges and the surface inside a breath's motion
    "control.ft_timeout_s": (0.001, 0.1),
    "fri.receive_timeout_s": WATCHDOG_RANGE_S,
    "fri.realtime_priority": (0, 99),
    "control.target_timeout_s": WATCHDOG_RANGE_S,
    "control.heartbeat_timeout_s": WATCHDOG_RANGE_S,
    # the safe stop: backs off along the tool axis (a distance <= 0 would drive into the tissue), slowly
    "control.retract_distance_m": (0.005, 0.10),
    "control.retract_speed_m_s": (0.005, 0.10),
    # a pause may last long enough for the operator to act, never without end
    "control.pause_timeout_s": PAUSE_TIMEOUT_RANGE_S,
}


def _convert(key: str, value, annotation):
    origin = typing.get_origin(annotation)
    if origin is tuple:
        args = typing.get_args(annotation)
        if not isinstance(value, list):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        if args[-1] is not Ellipsis and len(value) != len(args):
            raise ConfigError(f"{key}: expected {len(args)} values, got {len(value)}")
        inner = args[0]
        return tuple(_convert(f"{key}[{i}]", v, inner) for i, v in enumerate(value))
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{key}: expected a finite number, got {value!r}")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{key}: unsupported type {annotation!r}")


def _section(name: str, cls, data) -> object:
    if not isinstance(data, dict):
        raise ConfigError(f"{name}: expected a table, got {data!r}")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{name}.{unknown[0]}: unknown key (known: {sorted(known)})")
    values = {}
    for key, value in data.items():
        full = f"{name}.{key}"
        v = _convert(full, value, hints[key])
        if full in _CHOICES and v not in _CHOICES[full]:
            raise ConfigError(f"{full}: must be one of {list(_CHOICES[full])}, got {v!r}")
        if full in _RANGES and not _RANGES[full][0] <= v <= _RANGES[full][1]:
            raise ConfigError(f"{full}: must be within {list(_RANGES[full])}, got {v!r}")
        values[key] = v
    return cls(**values)


def config_from_dict(data: dict) -> Config:
    hints = typing.get_type_hints(Config)
    unknown = sorted(set(data) - set(hints))
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown section (known: {sorted(hints)})")
    sections = {}
    for name, value in data.items():
        if name == "bus":
            try:
                sections[name] = BusConfig.from_mapping(value)
            except (TypeError, ValueError) as exc:
                raise ConfigError(str(exc) if str(exc).startswith("bus") else f"bus: {exc}") from None
        else:
            sections[name] = _section(name, hints[name], value)
    return checked(Config(**sections))


def checked(cfg: Config) -> Config:
    """The checks that span keys (ConfigError naming the key); returns cfg."""
    c = cfg.control
    if any(lo >= hi for lo, hi in zip(c.workspace_min_m, c.workspace_max_m)):
        raise ConfigError("control.workspace_min_m: must be below workspace_max_m on every axis")
    corners = np.array(np.meshgrid(*zip(c.workspace_min_m, c.workspace_max_m), indexing="ij")).reshape(3, -1).T
    far = np.linalg.norm(corners - SHOULDER_BASE_M, axis=1)
    if far.max() > TOOL_TIP_REACH_M:
        worst = corners[int(np.argmax(far))]
        axis = int(np.argmax(np.abs(worst - SHOULDER_BASE_M)))  # the bound that reaches out farthest
        key = "control.workspace_max_m" if worst[axis] == c.workspace_max_m[axis] else "control.workspace_min_m"
        raise ConfigError(
            f"{key}: the workspace corner {worst.tolist()} m is {far.max():.3f} m from axis A2, beyond "
            f"the iiwa 7 R800's tool-tip reach of {TOOL_TIP_REACH_M:.3f} m"
        )
    if c.max_force_n < cfg.scan.force_n + FORCE_LIMIT_MARGIN_N:
        raise ConfigError(
            f"control.max_force_n: {c.max_force_n} N must be at least scan.force_n "
            f"({cfg.scan.force_n} N) + {FORCE_LIMIT_MARGIN_N} N, the margin the force control needs "
            "below the trip"
        )
    if cfg.auth.hold_timeout_s > c.pause_timeout_s:
        raise ConfigError(
            f"auth.hold_timeout_s: {cfg.auth.hold_timeout_s} s is longer than control.pause_timeout_s "
            f"({c.pause_timeout_s} s), which would retract a held session first"
        )
    cycles = CONTROL_RATE_HZ / cfg.publish.state_rate_hz
    if abs(cycles - round(cycles)) > 1e-9:
        raise ConfigError(
            f"publish.state_rate_hz: {cfg.publish.state_rate_hz} Hz does not divide the {CONTROL_RATE_HZ:.0f} Hz "
            f"control rate (the state is published every n-th cycle: {CONTROL_RATE_HZ:.0f} / n Hz, for example "
            f"{CONTROL_RATE_HZ / math.floor(cycles):g} or {CONTROL_RATE_HZ / math.ceil(cycles):g})"
        )
    if cfg.sim.transport not in _CHOICES["sim.transport"]:
        raise ConfigError(f"sim.transport: must be one of {list(_CHOICES['sim.transport'])}, got {cfg.sim.transport!r}")
    if cfg.fri.busy_poll and cfg.fri.realtime_priority:
        raise ConfigError(
            "fri.busy_poll: a loop that never sleeps needs fri.realtime_priority = 0 (under SCHED_FIFO "
            "the kernel's real-time throttling stops it for 50 ms of every second)"
        )
    if cfg.sim.transport == "wire" and not cfg.sim.lockstep:
        raise ConfigError(
            'sim.lockstep: false (wall-clock simulation) needs sim.transport = "inprocess"; '
            "the wire-level session is lock-step only"
        )
    if cfg.rgbd.kind != "none":
        problem = rigid_transform_problem(cfg.rgbd.T_base_camera)
        if problem:
            raise ConfigError(
                f"rgbd.T_base_camera: {problem} (the camera's pose in the base frame, 4x4 rows, m, "
                f"required with rgbd.kind = {cfg.rgbd.kind!r})"
            )
    if cfg.template.default:
        from rus_service.templates.library import template_file

        try:
            template_file(cfg.template.dir, cfg.template.default)
        except ValueError as exc:
            raise ConfigError(f"template.default: {exc}") from None
    return cfg


def load_config(path: str | Path) -> Config:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read config {p}: {exc.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    return config_from_dict(data)

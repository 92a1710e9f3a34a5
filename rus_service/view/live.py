"""`rus view`: the operator's (or engineer's) live window onto a running daemon, over the Foxglove WebSocket protocol.

The bridge runs where the viewer sits. It joins the daemon's Zenoh session as a client with the user's own
credentials (so the bus authentication and access control apply to it like to any client) and serves the
Foxglove WebSocket protocol on loopback (default ws://127.0.0.1:8765) to Foxglove or Lichtblick. The robot PC
never serves a WebSocket itself.

What it serves:
- every channel the MCAP recorder writes, with the same topics, schemas and messages
  (`recording.writer.channel_definitions` and `mcap_messages`: the live view and the log never differ);
  message `log_time` = host wall-clock receive time, ns, as in the log; a sample is converted only when a
  client is subscribed to a channel it becomes (the latched ones always, for the late joiner);
- the latched state (scan state, tactile cloud, registered template, planned and mapped paths): a client
  that subscribes gets the last message at once (re-logged on the channel, so a client already
  subscribed to it sees that message a second time: the SDK has no per-client send);
- the robot model (`package://rus_service/assets/<file>`, the URDFs in rus_service/assets) through the
  asset capability, and its link frames from the joint angles on `/tf_robot` (robot_frames.py: the live
  view's one channel beyond the log's, computed from the logged joint angles);
- the daemon's tunables (`params.get`) as Foxglove parameters; setting one is refused for a viewer and is
  a `params.set` call with the user's identity for an operator;
- when the daemon grants the user's RPC credential session control (its reply names the caller and role:
  `role_granted`), the RPC methods as Foxglove services (request and response: the RPC's JSON
  params and result); every call goes out on the user's Zenoh session and meets the daemon's checks; a
  refusal comes back as a service call failure naming the daemon's error code;
- the daemon's presence as Foxglove status messages: when its liveliness token goes (the daemon stopped
  or the link broke) the bridge says so, keeps its channels and waits; Zenoh's client reconnects and the
  streams resume when the daemon is back.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import zenoh

from rus_service import bus, bus_keys
from rus_service.auth import ClientCredential, role_at_least
from rus_service.bus import BusConfig
from rus_service.recording.writer import (
    TF_SOURCE_TOPICS,
    TF_TOPIC,
    bus_topic_of_key,
    channel_definitions,
    mcap_messages,
    schema_data,
)
from rus_service.rpc import TUNABLE_PARAMS
from rus_service.rpc_client import RpcClient, RpcError
from rus_service.view import DEFAULT_HOST, DEFAULT_PORT, robot_frames

log = logging.getLogger(__name__)

LATCHED_TOPICS = ("scan_state", "tactile_cloud", "template_registered", "path_planned", "path_mapped")
ASSET_PREFIX = "package://rus_service/assets/"
ASSET_DIR = Path(__file__).resolve().parent.parent / "assets"
ASSET_SUFFIXES = (".urdf", ".stl", ".dae", ".obj", ".glb")
# the RPC methods an operator calls from the viewer (params.get/params.set are the Foxglove parameters)
SERVICE_METHODS = tuple(m for m in bus_keys.RPC_METHODS if m not in ("params.get", "params.set"))
DAEMON_STATUS_ID = "rus-daemon"
MODEL_TOOL = "probe"  # the URDF whose link frames are served (the layout draws the same one)
_ANY_OBJECT = json.dumps({"type": "object"}).encode()


class ServiceRefused(Exception):
    """A service call the daemon (or the bus) refused: the message is `<CODE>: <why>`."""


def robot_asset(uri: str) -> bytes | None:
    """The bytes of a robot-model asset `package://rus_service/assets/<file>` (URDF or mesh), None otherwise."""
    if not uri.startswith(ASSET_PREFIX):
        return None
    name = uri[len(ASSET_PREFIX) :]
    path = (ASSET_DIR / name).resolve()
    if path.parent != ASSET_DIR or path.suffix not in ASSET_SUFFIXES or not path.is_file():
        return None
    return path.read_bytes()


def foxglove_channels(robot: str, context) -> dict:
    """One JSON Foxglove channel per recorder channel of `robot`, and the robot model's link frames
    (topic -> foxglove.Channel)."""
    import foxglove

    def channel(topic: str, name: str, data: bytes):
        return foxglove.Channel(
            topic,
            message_encoding="json",
            context=context,
            schema=foxglove.Schema(name=name, encoding="jsonschema", data=data),
        )

    channels = {topic: channel(topic, name, schema_data(name)) for topic, name in channel_definitions(robot)}
    channels[robot_frames.ROBOT_TF_TOPIC] = channel(
        robot_frames.ROBOT_TF_TOPIC, robot_frames.SCHEMA_NAME, json.dumps(robot_frames.SCHEMA).encode()
    )
    return channels


def role_granted(caller: Mapping[str, Any] | None) -> str:
    """The bridge's role, as the daemon's reply names its caller (`rpc` "caller": {user, role, ...}):
    "operator" when the daemon grants the credential session control (operator, station, or any caller of an
    --insecure daemon), else "viewer"."""
    role = caller.get("role") if isinstance(caller, Mapping) else None
    return "operator" if role_at_least(role, "operator") else "viewer"


def _check_port(port: int) -> int:
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(f"port: must be 0..65535 (0: any free port), got {port!r}")
    return port


class LiveView:
    """The bridge: a Zenoh client of robot `cfg.robot` serving Foxglove WebSocket clients on host:port.

    `start()` joins the bus and waits (up to `connect_timeout_s`, s) until the daemon answers `status`
    (ConnectionError naming the robot and endpoints if not: a wrong password, an unknown robot or a daemon
    that is down), then opens the WebSocket server. `say(text)` reports the daemon coming and going
    (default: stderr). `counts` holds the messages logged per channel topic, `rejected` the bus samples that
    did not fit their topic. credential: the user's RPC credential (rus_service.auth), which signs every
    call; the daemon's answer to the first `status` names the role it grants (`role`, "viewer" or
    "operator"), and only an operator gets the services and settable parameters.
    """

    def __init__(
        self,
        cfg: BusConfig,
        *,
        credential: ClientCredential | None = None,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        connect_timeout_s: float = 15.0,
        rpc_timeout_s: float = 5.0,
        say: Callable[[str], None] | None = None,
    ) -> None:
        if not isinstance(cfg, BusConfig):
            raise ValueError(f"cfg: must be a BusConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        self.robot = cfg.robot
        self.credential = credential
        self.role = "viewer"  # until the daemon says who the credential is (start)
        self.host = host
        self._port = _check_port(port)
        self.connect_timeout_s = float(connect_timeout_s)
        self.rpc_timeout_s = float(rpc_timeout_s)
        self.say = say or (lambda text: print(f"rus view: {text}", file=sys.stderr, flush=True))
        self.counts: Counter[str] = Counter()
        self.rejected: Counter[str] = Counter()
        self.daemon_alive: bool | None = None
        self._latched: dict[str, tuple[bytes, int]] = {}
        self._lock = threading.Lock()
        self._client: RpcClient | None = None
        self._server = None
        self._context = None
        self._links: robot_frames.LinkFrames | None = None
        self._channels: dict = {}
        self._subscribers: list = []

    # --- life cycle -------------------------------------------------------------------------------------

    def start(self) -> LiveView:
        import foxglove
        from foxglove.websocket import Capability

        from rus_service.operator_client import DaemonUnreachable, connect

        try:
            self._client = connect(self.cfg, timeout_s=self.connect_timeout_s, credential=self.credential)
        except DaemonUnreachable as exc:
            raise ConnectionError(
                f"no daemon of robot {self.robot!r} reachable at {list(self.cfg.connect)} "
                f"as user {self.cfg.user or '(none)'}: {exc}"
            ) from None
        except RpcError as exc:
            raise ConnectionError(f"the daemon of robot {self.robot!r} refused status: {exc}") from None
        self._client.default_timeout_s = self.rpc_timeout_s
        self.role = role_granted(self._client.last_caller)
        session = self._client.session
        self._context = context = foxglove.Context()  # kept: dropping the context closes its channels
        self._channels = foxglove_channels(self.robot, context)
        from rus_service.control.iiwa7_urdf import urdf_path

        self._links = robot_frames.LinkFrames(urdf_path(MODEL_TOOL))
        capabilities = [Capability.Parameters]
        services = []
        if self.role == "operator":
            capabilities.append(Capability.Services)
            services = [self._service(method) for method in SERVICE_METHODS]
        self._server = foxglove.start_server(
            name=f"rus view: {self.robot} ({self.role})",
            host=self.host,
            port=self._port,
            context=context,
            capabilities=capabilities,
            supported_encodings=["json"],
            services=services,
            asset_handler=robot_asset,
            server_listener=_Listener(self),
        )
        self._subscribers = [
            session.declare_subscriber(bus_keys.all_streams(self.robot), self._on_sample),
            session.declare_subscriber(bus_keys.estop_key(self.robot), self._on_sample),
            bus.watch_alive(session, self.robot, self._on_alive),
        ]
        return self

    @property
    def port(self) -> int:
        return self._server.port if self._server is not None else self._port

    @property
    def latched_topics(self) -> frozenset[str]:
        return frozenset(bus_keys.topic_key(self.robot, topic) for topic in LATCHED_TOPICS)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def stop(self) -> None:
        for sub in self._subscribers:
            sub.undeclare()
        self._subscribers = []
        if self._server is not None:
            self._server.stop()
            self._server = None
        for channel in self._channels.values():
            channel.close()
        if self._client is not None:
            self._client.close()
            self._client.session.close()
            self._client = None

    def __enter__(self) -> LiveView:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- streams ----------------------------------------------------------------------------------------

    def _on_sample(self, sample: zenoh.Sample) -> None:
        log_time_ns = time.time_ns()
        key = str(sample.key_expr)
        try:
            topic = bus_topic_of_key(self.robot, key)
        except ValueError as exc:
            self._reject(key, f"skipping samples on {key}: {exc}")
            return
        if topic not in LATCHED_TOPICS and not self._has_sinks(topic, key):
            return  # no client subscribed to what this sample becomes: not converted, not logged
        attachment = sample.attachment
        try:
            _, messages = mcap_messages(
                topic, key, sample.payload.to_bytes(), None if attachment is None else attachment.to_bytes()
            )
        except ValueError as exc:
            self._reject(key, f"skipping samples on {key}: {exc}")
            return
        # the channels are logged outside the lock: the SDK takes its own locks in log() and calls on_subscribe
        # holding them, so holding ours across log() could deadlock against a subscription
        with self._lock:
            if topic in LATCHED_TOPICS:
                self._latched[key] = (messages[0][2], log_time_ns)
            for channel_topic, _, _ in messages:
                self.counts[channel_topic] += 1
        for channel_topic, _, data in messages:
            self._channels[channel_topic].log(data, log_time=log_time_ns)
        if topic == "joints":
            self._log_link_frames(messages[0][2], log_time_ns, key)

    def _has_sinks(self, topic: str, key: str) -> bool:
        """Whether a client is subscribed to a channel a sample of `topic` on `key` becomes: its own, `/tf`
        for the topics that carry transforms, the robot model's frames for joints."""
        channels = self._channels
        return (
            channels[key].has_sinks()
            or (topic in TF_SOURCE_TOPICS and channels[TF_TOPIC].has_sinks())
            or (topic == "joints" and channels[robot_frames.ROBOT_TF_TOPIC].has_sinks())
        )

    def _log_link_frames(self, data: bytes, log_time_ns: int, key: str) -> None:
        channel = self._channels[robot_frames.ROBOT_TF_TOPIC]
        if not channel.has_sinks():
            return
        joints = json.loads(data)
        try:
            links = self._links.message(joints.get("q_rad"), float(joints["t_s"]))
        except ValueError as exc:
            self._reject(key, f"no robot model frames from {key}: {exc}")
            return
        channel.log(links, log_time=log_time_ns)
        with self._lock:
            self.counts[robot_frames.ROBOT_TF_TOPIC] += 1

    def _reject(self, key: str, text: str) -> None:
        """Count a sample of `key` that did not fit; say why the first time."""
        with self._lock:
            self.rejected[key] += 1
            first = self.rejected[key] == 1
        if first:
            self.say(text)

    def resend_latched(self, topic: str) -> None:
        """Log the last message of a latched channel again (a new subscriber gets the state at once)."""
        with self._lock:
            latest = self._latched.get(topic)
        if latest is not None:
            self._channels[topic].log(latest[0], log_time=latest[1])

    def _on_alive(self, alive: bool) -> None:
        from foxglove import StatusLevel

        was, self.daemon_alive = self.daemon_alive, alive
        if alive == was:
            return
        server = self._server
        if alive:
            if was is not None:
                self.say(f"the daemon of robot {self.robot!r} is back")
                if server is not None:
                    server.remove_status([DAEMON_STATUS_ID])
                    server.publish_status(f"daemon of robot {self.robot!r} is back", StatusLevel.Info)
            return
        text = (
            f"the daemon of robot {self.robot!r} went away (stopped, or the link to "
            f"{list(self.cfg.connect)} broke): waiting for it to come back"
        )
        self.say(text)
        if server is not None:
            server.publish_status(text, StatusLevel.Warning, DAEMON_STATUS_ID)

    # --- parameters and services -----------------------------------------------------------------------

    def parameters(self, names: list[str]) -> list:
        """The daemon's tunables `names` (all when empty) as Foxglove parameters (values in their units)."""
        import foxglove

        wanted = [n for n in names if n in TUNABLE_PARAMS] if names else list(TUNABLE_PARAMS)
        if not wanted:
            return []
        try:
            result = self._client.call("params.get", {"names": wanted})
        except RpcError as exc:
            self._status_error(f"params.get failed: {exc}")
            return []
        return [
            foxglove.Parameter(name, value=float(entry["value"]), type=foxglove.ParameterType.Float64)
            for name, entry in result.get("params", {}).items()
        ]

    def set_parameters(self, parameters: list) -> list:
        """Set tunables through `params.set` (operator role; a viewer is refused); returns their values now."""
        names = [p.name for p in parameters]
        if self.role != "operator":
            self._status_error(f"parameters are read-only for the {self.role} role: {names} not set")
            return self.parameters(names)
        for p in parameters:
            try:
                self._client.call("params.set", {"name": p.name, "value": p.get_value()})
            except RpcError as exc:
                self._status_error(f"params.set {p.name} refused: {exc}")
        return self.parameters(names)

    def _status_error(self, text: str) -> None:
        from foxglove import StatusLevel

        self.say(text)
        if self._server is not None:
            self._server.publish_status(text, StatusLevel.Error)

    def _service(self, method: str):
        import foxglove

        schema = foxglove.Schema(name=f"rus.rpc.{method}", encoding="jsonschema", data=_ANY_OBJECT)
        message = foxglove.MessageSchema(encoding="json", schema=schema)

        def handler(request) -> bytes:
            try:
                params = json.loads(request.payload) if request.payload.strip() else {}
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise ServiceRefused(f"PARSE_ERROR: the request is not JSON ({exc})") from None
            if not isinstance(params, dict):
                raise ServiceRefused("PARSE_ERROR: the request must be a JSON object of the method's params")
            try:
                result = self._client.call(method, params)
            except RpcError as exc:
                raise ServiceRefused(f"{exc.code}: {exc.message}") from None
            except ValueError as exc:
                raise ServiceRefused(f"INVALID_PARAMS: {exc}") from None
            return bus.encode_json(result)

        return foxglove.Service(
            name=method,
            handler=handler,
            schema=foxglove.ServiceSchema(name=f"rus.rpc.{method}", request=message, response=message),
        )


class _Listener:
    """The WebSocket server's callbacks (called from the SDK's threads)."""

    def __init__(self, view: LiveView) -> None:
        self.view = view

    def on_subscribe(self, client, channel) -> None:
        # not from the SDK's callback thread, which holds the server's locks: from a thread of its own
        if channel.topic in self.view.latched_topics:
            threading.Thread(target=self.view.resend_latched, args=(channel.topic,), daemon=True).start()

    def on_unsubscribe(self, client, channel) -> None:
        pass

    def on_get_parameters(self, client, param_names: list[str], request_id: str | None = None) -> list:
        return self.view.parameters(list(param_names))

    def on_set_parameters(self, client, parameters: list, request_id: str | None = None) -> list:
        return self.view.set_parameters(list(parameters))


def serve(
    server,
    report: Callable[[Any], dict],
    stop: threading.Event | None = None,
    on_ready: Callable[[Any], None] | None = None,
) -> dict:
    """Run `server` (a LiveView or McapPlayback: started on entering it, stopped on leaving) until SIGTERM/SIGINT
    (in the main thread) or `stop`; returns `report(server)` as it was at the end."""
    import signal

    stop = stop if stop is not None else threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGTERM, signal.SIGINT):
            previous[signum] = signal.signal(signum, lambda *_: stop.set())
    try:
        with server:
            if on_ready is not None:
                on_ready(server)
            while not stop.wait(0.2):
                pass
            return report(server)
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def run_view(
    cfg: BusConfig,
    *,
    credential: ClientCredential | None = None,
    host: str = DEFAULT_HOST,
    port: int = DEFAULT_PORT,
    connect_timeout_s: float = 15.0,
    stop: threading.Event | None = None,
    on_ready: Callable[[LiveView], None] | None = None,
) -> dict:
    """Serve until SIGTERM/SIGINT (main thread) or `stop`; returns messages per channel and rejected samples."""
    view = LiveView(cfg, credential=credential, host=host, port=port, connect_timeout_s=connect_timeout_s)
    return serve(
        view,
        lambda v: {"robot": v.robot, "url": v.url, "counts": dict(v.counts), "rejected": dict(v.rejected)},
        stop,
        on_ready,
    )


__all__ = [
    "ASSET_PREFIX",
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "LATCHED_TOPICS",
    "SERVICE_METHODS",
    "LiveView",
    "ServiceRefused",
    "foxglove_channels",
    "robot_asset",
    "role_granted",
    "run_view",
    "serve",
]

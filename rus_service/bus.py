"""The Zenoh bus of rus-service: session set-up, stream publishers, liveliness, heartbeat, e-stop.

Key expressions come from `rus_service.bus_keys` (the one place they are spelled); the message
fields are documented in docs/interfaces.md. Every JSON message carries `t_s` (robot or simulated
time, s) and `stamp_ns` (host `time.monotonic_ns()` at publication, ns).

The session is embedded (no router required): peer mode by default, endpoints from the config,
multicast scouting off unless asked for, so a test or a cell only talks to the endpoints it names.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import zenoh

from rus_service import bus_keys

log = logging.getLogger(__name__)

MODES = ("peer", "client", "router")
_ENDPOINT = re.compile(r"^(tcp|tls|udp|quic|ws|unixsock-stream)/\S+$")
_USER = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")

# Default publication limits, Hz (topics absent here are not limited).
# us_image: above the procedure's 10 Hz of robot time (config.PublishSection.image_rate_hz), which a cap at 10 Hz
# would thin whenever the capture timing brings two frames closer than 100 ms of wall time
DEFAULT_MAX_RATE_HZ: dict[str, float] = {"us_image": 20.0}

# Topics whose messages must not be dropped under congestion (state changes, events).
_RELIABLE_TOPICS = frozenset({"scan_state", "events", "audit"})


# ----------------------------------------------------------------------------------------------
# Configuration and session


@dataclass(frozen=True)
class BusConfig:
    """How this process joins the bus.

    robot: robot name (the `<robot>` chunk of every key, `bus_keys.check_robot_name`).
    mode: "peer" (no router needed), "client" (through a router or the daemon's peer) or "router";
        None: the mode of zenoh_config_file, or "peer" without one.
    listen / connect: Zenoh endpoints such as "tcp/127.0.0.1:7447", "tls/robot-pc:7448".
    multicast_scouting: discover peers by UDP multicast; None: as zenoh_config_file says, or off
        without one (for determinism).
    user / password: usrpwd credentials this session presents when it connects (both or neither).
    credentials_file: usrpwd dictionary (`user:password` lines) that a listening session checks.
    tls_root_ca_certificate: CA that signed the remote side's certificate (PEM file).
    tls_certificate / tls_private_key: this side's certificate and key (PEM files), used to listen
        on tls/ endpoints and, with tls_mutual, to present when connecting.
    tls_mutual: require and present client certificates (mTLS).
    zenoh_config_file: a Zenoh json5 config (e.g. deploy/zenoh/robot-pc.json5) taken as the base;
        every field above that is set overrides it.
    """

    robot: str = "iiwa"
    mode: str | None = None
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool | None = None
    user: str | None = None
    password: str | None = None
    credentials_file: str | None = None
    tls_root_ca_certificate: str | None = None
    tls_certificate: str | None = None
    tls_private_key: str | None = None
    tls_mutual: bool = False
    zenoh_config_file: str | None = None

    def __post_init__(self) -> None:
        try:
            bus_keys.check_robot_name(self.robot)
        except ValueError as exc:
            raise ValueError(f"robot: {exc}") from None
        if self.mode is not None and self.mode not in MODES:
            raise ValueError(f"mode: must be one of {MODES} or None, got {self.mode!r}")
        for name in ("listen", "connect"):
            value = getattr(self, name)
            if isinstance(value, str) or not isinstance(value, (tuple, list)):
                raise ValueError(f"{name}: must be a list of endpoints, got {value!r}")
            object.__setattr__(self, name, tuple(value))
            for ep in value:
                if not isinstance(ep, str) or not _ENDPOINT.match(ep):
                    raise ValueError(
                        f"{name}: endpoint {ep!r} is not '<tcp|tls|udp|quic|ws|unixsock-stream>/<address>'"
                    )
        if self.multicast_scouting is not None and not isinstance(self.multicast_scouting, bool):
            raise ValueError(f"multicast_scouting: must be a bool or None, got {self.multicast_scouting!r}")
        if not isinstance(self.tls_mutual, bool):
            raise ValueError(f"tls_mutual: must be a bool, got {self.tls_mutual!r}")
        if (self.user is None) != (self.password is None):
            raise ValueError("user/password: give both or neither")
        if self.user is not None and (not isinstance(self.user, str) or not _USER.match(self.user)):
            raise ValueError(f"user: must match {_USER.pattern}, got {self.user!r}")
        if self.password is not None and (
            not isinstance(self.password, str) or not self.password or ":" in self.password or "\n" in self.password
        ):
            raise ValueError("password: must be a non-empty string without ':' or newlines")
        for name in (
            "credentials_file",
            "tls_root_ca_certificate",
            "tls_certificate",
            "tls_private_key",
            "zenoh_config_file",
        ):
            path = getattr(self, name)
            if path is not None and (not isinstance(path, str) or not os.path.isfile(path)):
                raise ValueError(f"{name}: file not found: {path!r}")
        if (self.tls_certificate is None) != (self.tls_private_key is None):
            raise ValueError("tls_certificate/tls_private_key: give both or neither")
        if self.tls_mutual and self.tls_certificate is None:
            raise ValueError("tls_mutual: needs tls_certificate and tls_private_key")
        if (
            any(ep.startswith("tls/") for ep in self.listen)
            and self.tls_certificate is None
            and self.zenoh_config_file is None
        ):
            raise ValueError("listen: a tls/ endpoint needs tls_certificate and tls_private_key")

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> BusConfig:
        """Build from a config-file section (e.g. the `[bus]` table of rus.toml); unknown keys are errors."""
        if not isinstance(values, Mapping):
            raise ValueError(f"bus: must be a table, got {type(values).__name__}")
        known = {f.name for f in fields(cls)}
        for key in values:
            if key not in known:
                raise ValueError(f"bus.{key}: unknown key; known: {sorted(known)}")
        return cls(**dict(values))

    def to_zenoh_config(self) -> zenoh.Config:
        """The zenoh.Config this BusConfig describes (the base file, then these fields on top). Zenoh's implicit
        shared-memory transport of large messages is off whatever the base says: it maps a pool and watchdog
        segments lazily, by the most messages ever in flight (a long-running daemon gained /dev/shm descriptors
        mid-session, after its first session with ultrasound images, never closed); large messages to a peer
        on this host go over the link."""
        cfg = zenoh.Config.from_file(self.zenoh_config_file) if self.zenoh_config_file else zenoh.Config()

        def put(key: str, value: Any) -> None:
            cfg.insert_json5(key, json.dumps(value))

        put("transport/shared_memory/transport_optimization/enabled", False)

        base = self.zenoh_config_file is None
        if self.mode is not None or base:
            put("mode", self.mode or "peer")
        if self.listen or base:
            put("listen/endpoints", list(self.listen))
        if self.connect or base:
            put("connect/endpoints", list(self.connect))
        if self.multicast_scouting is not None or base:
            put("scouting/multicast/enabled", bool(self.multicast_scouting))
        if self.user is not None:
            put("transport/auth/usrpwd/user", self.user)
            put("transport/auth/usrpwd/password", self.password)
        if self.credentials_file is not None:
            put("transport/auth/usrpwd/dictionary_file", self.credentials_file)
        if self.tls_root_ca_certificate is not None:
            put("transport/link/tls/root_ca_certificate", self.tls_root_ca_certificate)
        if self.tls_certificate is not None:
            put("transport/link/tls/listen_certificate", self.tls_certificate)
            put("transport/link/tls/listen_private_key", self.tls_private_key)
            if self.tls_mutual:
                put("transport/link/tls/connect_certificate", self.tls_certificate)
                put("transport/link/tls/connect_private_key", self.tls_private_key)
        if self.tls_mutual:
            put("transport/link/tls/enable_mtls", True)
        return cfg


def open_session(cfg: BusConfig) -> zenoh.Session:
    """Open the embedded Zenoh session described by `cfg` (raises zenoh.ZError if it cannot)."""
    if not isinstance(cfg, BusConfig):
        raise ValueError(f"cfg: must be a BusConfig, got {type(cfg).__name__}")
    return zenoh.open(cfg.to_zenoh_config())


# ----------------------------------------------------------------------------------------------
# JSON payloads


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def encode_json(msg: Mapping[str, Any]) -> bytes:
    """UTF-8 JSON of a message; numpy arrays become (nested) lists; NaN/inf is a ValueError."""
    try:
        return json.dumps(msg, default=_json_default, allow_nan=False, separators=(",", ":")).encode()
    except (TypeError, ValueError) as exc:
        raise ValueError(f"message is not finite JSON: {exc}") from None


def decode_json(payload: bytes) -> dict:
    """Parse a JSON object payload (ValueError if it is not one)."""
    obj = json.loads(payload)
    if not isinstance(obj, dict):
        raise ValueError(f"payload is a JSON {type(obj).__name__}, not an object")
    return obj


def _stamped(msg: Mapping[str, Any], topic: str) -> dict:
    if not isinstance(msg, Mapping):
        raise ValueError(f"{topic}: message must be a mapping, got {type(msg).__name__}")
    t_s = msg.get("t_s")
    if isinstance(t_s, bool) or not isinstance(t_s, (int, float, np.floating)) or not math.isfinite(t_s):
        raise ValueError(f"{topic}.t_s: must be a finite number of seconds, got {t_s!r}")
    out = dict(msg)
    out.setdefault("stamp_ns", time.monotonic_ns())
    return out


# ----------------------------------------------------------------------------------------------
# Publishers


class RateLimiter:
    """Lets at most `max_rate_hz` events per second through, without bursts after idle periods.

    `clock_ns` returns nanoseconds (default `time.monotonic_ns`); injectable so tests are exact.
    """

    def __init__(self, max_rate_hz: float, clock_ns: Callable[[], int] = time.monotonic_ns):
        if (
            isinstance(max_rate_hz, bool)
            or not isinstance(max_rate_hz, (int, float))
            or not math.isfinite(max_rate_hz)
            or max_rate_hz <= 0
        ):
            raise ValueError(f"max_rate_hz: must be a positive finite number, got {max_rate_hz!r}")
        self._period_ns = int(round(1e9 / max_rate_hz))
        self._clock_ns = clock_ns
        self._next_ns: int | None = None

    def allow(self) -> bool:
        now = self._clock_ns()
        if self._next_ns is not None and now < self._next_ns:
            return False
        if self._next_ns is None or now - self._next_ns >= self._period_ns:
            self._next_ns = now + self._period_ns  # first event, or after an idle period
        else:
            self._next_ns += self._period_ns  # steady stream: keep the average rate
        return True


def _limiter(topic: str, max_rate_hz: float | None, clock_ns: Callable[[], int]) -> RateLimiter | None:
    rate = DEFAULT_MAX_RATE_HZ.get(topic) if max_rate_hz is None else max_rate_hz
    return None if rate is None else RateLimiter(rate, clock_ns)


class TopicPublisher:
    """Publishes JSON messages on one stream (`bus_keys.TOPICS`) of one robot.

    max_rate_hz: drop messages beyond this rate (None: `DEFAULT_MAX_RATE_HZ` for the topic, if any).
    State changes and events are sent with congestion control BLOCK, the streams with DROP.
    """

    def __init__(
        self,
        session: zenoh.Session,
        robot: str,
        topic: str,
        *,
        max_rate_hz: float | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ):
        if topic == "us_image":
            raise ValueError("topic: us_image carries raw pixels; use UsImagePublisher")
        self.topic = topic
        self.key = bus_keys.topic_key(robot, topic)
        self._limiter = _limiter(topic, max_rate_hz, clock_ns)
        congestion = zenoh.CongestionControl.BLOCK if topic in _RELIABLE_TOPICS else zenoh.CongestionControl.DROP
        self._pub = session.declare_publisher(
            self.key, encoding=zenoh.Encoding.APPLICATION_JSON, congestion_control=congestion
        )

    def encode(self, msg: Mapping[str, Any]) -> bytes | None:
        """The payload of one message (must hold `t_s`; `stamp_ns` is added), or None if the rate limit drops it."""
        payload = encode_json(_stamped(msg, self.topic))
        if self._limiter is not None and not self._limiter.allow():
            return None
        return payload

    def put(self, payload: bytes) -> None:
        """Send a payload made by `encode`."""
        self._pub.put(payload)

    def publish(self, msg: Mapping[str, Any]) -> bool:
        """Publish one message (must hold `t_s`; `stamp_ns` is added). False if the rate limit dropped it."""
        payload = self.encode(msg)
        if payload is None:
            return False
        self._pub.put(payload)
        return True

    def close(self) -> None:
        self._pub.undeclare()


class DeferredPublisher:
    """Holds a hot loop's messages until the loop has time to put them.

    A put wakes Zenoh's transmit thread, and on a busy CPU the woken thread (and the subscribers it wakes)
    run before the putting thread gets the CPU back: on the 2-CPU VM, beside a busy-polling real-time
    process, that cost the daemon's session thread hundreds of microseconds per put. `submit(items)`
    encodes a batch of (TopicPublisher, message) pairs (a bad message raises there; `stamp_ns` is the
    submission time) and queues it; `flush()` puts everything queued, in order, and is called where the
    loop would otherwise only wait (in a lock-step simulation: while the robot waits for the real-time
    process's answer), or right after `submit` where there is no such moment. One thread uses it.
    """

    def __init__(self) -> None:
        self._queued: list[tuple[TopicPublisher, bytes]] = []

    def submit(self, items: list[tuple[TopicPublisher, Mapping[str, Any]]]) -> None:
        """Encode and queue messages (see the class docstring); ValueError if one is not finite JSON."""
        queued = self._queued
        for pub, msg in items:
            payload = pub.encode(msg)
            if payload is not None:
                queued.append((pub, payload))

    def flush(self) -> None:
        """Put what is queued."""
        if not self._queued:
            return
        queued, self._queued = self._queued, []
        for pub, payload in queued:
            pub.put(payload)


class UsImagePublisher:
    """Publishes B-mode frames on `us_image`: raw uint8 pixels, the metadata as a JSON attachment.

    Attachment fields: width, height (pixels), seq (frame counter), t_s (s), stamp_ns (ns),
    pixel_spacing_m ([lateral, axial] m per pixel), T_base_image (4x4 row-major, image pixel frame
    scaled by the spacing to metres -> base frame).
    """

    def __init__(
        self,
        session: zenoh.Session,
        robot: str,
        *,
        max_rate_hz: float | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ):
        self.key = bus_keys.topic_key(robot, "us_image")
        self._limiter = _limiter("us_image", max_rate_hz, clock_ns)
        self._pub = session.declare_publisher(
            self.key, encoding=zenoh.Encoding.APPLICATION_OCTET_STREAM, congestion_control=zenoh.CongestionControl.DROP
        )

    def publish(
        self,
        pixels: np.ndarray,
        *,
        t_s: float,
        seq: int,
        pixel_spacing_m: tuple[float, float],
        T_base_image: np.ndarray,
    ) -> bool:
        """Publish one (height, width) uint8 frame. False if the rate limit dropped it."""
        if not isinstance(pixels, np.ndarray) or pixels.dtype != np.uint8 or pixels.ndim != 2:
            raise ValueError("pixels: must be a 2-D uint8 array (height, width)")
        spacing = np.asarray(pixel_spacing_m, dtype=float)
        if spacing.shape != (2,) or not np.all(np.isfinite(spacing)) or np.any(spacing <= 0):
            raise ValueError("pixel_spacing_m: must be two positive finite numbers (lateral, axial), m")
        T = np.asarray(T_base_image, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError("T_base_image: must be a finite 4x4 matrix")
        if isinstance(seq, bool) or not isinstance(seq, (int, np.integer)) or seq < 0:
            raise ValueError(f"seq: must be a non-negative integer, got {seq!r}")
        meta = _stamped(
            {
                "t_s": t_s,
                "width": int(pixels.shape[1]),
                "height": int(pixels.shape[0]),
                "seq": int(seq),
                "pixel_spacing_m": spacing,
                "T_base_image": T,
            },
            "us_image",
        )
        if self._limiter is not None and not self._limiter.allow():
            return False
        self._pub.put(np.ascontiguousarray(pixels).tobytes(), attachment=encode_json(meta))
        return True

    def close(self) -> None:
        self._pub.undeclare()


def decode_us_image(payload: bytes, attachment: bytes) -> tuple[np.ndarray, dict]:
    """Pixels (height, width) uint8 and the metadata dict of one `us_image` sample."""
    meta = decode_json(attachment)
    width, height = meta.get("width"), meta.get("height")
    if not isinstance(width, int) or not isinstance(height, int) or width * height != len(payload):
        raise ValueError(f"us_image: {len(payload)} payload bytes do not match width x height {width} x {height}")
    return np.frombuffer(payload, dtype=np.uint8).reshape(height, width), meta


def decode_sample(topic: str, sample: zenoh.Sample) -> dict:
    """The message of a received sample: the JSON dict, or for us_image the metadata plus `pixels`."""
    if topic == "us_image":
        attachment = sample.attachment
        if attachment is None:
            raise ValueError("us_image: sample has no metadata attachment")
        pixels, meta = decode_us_image(sample.payload.to_bytes(), attachment.to_bytes())
        meta["pixels"] = pixels
        return meta
    return decode_json(sample.payload.to_bytes())


# ----------------------------------------------------------------------------------------------
# Liveliness and the application heartbeat


def declare_alive(session: zenoh.Session, robot: str) -> zenoh.LivelinessToken:
    """The daemon's liveliness token (`bus_keys.liveliness_key`); it vanishes when the session ends.

    Keep the returned token for the life of the daemon: dropping it undeclares it.
    """
    return session.liveliness().declare_token(bus_keys.liveliness_key(robot))


def watch_alive(session: zenoh.Session, robot: str, on_change: Callable[[bool], None]) -> zenoh.Subscriber:
    """Call `on_change(True)` when the robot's token appears (also if it already exists), False when it goes."""

    def on_sample(sample: zenoh.Sample) -> None:
        on_change(sample.kind == zenoh.SampleKind.PUT)

    return session.liveliness().declare_subscriber(bus_keys.liveliness_key(robot), on_sample, history=True)


class Heartbeat:
    """The application loop's own heartbeat: call `beat(t_s)` from the loop itself, once per iteration
    or at a fixed rate. A stuck loop stops beating even though the Zenoh session (and its liveliness
    token) stays alive. Message: {app_seq, t_s, stamp_ns}."""

    def __init__(self, session: zenoh.Session, robot: str):
        self._pub = TopicPublisher(session, robot, "heartbeat")
        self.app_seq = 0

    def beat(self, t_s: float) -> int:
        """Publish the next heartbeat; returns its app_seq."""
        self.app_seq += 1
        self._pub.publish({"app_seq": self.app_seq, "t_s": t_s})
        return self.app_seq

    def close(self) -> None:
        self._pub.close()


class HeartbeatMonitor:
    """Client-side judge of the heartbeat: alive while app_seq keeps advancing within `timeout_s`."""

    def __init__(self, timeout_s: float = 1.0, clock_ns: Callable[[], int] = time.monotonic_ns):
        if isinstance(timeout_s, bool) or not isinstance(timeout_s, (int, float)) or not timeout_s > 0:
            raise ValueError(f"timeout_s: must be a positive number of seconds, got {timeout_s!r}")
        self._timeout_ns = int(timeout_s * 1e9)
        self._clock_ns = clock_ns
        self._last_seq: int | None = None
        self._last_advance_ns: int | None = None

    def on_message(self, msg: Mapping[str, Any]) -> None:
        seq = msg.get("app_seq")
        if not isinstance(seq, int) or isinstance(seq, bool):
            raise ValueError(f"heartbeat.app_seq: must be an integer, got {seq!r}")
        if self._last_seq is None or seq != self._last_seq:  # a restarted daemon counts from 1 again
            self._last_seq = seq
            self._last_advance_ns = self._clock_ns()

    def alive(self) -> bool:
        return self._last_advance_ns is not None and self._clock_ns() - self._last_advance_ns <= self._timeout_ns


# ----------------------------------------------------------------------------------------------
# E-stop


def subscribe_estop(session: zenoh.Session, robot: str, on_estop: Callable[[dict], None]) -> zenoh.Subscriber:
    """Call `on_estop(msg)` at once, in Zenoh's receive thread, for every sample on the e-stop key.

    Any sample stops: a payload that is not a JSON object still calls `on_estop` with
    {"reason": "unreadable e-stop payload", "raw_len": n}. Exceptions of the callback are logged.
    """

    def on_sample(sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        try:
            msg = decode_json(raw)
        except ValueError:
            msg = {"reason": "unreadable e-stop payload", "raw_len": len(raw)}
        try:
            on_estop(msg)
        except Exception:  # noqa: BLE001 - the e-stop path must never die silently
            log.exception("e-stop callback failed")

    return session.declare_subscriber(bus_keys.estop_key(robot), on_sample)


def send_estop(session: zenoh.Session, robot: str, reason: str, source: str = "operator") -> None:
    """Put an e-stop request {reason, source, t_s, stamp_ns} at real-time priority (t_s: wall time, s)."""
    if not isinstance(reason, str) or not isinstance(source, str):
        raise ValueError("reason/source: must be strings")
    payload = encode_json({"reason": reason, "source": source, "t_s": time.time(), "stamp_ns": time.monotonic_ns()})
    session.put(
        bus_keys.estop_key(robot),
        payload,
        encoding=zenoh.Encoding.APPLICATION_JSON,
        congestion_control=zenoh.CongestionControl.BLOCK,
        priority=zenoh.Priority.REAL_TIME,
        express=True,
    )

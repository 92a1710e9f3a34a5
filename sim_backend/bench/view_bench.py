"""`rus bench view`: the live Foxglove bridge (`rus view`) against a running simulated session.

It starts `rus daemon --sim` (phantom C, the MCAP recorder beside it), `rus view` as a viewer of it (its own
process, as on an operator station), a WebSocket client subscribed to every channel (the `websockets`
library, subprotocol `foxglove.sdk.v1`) and a Zenoh subscriber on every stream of the robot (the source
side), then runs one whole session (or `seconds` of it) and reports per channel:
- `ws_messages`, `ws_rate_hz` (messages over the channel's first-to-last span) at the WebSocket client, and
  `source_messages`, `source_rate_hz` on the bus for the daemon's own streams;
- `latency_ms` p50 / p99 / max from publication (the message's `stamp_ns`, host monotonic ns, put by the
  daemon) to its arrival at the WebSocket client (same host, same clock), for the channels that carry
  `stamp_ns` verbatim (the `rus.*` ones; the Foxglove-typed ones are converted and carry robot time only),
  and `bus_latency_ms` from the same stamp to the arrival at the Zenoh subscriber: what the bridge and the
  WebSocket add is the difference. The daemon stamps its 100 Hz state when its session thread queues it and
  puts it in bursts (daemon.PUT_EVERY_CYCLES robot cycles), so both include that hold. The leg split:
  `to_bridge_ms` from the stamp to the bridge's Zenoh callback (the message's `log_time`, wall clock, taken
  to the monotonic clock by this process's offset between the two), `through_bridge_ms` from there to the
  WebSocket client (conversion, the SDK, the socket and this client's own scheduling);
- `log_messages`: what the recorder wrote on that channel between the first and the last message the client
  received (by log time, the wall-clock receive time both sides stamp), to compare with `ws_messages`;
and the bridge's CPU use over the measurement (`bridge_cpu_pct_of_one_core`, from /proc utime + stime, over
wall time; `bridge_cpu_pct_per_robot_time`: the same CPU over the robot time the session ran, the load at
the rates of a cell running in real time, as the simulator runs faster or slower than that);
`robot_time_per_wall_s`: how fast the simulated session ran (robot seconds per wall second, `t_s` of the
wrench stream over its arrival times); `bmode`: the B-mode frames on the bus by robot time (`t_s` of their attachments) and
by wall time, over the whole span and over the imaging stretches (frames at most `IMAGING_GAP_S` of robot
time apart: the procedure takes frames only while sweeping and tilting), the simulator's speed there, and
`seq_gaps_at_source` (captured frames the bench's Zenoh subscriber did not get, by gaps in their `seq`:
those the daemon's rate cap did not publish and those Zenoh dropped on the way to this subscriber, as
us_image goes out with congestion control DROP; `frames_in_log` and `frames_at_ws_client` are what the
recorder and the WebSocket client got of the same frames).
"""

from __future__ import annotations

import asyncio
import json
import os
import struct
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from rus_service import bus_keys

# a robot name of this run's own: on a shared host another daemon of robot "iiwa" that reaches this one's port
# (a reused free port) would otherwise answer and publish too
ROBOT = f"bench{os.getpid()}"
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
_ENDED = ("DONE", "FAULT", "IDLE")
_START_TIMEOUT_S = 300.0  # building the simulated cell on a loaded 2-CPU host takes minutes
IMAGING_GAP_S = 0.25  # robot s: consecutive B-mode frames closer than this belong to one imaging stretch
_STAMP = b'"stamp_ns":'


def _stamp_ns(data: bytes, start: int = 0) -> int | None:
    """The top-level `stamp_ns` of the JSON message in data[start:] (the daemon puts it last), read without
    decoding the message: this process measures on the same 2 cores as the bridge, so it decodes no more
    than it must."""
    at = data.rfind(_STAMP, start)
    if at < 0:
        return None
    digits = data[at + len(_STAMP) : at + len(_STAMP) + 24].split(b",", 1)[0].split(b"}", 1)[0].strip()
    return int(digits) if digits.isdigit() else None


def _clock_offset_ns() -> int:
    """Wall clock minus monotonic clock, ns (the tightest of a few reads)."""
    best = None
    for _ in range(5):
        a = time.monotonic_ns()
        wall = time.time_ns()
        b = time.monotonic_ns()
        if best is None or b - a < best[0]:
            best = (b - a, wall - (a + b) // 2)
    return best[1]


def _cpu_s(pid: int) -> float:
    """User + system CPU time of a process, s (/proc/<pid>/stat fields 14 and 15)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class _Source:
    """Counts the robot's stream samples on the bus as they arrive (the publication side); keeps the B-mode
    frames' (seq, robot t_s, arrival) and the robot time of the wrench stream."""

    def __init__(self, session, robot: str) -> None:
        self.counts: dict[str, int] = defaultdict(int)
        self.first: dict[str, int] = {}
        self.last: dict[str, int] = {}
        self.latency_ns: dict[str, list[int]] = defaultdict(list)
        self.frames: list[tuple[int, float, int]] = []  # us_image: (seq, t_s robot s, arrival ns)
        self.robot_first: tuple[float, int] | None = None  # wrench: (t_s robot s, arrival ns)
        self.robot_last: tuple[float, int] | None = None
        self.measuring = False
        self._image_key = bus_keys.topic_key(robot, "us_image")
        self._wrench_key = bus_keys.topic_key(robot, "wrench")
        self._sub = session.declare_subscriber(bus_keys.all_streams(robot), self._on_sample)

    def _on_sample(self, sample) -> None:
        if not self.measuring:
            return
        key, now = str(sample.key_expr), time.monotonic_ns()
        self.counts[key] += 1
        self.first.setdefault(key, now)
        self.last[key] = now
        if key == self._image_key:  # its attachment: seq, t_s, stamp_ns (the pixels are not looked at)
            meta = json.loads(sample.attachment.to_bytes())
            self.frames.append((int(meta["seq"]), float(meta["t_s"]), now))
            self.latency_ns[key].append(now - int(meta["stamp_ns"]))
            return
        payload = sample.payload.to_bytes()
        stamp = _stamp_ns(payload)
        if stamp is not None:
            self.latency_ns[key].append(now - stamp)
        if key == self._wrench_key:
            self.robot_last = (float(json.loads(payload)["t_s"]), now)
            self.robot_first = self.robot_first or self.robot_last

    def close(self) -> None:
        self._sub.undeclare()


async def _client(url: str, done: threading.Event, started: threading.Event, record: dict, closes: list) -> None:
    """Subscribe to every channel and record what arrives until `done`; a connection the server closes is
    noted in `closes` and opened again."""
    import websockets

    while not done.is_set():
        try:
            async with websockets.connect(url, subprotocols=SUBPROTOCOLS, max_size=None) as ws:
                await _receive(ws, done, started, record)
        except websockets.ConnectionClosed as exc:
            if not done.is_set():  # not the close of the end of the measurement
                closes.append({"t_monotonic_s": time.monotonic(), "code": exc.rcvd.code if exc.rcvd else None})


async def _receive(ws, done: threading.Event, started: threading.Event, record: dict) -> None:
    channels = {}
    while not channels:
        msg = json.loads(await ws.recv())
        if msg.get("op") == "advertise":
            channels = {c["id"]: c for c in msg["channels"]}
    subs = {i + 1: c for i, c in enumerate(channels.values())}
    await ws.send(
        json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": c["id"]} for i, c in subs.items()]})
    )
    started.set()
    closer = asyncio.create_task(_close_when(done, ws))  # no timeout per frame: this process shares the cores
    try:
        async for frame in ws:
            now = time.monotonic_ns()
            if isinstance(frame, str) or frame[0] != 1:
                continue
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            channel = subs[sub_id]
            entry = record[channel["topic"]]
            entry["times"].append(now)
            entry["log_times"].append(log_time)
            if channel["schemaName"].startswith("rus."):
                stamp = _stamp_ns(frame, 13)
                if stamp is not None:
                    entry["latency_ns"].append(now - stamp)
                    entry["stamps"].append(stamp)
                    entry["stamped_log_times"].append(log_time)
    finally:
        closer.cancel()


async def _close_when(done: threading.Event, ws) -> None:
    while not done.is_set():
        await asyncio.sleep(0.2)
    await ws.close()


def _rate(n: int, first_ns: int | None, last_ns: int | None) -> float | None:
    """Messages per s over a span of n messages from first_ns to last_ns (None below two)."""
    if n < 2 or first_ns is None or last_ns is None or last_ns <= first_ns:
        return None
    return (n - 1) / ((last_ns - first_ns) / 1e9)


def _percentiles(values_ms: np.ndarray) -> dict:
    return {
        "p50": float(np.percentile(values_ms, 50)),
        "p99": float(np.percentile(values_ms, 99)),
        "max": float(values_ms.max()),
        "n": int(values_ms.size),
    }


def _legs(latency_ns: list, stamps: list, log_times: list, offset_ns: int) -> dict:
    """The latency's two legs (ms) of messages with publication stamps `stamps` (monotonic ns), latencies
    `latency_ns` and log times `log_times` (the bridge's Zenoh callback, wall clock ns): publication -> the
    bridge (log time less the wall-minus-monotonic offset `offset_ns`) and the bridge -> the WebSocket client."""
    published = np.asarray(stamps, dtype=np.int64)
    at_bridge = np.asarray(log_times, dtype=np.int64) - offset_ns
    arrived = published + np.asarray(latency_ns, dtype=np.int64)
    return {
        "to_bridge_ms": _percentiles((at_bridge - published) / 1e6),
        "through_bridge_ms": _percentiles((arrived - at_bridge) / 1e6),
    }


def _bmode(frames: list[tuple[int, float, int]], record: dict, logged: dict[str, int]) -> dict | None:
    """The B-mode frames on the bus (source side: (seq, robot t_s, arrival monotonic ns)), see the module doc."""
    if len(frames) < 2:
        return None
    seq = np.asarray([f[0] for f in frames])
    robot = np.asarray([f[1] for f in frames])
    wall = np.asarray([f[2] for f in frames], dtype=float) / 1e9
    d_robot, d_wall = np.diff(robot), np.diff(wall)
    imaging = (d_robot > 0) & (d_robot <= IMAGING_GAP_S)
    n = int(imaging.sum())
    robot_s, wall_s = float(d_robot[imaging].sum()), float(d_wall[imaging].sum())
    ws = sum(len(e["times"]) for topic, e in record.items() if topic.endswith("/us/image"))
    in_log = sum(n for topic, n in logged.items() if topic.endswith("/us/image"))
    return {
        "frames_on_bus": len(frames),
        "frames_at_ws_client": ws,
        "frames_in_log": in_log,
        "seq_gaps_at_source": int(np.clip(np.diff(seq) - 1, 0, None).sum()),
        "span_robot_s": float(robot[-1] - robot[0]),
        "span_wall_s": float(wall[-1] - wall[0]),
        "rate_over_span_robot_hz": (len(frames) - 1) / float(robot[-1] - robot[0]),
        "rate_over_span_wall_hz": (len(frames) - 1) / float(wall[-1] - wall[0]),
        "imaging_intervals": n,
        "imaging_robot_s": robot_s,
        "imaging_wall_s": wall_s,
        "rate_imaging_robot_hz": n / robot_s if robot_s > 0 else None,
        "rate_imaging_wall_hz": n / wall_s if wall_s > 0 else None,
        "robot_time_per_wall_s_imaging": robot_s / wall_s if wall_s > 0 else None,
        "frame_interval_robot_s_p50": float(np.median(d_robot)),
    }


def _log_counts(log_dir: Path, first_ns: int, last_ns: int) -> dict[str, int]:
    from mcap.reader import make_reader

    counts: dict[str, int] = defaultdict(int)
    for path in sorted(log_dir.glob("*.mcap")):
        with open(path, "rb") as stream:
            for _, channel, message in make_reader(stream).iter_messages(
                starting_at=first_ns, ending_before=last_ns + 1
            ):
                counts[channel.topic] += 1
    return dict(counts)


def run_view_bench(
    seconds: float | None = None,
    transport: str = "inprocess",
    seed: int = 0,
    out_dir: str | Path | None = None,
    connect_timeout_s: float = 90.0,
) -> dict:
    """Run the bench (module docstring); `seconds`: measure that long (None: until the session ends)."""
    from rus_service.operator_client import client_bus_config, disconnect, pending_tool, session_start_params
    from rus_service.rpc_client import RpcError
    from sim_backend.demo import _free_port, connect_when_up, start_daemon, start_view, stop_process

    if seconds is not None and not seconds > 0:
        raise ValueError(f"seconds: must be > 0 or None (the whole session), got {seconds!r}")
    out = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix="rus-bench-view-"))
    out.mkdir(parents=True, exist_ok=True)
    endpoint, port = f"tcp/127.0.0.1:{_free_port()}", _free_port()
    log = open(out / "daemon.log", "w")
    daemon = start_daemon(out, endpoint, ROBOT, transport, False, log)
    view = client = source = None
    record: dict = defaultdict(
        lambda: {"times": [], "log_times": [], "latency_ns": [], "stamps": [], "stamped_log_times": []}
    )
    closes: list = []
    status_timeouts = 0
    try:
        client = connect_when_up(client_bus_config(ROBOT, [endpoint]), daemon, connect_timeout_s)
        source = _Source(client.session, ROBOT)
        view = start_view(out, endpoint, ROBOT, port)
        done, started = threading.Event(), threading.Event()
        ws_thread = threading.Thread(
            target=lambda: asyncio.run(_client(f"ws://127.0.0.1:{port}", done, started, record, closes)), daemon=True
        )
        ws_thread.start()
        if not started.wait(30.0):
            raise RuntimeError("the WebSocket client did not subscribe within 30 s")
        time.sleep(0.5)
        source.measuring = True
        offset0_ns = _clock_offset_ns()
        cpu0, t0 = _cpu_s(view.pid), time.monotonic()
        client.call("session.start", session_start_params("rgbd", seed=seed, random_pose=True))
        client.start_heartbeat()  # the operator keeps the session's lease (a lapsed one retracts the session)
        state, running = "IDLE", False
        while seconds is None or time.monotonic() - t0 < seconds:
            time.sleep(1.0)
            try:
                status = client.call("status")
                state = status["state"]
                if pending_tool(status):  # the tool change, confirmed at once as `rus demo` does
                    client.call("tool.confirm", {"tool": pending_tool(status)})
            except RpcError as exc:  # a daemon busy building the cell on a loaded machine answers late
                if exc.code != "TIMEOUT":
                    raise
                status_timeouts += 1
                continue
            running = running or state not in _ENDED
            if running and state in _ENDED:
                break
            if not running and time.monotonic() - t0 > _START_TIMEOUT_S:
                raise RuntimeError(f"the session did not start within {_START_TIMEOUT_S} s (state {state})")
        elapsed = time.monotonic() - t0
        cpu = _cpu_s(view.pid) - cpu0
        offset1_ns = _clock_offset_ns()
        source.measuring = False
        time.sleep(0.5)
        done.set()
        ws_thread.join(10.0)
        if state not in _ENDED:
            client.call("session.abort", {"reason": "bench done"})
    finally:
        if source is not None:
            source.close()
        if client is not None:
            disconnect(client)
        if view is not None:
            stop_process(view)
        stop_process(daemon, 120.0)
        log.close()
    all_log_times = [t for entry in record.values() for t in entry["log_times"]]
    logged = _log_counts(out / "log", min(all_log_times), max(all_log_times)) if all_log_times else {}
    offset_ns = (offset0_ns + offset1_ns) // 2
    channels = {}
    for topic, entry in sorted(record.items()):
        lat = np.asarray(entry["latency_ns"], dtype=float) / 1e6
        times = entry["times"]
        row = {
            "ws_messages": len(times),
            "ws_rate_hz": _rate(len(times), times[0], times[-1]),
            "source_messages": source.counts.get(topic),
            "source_rate_hz": _rate(source.counts.get(topic, 0), source.first.get(topic), source.last.get(topic)),
            "log_messages": logged.get(topic, 0),
        }
        if lat.size:
            row["latency_ms"] = _percentiles(lat)
            row.update(_legs(entry["latency_ns"], entry["stamps"], entry["stamped_log_times"], offset_ns))
        if source.latency_ns.get(topic):
            row["bus_latency_ms"] = _percentiles(np.asarray(source.latency_ns[topic], dtype=float) / 1e6)
        channels[topic] = row
    latencies = (
        np.concatenate([np.asarray(e["latency_ns"], dtype=float) for e in record.values()] or [np.zeros(0)]) / 1e6
    )
    merged = [[x for e in record.values() for x in e[k]] for k in ("latency_ns", "stamps", "stamped_log_times")]
    first, last = source.robot_first, source.robot_last
    robot_s = last[0] - first[0] if first is not None and last is not None and last[0] > first[0] else None
    return {
        "bench": "view",
        "transport": transport,
        "seed": seed,
        "final_state": state,
        "load_average_1min_at_end": os.getloadavg()[0],
        "cpus": os.cpu_count(),
        "status_timeouts": status_timeouts,
        "ws_connection_closes": closes,
        "measured_s": elapsed,
        "bridge_cpu_s": cpu,
        "bridge_cpu_pct_of_one_core": 100.0 * cpu / elapsed,
        "robot_time_s": robot_s,
        "robot_time_per_wall_s": robot_s / ((last[1] - first[1]) / 1e9) if robot_s else None,
        "bridge_cpu_pct_per_robot_time": 100.0 * cpu / robot_s if robot_s else None,
        "latency_ms_all": _percentiles(latencies) if latencies.size else None,
        "latency_legs_all": _legs(*merged, offset_ns) if latencies.size else None,
        "clock_offset_drift_ms": (offset1_ns - offset0_ns) / 1e6,
        "bmode": _bmode(source.frames, record, logged),
        "ws_messages_total": sum(r["ws_messages"] for r in channels.values()),
        "log_messages_total": sum(r["log_messages"] for r in channels.values()),
        "channels": channels,
        "out_dir": str(out),
    }


__all__ = ["run_view_bench"]

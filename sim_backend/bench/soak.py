"""`rus bench soak`: many sessions on one long-running daemon, and the daemon idle with a viewer subscribed.

The daemon is the real `rus_service.daemon.Daemon` in this process (its Zenoh session, RPC server, recorder
process and the simulator's session factory, `--transport inprocess` or `wire`), so that this process's
resident memory, open file descriptors and threads are the daemon's. An operator client joins it over
loopback Zenoh and runs N sessions one after another (`run_session`, the tool change confirmed; a session
that ends in FAULT is reset with `estop.reset` before the next one, as an operator would).

Per session: the outcome and whether the client got its own report (the report's operation id is the one
`session.start` answered), wall time, robot time (first to last `joints` message of the session on the
bus, s), and after the session (garbage collected, 1 s settled) RSS (MB), open file descriptors (and which
opened or closed since the last sample, by what they are: `fds_opened`, `fds_closed`), Python and OS
threads, child processes, the shared-memory segments it maps, glibc's heap (in use, free in its arenas,
mapped blocks: `heap_sample`); and the control timing of the session:
the control computation per cycle (`runner.last_compute_s`: the control core in-process, the real-time
process's own figure over the wire) as p50/p99/max in microseconds, and late cycles (computation longer
than the 1 ms cycle). In-process also `compute_cpu_*`: the same computation's CPU time on its thread
(`runner.last_compute_cpu_s`), which does not count the time the thread waited for a core or for the GIL,
so that it tells whether the computation itself grew from one session to the next on a loaded machine. The timing histogram is allocated once, before the first sample of memory.

Each session's row is also printed to stderr as one JSON line as soon as it ends.

`--idle-s S`: afterwards the daemon idles for S seconds with a viewer subscribed to every stream; RSS, fds
and threads are sampled every few seconds and the viewer's heartbeat intervals give the timing.
"""

from __future__ import annotations

import ctypes
import gc
import json
import os
import sys
import threading
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np

CYCLE_S = 1e-3
HIST_BIN_S = 1e-6  # control-timing histogram: 1 us bins up to 20 ms (the last bin: beyond)
HIST_BINS = 20_000
IDLE_SAMPLE_S = 5.0
SOAK_LEASE_TIMEOUT_S = 60.0  # config's bound


class CycleTimes:
    """A histogram of per-cycle computation times (preallocated, so that measuring allocates nothing)."""

    def __init__(self):
        self.counts = np.zeros(HIST_BINS, dtype=np.int64)
        self.late = 0
        self.max_s = 0.0

    def reset(self) -> None:
        self.counts[:] = 0
        self.late = 0
        self.max_s = 0.0

    def add(self, t_s: float) -> None:
        self.counts[min(int(t_s / HIST_BIN_S), HIST_BINS - 1)] += 1
        if t_s > CYCLE_S:
            self.late += 1
        if t_s > self.max_s:
            self.max_s = t_s

    def percentiles(self, name: str) -> dict:
        """`{name}_p50_us`, `{name}_p99_us` and `{name}_max_us` (None with no cycle)."""
        n = int(self.counts.sum())
        if n == 0:
            return {f"{name}_p50_us": None, f"{name}_p99_us": None, f"{name}_max_us": None}
        cum = np.cumsum(self.counts)

        def quantile_us(q: float) -> float:
            return float((np.searchsorted(cum, q * n) + 1) * HIST_BIN_S * 1e6)  # upper edge of the bin

        return {
            f"{name}_p50_us": quantile_us(0.5),
            f"{name}_p99_us": quantile_us(0.99),
            f"{name}_max_us": round(self.max_s * 1e6, 1),
        }

    def summary(self) -> dict:
        """The wall-time figures: cycles, `compute_*_us` and late cycles."""
        return {"cycles": int(self.counts.sum()), **self.percentiles("compute"), "late_cycles": int(self.late)}


class _TimedFactory:
    """The simulator's session factory, each session's runner measured by a runner recorder: wall time into
    `times`, CPU time (where the runner measures it: in-process) into `cpu_times`."""

    def __init__(self, inner, times: CycleTimes, cpu_times: CycleTimes):
        self._inner = inner
        self._times = times
        self._cpu_times = cpu_times

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def open(self, seed, random_pose, put_state):
        rig = self._inner.open(seed, random_pose, put_state)
        runner, times, cpu_times = rig.runner, self._times, self._cpu_times

        def record(snap, out) -> None:
            times.add(runner.last_compute_s)
            if (cpu_s := runner.last_compute_cpu_s) is not None:
                cpu_times.add(cpu_s)

        runner.recorders.append(record)
        return rig


def process_sample() -> dict:
    """This process's resources now: RSS (MB) and its file-backed or shared part (`rss_shared_mb`: mapped files,
    libraries, shared memory; the rest is anonymous memory), fds, Python and OS threads, children, /dev/shm
    segments."""
    with open("/proc/self/statm") as f:
        _, resident, shared = (int(v) * os.sysconf("SC_PAGE_SIZE") / 2**20 for v in f.read().split()[:3])
    children = 0
    try:
        children = len(Path(f"/proc/self/task/{os.getpid()}/children").read_text().split())
    except OSError:
        pass
    return {
        "rss_mb": round(resident, 1),
        "rss_shared_mb": round(shared, 1),
        "fds": len(os.listdir("/proc/self/fd")),
        "threads": threading.active_count(),
        "os_threads": len(os.listdir("/proc/self/task")),
        "children": children,
        "shm_segments": len(shm_segments_mapped()),
        **heap_sample(),
    }


class _MallInfo2(ctypes.Structure):
    _fields_ = [
        (name, ctypes.c_size_t)
        for name in (
            "arena",
            "ordblks",
            "smblks",
            "hblks",
            "hblkhd",
            "usmblks",
            "fsmblks",
            "uordblks",
            "fordblks",
            "keepcost",
        )
    ]


def mallinfo() -> _MallInfo2 | None:
    """glibc's heap statistics now (mallinfo2, bytes; None without glibc >= 2.33)."""
    try:
        mallinfo2 = ctypes.CDLL("libc.so.6").mallinfo2
    except (OSError, AttributeError):
        return None
    mallinfo2.restype = _MallInfo2
    return mallinfo2()


def heap_sample() -> dict:
    """glibc's heap now (MB; {} off glibc): in use, free in the arenas (address space the arenas keep; what of
    it is resident shows in RSS), in blocks of their own mapping."""
    m = mallinfo()
    if m is None:
        return {}
    mb = lambda n: round(n / 2**20, 1)  # noqa: E731
    return {
        "heap_in_use_mb": mb(m.uordblks + m.hblkhd),
        "heap_arena_free_mb": mb(m.fordblks),
        "heap_mapped_mb": mb(m.hblkhd),
    }


def open_descriptors() -> dict[int, str]:
    """This process's open file descriptors and what each is (`readlink`: a path, `socket:[inode]`, `pipe:[inode]`,
    `anon_inode:[eventfd]`...); one that closes while listed is left out."""
    out = {}
    for name in os.listdir("/proc/self/fd"):
        try:
            out[int(name)] = os.readlink(f"/proc/self/fd/{name}")
        except OSError:
            pass
    return out


def descriptors_changed(before: dict[int, str], after: dict[int, str]) -> dict:
    """What `after` holds open that `before` did not and the reverse (`open_descriptors`' targets, sorted)."""
    a, b = Counter(before.values()), Counter(after.values())
    return {"fds_opened": sorted((b - a).elements()), "fds_closed": sorted((a - b).elements())}


def shm_segments_mapped() -> set[str]:
    """The shared-memory segments (/dev/shm) this process has mapped."""
    with open("/proc/self/maps") as f:
        return {line.split(None, 5)[5].strip() for line in f if "/dev/shm/" in line}


def settled_sample() -> dict:
    gc.collect()
    time.sleep(1.0)
    gc.collect()
    return process_sample()


def _run_one(client, index: int, seed: int, lines: int, robot_times: list) -> dict:
    from rus_service.operator_client import SessionWatcher, session_start_params

    robot_times.clear()
    t0 = time.monotonic()
    with SessionWatcher(client, confirm_tool=True, poll_period_s=0.5) as watcher:
        op = watcher.start(session_start_params("rgbd", seed=seed, lines=lines, random_pose=True))
        outcome = watcher.follow(op)
    wall_s = time.monotonic() - t0
    report = outcome.report
    got = isinstance(report, dict) and report.get("meta", {}).get("operation_id") == op
    if outcome.state == "FAULT":
        client.call("estop.reset")  # as the operator would, before the next session
    return {
        "index": index,
        "operation_id": op,
        "state": outcome.state,
        "final_state": report.get("meta", {}).get("final_state") if isinstance(report, dict) else None,
        "reason": outcome.reason,
        "got_report": bool(got),
        "wall_s": round(wall_s, 2),
        "robot_s": round(robot_times[-1] - robot_times[0], 3) if len(robot_times) > 1 else 0.0,
    }


def _idle(client, idle_s: float) -> dict:
    """Idle with a viewer subscribed to every stream: resources every IDLE_SAMPLE_S, heartbeat intervals."""
    from rus_service import bus_keys

    beats: list[float] = []
    received = [0]
    sub = client.session.declare_subscriber(
        bus_keys.all_streams(client.robot), lambda sample: received.__setitem__(0, received[0] + 1)
    )
    hb = client.subscribe("heartbeat", lambda msg: beats.append(time.monotonic()))
    samples = [settled_sample()]
    t_end = time.monotonic() + idle_s
    while time.monotonic() < t_end:
        time.sleep(min(IDLE_SAMPLE_S, max(0.0, t_end - time.monotonic())))
        samples.append(process_sample())
    samples.append(settled_sample())
    sub.undeclare()
    del hb
    gaps = np.diff(beats) if len(beats) > 1 else np.zeros(0)
    return {
        "idle_s": idle_s,
        "samples": samples,
        "viewer_messages": received[0],
        "rss_growth_mb": round(samples[-1]["rss_mb"] - samples[0]["rss_mb"], 1),
        "fds_start_end": [samples[0]["fds"], samples[-1]["fds"]],
        "threads_start_end": [samples[0]["os_threads"], samples[-1]["os_threads"]],
        "heartbeats": len(beats),
        "heartbeat_gap_p50_ms": round(float(np.percentile(gaps, 50)) * 1e3, 1) if len(gaps) else None,
        "heartbeat_gap_p99_ms": round(float(np.percentile(gaps, 99)) * 1e3, 1) if len(gaps) else None,
        "heartbeat_gap_max_ms": round(float(gaps.max()) * 1e3, 1) if len(gaps) else None,
    }


def _summary(rows: list[dict]) -> dict:
    out = {
        "sessions": len(rows),
        "all_got_report": all(r["got_report"] for r in rows),
        "states": [r["state"] for r in rows],
    }
    if len(rows) >= 2:
        a, b = rows[1], rows[-1]
        out.update(
            {
                "rss_growth_2_to_last_mb": round(b["rss_mb"] - a["rss_mb"], 1),
                "fds_2_last": [a["fds"], b["fds"]],
                "os_threads_2_last": [a["os_threads"], b["os_threads"]],
                "shm_segments_2_last": [a["shm_segments"], b["shm_segments"]],
                **{
                    f"{name}_p99_ratio_last_to_2": (
                        round(b[f"{name}_p99_us"] / a[f"{name}_p99_us"], 3)
                        if a[f"{name}_p99_us"] and b[f"{name}_p99_us"]
                        else None
                    )
                    for name in ("compute", "compute_cpu")
                },
            }
        )
    return out


def run_soak(
    sessions: int,
    lines: int = 2,
    transport: str = "inprocess",
    idle_s: float = 0.0,
    seed: int = 0,
    phantom: str = "C",
    out_dir: str | None = None,
    recording: bool = True,
    seed_step: int = 0,
) -> dict:
    """N sessions on one daemon in this process, then an optional idle soak; the JSON document. Session i runs
    seed + i * seed_step: by default every session is the same one, so what grows from one to the next is
    growth, not a longer session (a completed session's frames against a refused one's)."""
    import tempfile

    from rus_service.config import Config
    from rus_service.daemon import Daemon
    from rus_service.operator_client import client_bus_config, connect, disconnect
    from sim_backend.demo import _free_port
    from sim_backend.sessions.factory import SimSessionFactory

    if sessions < 1 or lines < 1:
        raise ValueError("sessions and lines must be at least 1")
    if transport not in ("inprocess", "wire"):
        raise ValueError(f"transport: 'inprocess' or 'wire', got {transport!r}")
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    cfg = Config()
    cfg = replace(
        cfg,
        bus=replace(cfg.bus, listen=(endpoint,)),
        recording=replace(cfg.recording, enabled=recording),
        sim=replace(cfg.sim, transport=transport, phantom=phantom),
        # the longest lease: under load the client's heartbeat lapsed past 2 s, the session held
        # (PAUSED) and stayed so for an operator's resume that an unattended soak never sends
        auth=replace(cfg.auth, lease_timeout_s=SOAK_LEASE_TIMEOUT_S),
    )
    times, cpu_times = CycleTimes(), CycleTimes()
    out = Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix="rus-soak-"))
    daemon = Daemon(cfg, out, _TimedFactory(SimSessionFactory(cfg), times, cpu_times), insecure=True)  # loopback
    daemon.start_recorder()
    server = threading.Thread(target=daemon.serve_forever, name="soak-daemon", daemon=True)
    server.start()
    client = connect(client_bus_config(cfg.bus.robot, [endpoint]), timeout_s=30.0)
    robot_times: list[float] = []
    client.subscribe("joints", lambda msg: robot_times.append(float(msg["t_s"])))
    rows = []
    try:
        baseline = settled_sample()
        descriptors = open_descriptors()
        for i in range(sessions):
            times.reset()
            cpu_times.reset()
            row = _run_one(client, i + 1, seed + i * seed_step, lines, robot_times)
            if daemon.worker is not None:  # the session's end: its worker has released what it freed
                daemon.worker.join(timeout=120.0)
            row.update(times.summary())
            row.update(cpu_times.percentiles("compute_cpu"))
            row.update(settled_sample())
            row.update(descriptors_changed(descriptors, descriptors := open_descriptors()))
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)  # progress: one line per session
        idle = _idle(client, idle_s) if idle_s > 0 else None
    finally:
        disconnect(client)
        daemon.stop()
        server.join(timeout=180)
    return {
        "transport": transport,
        "lines": lines,
        "phantom": phantom,
        "seed": seed,
        "seed_step": seed_step,
        "out_dir": str(out),
        "baseline": baseline,
        "sessions": rows,
        "summary": _summary(rows),
        "idle": idle,
    }

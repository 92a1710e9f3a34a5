"""The robot PC on its own: `rus daemon --config` in hardware mode, in a process where the simulator and
pybullet cannot be imported (a refusing finder in a sitecustomize, so the real-time child process has it
too), against the FRI and Net F/T emulators in another process, with a template imported by
`rus template import` in its templates folder: it comes up, loads the template by name, refuses a bad one
naming the field, waits for the robot (a session is refused while the FRI session is not commanding) and
stops cleanly on SIGTERM."""

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import meshio
import numpy as np
import pytest
from test_layering import WITHOUT_SIMULATOR

from bus_testnet import free_port, wait_until
from rus_service.bus import BusConfig, open_session
from rus_service.cli import main
from rus_service.rpc_client import RpcClient, RpcError
from template_files import markup, small_template_doc, write_markups

ROOT = Path(__file__).resolve().parents[2]
ROBOT = "iiwa"
REFUSE = (
    WITHOUT_SIMULATOR.split("import rus_service")[0]
    + """
import atexit
atexit.register(lambda: print("SIMULATOR MODULES LOADED:", sorted(n for n in sys.modules
                if n.split(".")[0] in ("sim_backend", "pybullet")), file=sys.stderr, flush=True))
"""
)
EMULATORS = """
import json, sys
from sim_backend.emulators.fake_arm import IntegratorArmBackend
from sim_backend.emulators.fake_ft import ManualFTBackend
from sim_backend.emulators.fri_emulator import FriEmulator
from sim_backend.emulators.netft_emulator import NetFTEmulator

with NetFTEmulator(ManualFTBackend()) as netft, \\
        FriEmulator(IntegratorArmBackend(), ("127.0.0.1", int(sys.argv[1])), timing="realtime") as fri:
    fri.open_session()                      # the FRI application monitors; nobody starts the overlay
    fri.start()
    print(json.dumps({"rdt_port": netft.udp_port, "http_port": netft.http_port}), flush=True)
    for _ in sys.stdin:                     # each line: the counters now; the test closing stdin ends it
        print(json.dumps(fri.stats()), flush=True)
    print(json.dumps(fri.stats()), flush=True)
"""


def _import_template(folder: Path, work: Path) -> int:
    """`rus template import` of a lattice bone surface (PLY, LPS mm) and a Slicer path with corners: the
    number of bone points."""
    xs, ys = np.meshgrid(np.arange(-40.0, 40.1, 2.0), np.arange(-60.0, 60.1, 2.0))
    bone_ras_mm = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, -12.0)])
    meshio.write(work / "ribs.ply", meshio.Mesh(bone_ras_mm * [-1.0, -1.0, 1.0], []))
    corners = np.array([[-0.05, -0.08, 0.0], [0.05, -0.08, 0.0], [0.05, 0.08, 0.0], [-0.05, 0.08, 0.0]])
    write_markups(
        work / "plan.mrk.json",
        markup("Curve", "gap", [[0.03, -0.02, -0.025], [0.03, 0.02, -0.025]]),
        markup("Fiducial", "corners", corners),
    )
    assert (
        main(
            [
                "template",
                "import",
                "--bone",
                str(work / "ribs.ply"),
                "--path",
                str(work / "plan.mrk.json"),
                "--rib-pitch-mm",
                "20",
                "--target-depth-mm",
                "25",
                "--out",
                str(folder / "patient-7.json"),
            ]
        )
        == 0
    )
    return len(bone_ras_mm)


def test_the_robot_pc_daemon_starts_without_the_simulator_and_waits_for_the_robot(tmp_path, capsys):
    folder = tmp_path / "templates"
    n_bone = _import_template(folder, tmp_path)
    capsys.readouterr()
    bad = small_template_doc()
    bad["corners"][0] = [-60.0, -100.0, 0.0]
    (folder / "skewed.json").write_text(json.dumps(bad))
    (tmp_path / "site").mkdir()
    (tmp_path / "site" / "sitecustomize.py").write_text(REFUSE)

    fri_port, endpoint = free_port(), f"tcp/127.0.0.1:{free_port()}"
    emulators = subprocess.Popen(
        [sys.executable, "-c", EMULATORS, str(fri_port)],
        cwd=ROOT,
        text=True,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
    )
    daemon = None
    try:
        ports = json.loads(emulators.stdout.readline())
        config = tmp_path / "robot-pc.toml"
        config.write_text(f"""
[bus]
robot = "{ROBOT}"
listen = ["{endpoint}"]
[recording]
enabled = false
[fri]
bind_host = "127.0.0.1"
port = {fri_port}
controller_host = "127.0.0.1"
realtime_priority = 0
[ft]
host = "127.0.0.1"
rdt_port = {ports["rdt_port"]}
http_port = {ports["http_port"]}
[scan]
corners_source = "operator"
[template]
dir = "{folder}"
default = "patient-7"
""")
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path / "site"), str(ROOT)])}
        daemon = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "rus_service.cli",
                "daemon",
                "--config",
                str(config),
                "--insecure",
                "--out",
                str(tmp_path / "out"),
            ],
            cwd=ROOT,
            env=env,
            text=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        bus_port = int(endpoint.rsplit(":", 1)[1])

        def listening() -> bool:
            assert daemon.poll() is None, daemon.communicate()
            with socket.socket() as s:
                return s.connect_ex(("127.0.0.1", bus_port)) == 0

        assert wait_until(listening, timeout_s=90.0), "the daemon never listened on its bus endpoint"
        session = open_session(BusConfig(robot=ROBOT, mode="client", connect=(endpoint,)))
        try:
            client = RpcClient(session, ROBOT, default_timeout_s=2.0)

            def status():
                try:
                    return client.call("status")
                except RpcError:
                    assert daemon.poll() is None, daemon.communicate()
                    return None

            assert wait_until(lambda: status() is not None, timeout_s=30.0), "the daemon never answered"
            st = client.call("status")
            assert st["simulation"] is False and st["template"] == "patient-7" and st["state"] == "IDLE"
            assert client.call("template.load", {"name": "patient-7"})["bone_points"] == n_bone
            with pytest.raises(RpcError, match=r"skewed.json: corners: their frame is 2.5 mm") as refused:
                client.call("template.load", {"name": "skewed"})
            assert refused.value.code == "INVALID_STATE"
            assert client.call("status")["template"] == "patient-7"  # the loaded one stays
            refusals = []

            def refused_start() -> bool:
                with pytest.raises(RpcError) as refusal:
                    client.call(
                        "session.start",
                        {
                            "corners_source": "operator",
                            "corners_m": [[0.5, -0.1, 0.1], [0.6, -0.1, 0.1], [0.6, 0.1, 0.1], [0.5, 0.1, 0.1]],
                        },
                    )
                refusals.append(refusal.value)
                return "not up yet" not in str(refusal.value)

            assert wait_until(refused_start, timeout_s=60.0)
            assert refusals[-1].code == "INVALID_STATE" and "not commanding" in str(refusals[-1])  # waits for the robot
            assert client.call("status")["sessions"] == 0

            def answered() -> bool:  # the real-time process answers the controller (a loaded machine: later)
                emulators.stdin.write("stats\n")
                emulators.stdin.flush()
                return json.loads(emulators.stdout.readline()).get("answers", 0) > 0

            assert wait_until(answered, timeout_s=60.0), "the real-time process never answered the controller"
        finally:
            session.close()
        daemon.send_signal(signal.SIGTERM)
        _, err = daemon.communicate(timeout=60)
        assert daemon.returncode == 0, err
        assert "SIMULATOR MODULES LOADED: []" in err and "Traceback" not in err
        assert "commands 'sim' unavailable" in err  # the CLI left the simulator's commands out
    finally:
        if daemon is not None and daemon.poll() is None:
            daemon.kill()
            daemon.communicate()
        emulators.stdin.close()
        stats = json.loads(emulators.stdout.readline() or "{}")
        emulators.wait(timeout=30)
    assert stats.get("answers", 0) > 0, json.dumps(stats)  # the real-time process answered the controller
    assert stats["session_state"] in ("MONITORING_WAIT", "MONITORING_READY")

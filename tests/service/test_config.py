import os

import pytest

from rus_service.config import Config, ConfigError, config_from_dict, load_config


def test_defaults_are_the_papers():
    cfg = config_from_dict({})
    assert cfg == Config()
    assert cfg.scan.force_n == 3.0 and cfg.scan.speed_mm_s == 4.86 and cfg.control.max_force_n == 10.0


def test_a_file_round_trip(tmp_path):
    path = tmp_path / "rus.toml"
    path.write_text(
        '[bus]\nrobot = "bench-1"\n[control]\nmax_force_n = 8\nworkspace_min_m = [0.3, -0.3, 0.05]\n'
        '[sim]\nphantom = "A"\nseed = 4\n'
    )
    cfg = load_config(path)
    assert cfg.bus.robot == "bench-1" and cfg.control.max_force_n == 8.0
    assert cfg.control.workspace_min_m == (0.3, -0.3, 0.05) and cfg.sim.seed == 4
    assert cfg.sim.transport == "wire"
    assert config_from_dict({"sim": {"lockstep": False, "transport": "inprocess"}}).sim.lockstep is False


@pytest.mark.parametrize(
    "data, field",
    [
        ({"controll": {}}, "controll"),
        ({"control": {"max_forse_n": 3}}, "control.max_forse_n"),
        ({"control": {"max_force_n": "ten"}}, "control.max_force_n"),
        ({"control": {"max_force_n": 100.0}}, "control.max_force_n"),
        ({"fri": {"version": "3.0"}}, "fri.version"),
        ({"fri": {"port": 0}}, "fri.port"),
        ({"grabber": {"buffers": 8}}, "grabber.buffers"),
        ({"sim": {"random_pose": 1}}, "sim.random_pose"),
        ({"sim": {"transport": "udp"}}, "sim.transport"),
        ({"sim": {"rt_busy_poll": "yes"}}, "sim.rt_busy_poll"),
        ({"rgbd": {"kind": "realsense"}}, "rgbd.kind"),
        ({"rgbd": {"kind": "azure_kinect"}}, "rgbd.T_base_camera"),  # a camera needs its calibrated pose
        (
            {
                "rgbd": {
                    "kind": "azure_kinect",
                    "T_base_camera": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 1], [0, 0, 0, 1]],
                }
            },
            "rgbd.T_base_camera",
        ),  # a reflection
        ({"rgbd": {"T_base_camera": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]}}, "rgbd.T_base_camera"),
        ({"sim": {"lockstep": False}}, "sim.lockstep"),  # wall-clock simulation: in-process only
        ({"fri": {"busy_poll": True}}, "fri.busy_poll"),  # spinning under SCHED_FIFO gets throttled
        ({"fri": {"realtime_priority": 100}}, "fri.realtime_priority"),
        ({"control": {"workspace_min_m": [0.0, 0.0]}}, "control.workspace_min_m"),
        ({"control": {"workspace_min_m": [1.0, 0.0, 0.0]}}, "control.workspace_min_m"),
        ({"scan": {"corners_source": "camera"}}, "scan.corners_source"),
        ({"scan": {"respiration_compensation": "off"}}, "scan.respiration_compensation"),
        ({"scan": {"respiration_patch_mm": 5.0}}, "scan.respiration_patch_mm"),
        ({"bus": "peer"}, "bus"),
        ({"bus": {"robto": "x"}}, "bus.robto"),
        ({"publish": {"image_rate_hz": 500.0}}, "publish.image_rate_hz"),
        ({"publish": {"state_rate_hz": 30.0}}, "publish.state_rate_hz"),  # 33.3 cycles: not a whole number
    ],
)
def test_a_wrong_key_or_value_names_it(data, field):
    with pytest.raises(ConfigError, match=field.replace("[", r"\[").replace(".", r"\.")):
        config_from_dict(data)


def test_missing_and_broken_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "absent.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[bus\nrobot=")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_the_robot_pcs_real_time_process_comes_from_the_config():
    from rus_service.hardware_session import rt_config_from

    koni = {"controller_host": "192.170.10.2"}
    cfg = config_from_dict(
        {
            "fri": {"version": "1.16", "port": 30201, "busy_poll": True, "realtime_priority": 0, **koni},
            "ft": {"host": "10.0.0.3", "rdt_port": 49153},
            "control": {"max_force_n": 8.0},
        }
    )
    rt = rt_config_from(cfg)
    assert (rt.fri_version, rt.fri_port, rt.fri_busy_poll, rt.realtime_priority) == ("1.16", 30201, True, None)
    assert (rt.ft_host, rt.ft_rdt_port, rt.limits.max_force_n, rt.robot_timeout_s) == ("10.0.0.3", 49153, 8.0, None)
    assert (rt.fri_controller_host, rt.fri_controller_port) == ("192.170.10.2", None)
    assert rt_config_from(config_from_dict({"fri": koni})).realtime_priority == 80
    with pytest.raises(ValueError, match="ft.kind"):
        rt_config_from(config_from_dict({"ft": {"kind": "serial"}}))
    with pytest.raises(ValueError, match="fri.controller_host"):  # the FRI client's source filter is required
        rt_config_from(Config())


@pytest.mark.parametrize(
    "argv",
    [
        ["demo", "--out", "unused", "--transport", "inprocess", "--rt-busy-poll"],
        ["daemon", "--sim", "--transport", "inprocess", "--rt-busy-poll"],
        ["daemon", "--config", "robot-pc.toml", "--rt-busy-poll"],
    ],
)
def test_busy_polling_outside_a_wire_simulation_is_refused_before_anything_starts(argv, tmp_path, monkeypatch, capsys):
    from rus_service.cli import main

    monkeypatch.chdir(tmp_path)
    (tmp_path / "robot-pc.toml").write_text("")
    assert main(argv) == 2
    assert "--rt-busy-poll" in capsys.readouterr().err
    assert [p.name for p in tmp_path.iterdir()] == ["robot-pc.toml"]


@pytest.mark.parametrize(
    "argv, cpus, expected",
    [
        (["demo", "--out", "d"], 2, ("wire", True)),  # the main job: over the wire, spinning
        (["demo", "--out", "d"], 1, ("wire", False)),  # one CPU: the loop must sleep
        (["demo", "--out", "d", "--no-rt-busy-poll"], 2, ("wire", False)),
        (["demo", "--out", "d", "--transport", "inprocess"], 2, ("inprocess", False)),
    ],
)
def test_the_demo_runs_over_the_wire_and_spins_where_the_loop_can_have_a_cpu(argv, cpus, expected, monkeypatch):
    import sim_backend.demo
    from rus_service.cli import main

    ran = []
    monkeypatch.setattr(
        sim_backend.demo,
        "run_demo",
        lambda out, seed, transport, rt_busy_poll, fidelity, view_port: ran.append((transport, rt_busy_poll)) or 0,
    )
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(cpus)))
    assert main(argv) == 0
    assert ran == [expected]


# --- unsafe values: each refused, naming the key (hypothesis over config_from_dict) -----------------------

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from rus_service.config import TOOL_TIP_REACH_M  # noqa: E402


def _unsafe():
    """(config dict with one unsafe value or combination, the key its refusal must name)."""
    retract = st.one_of(st.floats(-1.0, 0.0049), st.floats(0.1001, 10.0)).map(
        lambda v: ({"control": {"retract_distance_m": v}}, "control.retract_distance_m")
    )
    watchdog = st.tuples(
        st.sampled_from(["target_timeout_s", "heartbeat_timeout_s"]),
        st.one_of(st.floats(-1e9, 0.00099), st.floats(1.0001, 1e9)),
    ).map(lambda kv: ({"control": {kv[0]: kv[1]}}, f"control.{kv[0]}"))
    fri_timeout = st.one_of(st.floats(1.0001, 1e9), st.floats(-1.0, 0.00099)).map(
        lambda v: ({"fri": {"receive_timeout_s": v}}, "fri.receive_timeout_s")
    )
    # a box whose max corner reaches beyond the tool tip's reach (the min corner stays the default)
    far_max = (
        st.tuples(st.floats(0.95, 5.0), st.floats(0.45, 5.0), st.floats(0.85, 5.0))
        .filter(lambda p: (p[0] ** 2 + p[1] ** 2 + (p[2] - 0.34) ** 2) ** 0.5 > TOOL_TIP_REACH_M)
        .map(lambda p: ({"control": {"workspace_max_m": list(p)}}, "control.workspace_max_m"))
    )
    far_min = (
        st.tuples(st.floats(-5.0, -0.6), st.floats(-5.0, -0.4), st.floats(-5.0, -0.1))
        .filter(lambda p: (p[0] ** 2 + p[1] ** 2 + (p[2] - 0.34) ** 2) ** 0.5 > TOOL_TIP_REACH_M + 0.5)
        .map(lambda p: ({"control": {"workspace_min_m": list(p)}}, "control.workspace_min_m"))
    )
    # the force trip not above the set-point + the 2 N margin
    force = (
        st.tuples(st.floats(0.5, 10.0), st.floats(0.5, 30.0))
        .filter(lambda fl: fl[1] < fl[0] + 2.0)
        .map(lambda fl: ({"scan": {"force_n": fl[0]}, "control": {"max_force_n": fl[1]}}, "control.max_force_n"))
    )
    speed = st.one_of(st.floats(-1.0, 0.0049), st.floats(0.1001, 5.0)).map(
        lambda v: ({"control": {"retract_speed_m_s": v}}, "control.retract_speed_m_s")
    )
    # a hold without end, or none at all; the heartbeat-loss hold longer than any pause may last
    pause = st.one_of(st.floats(-1e9, 0.999), st.floats(300.001, 1e9)).map(
        lambda v: ({"control": {"pause_timeout_s": v}}, "control.pause_timeout_s")
    )
    hold_past_pause = (
        st.tuples(st.floats(1.0, 299.0), st.floats(0.001, 300.0))
        .filter(lambda ph: ph[0] + ph[1] <= 300.0)
        .map(
            lambda ph: (
                {"control": {"pause_timeout_s": ph[0]}, "auth": {"hold_timeout_s": ph[0] + ph[1]}},
                "auth.hold_timeout_s",
            )
        )
    )
    return st.one_of(retract, watchdog, fri_timeout, far_max, far_min, force, speed, pause, hold_past_pause)


@settings(max_examples=300, deadline=None)
@given(_unsafe())
def test_unsafe_values_are_refused_naming_the_key(case):
    data, key = case
    with pytest.raises(ConfigError) as err:
        config_from_dict(data)
    assert str(err.value).startswith(f"{key}:"), str(err.value)


def test_the_defaults_and_a_box_within_reach_are_accepted():
    cfg = config_from_dict(
        {
            "control": {
                "workspace_min_m": [0.3, -0.3, 0.05],
                "workspace_max_m": [0.8, 0.3, 0.6],
                "max_force_n": 5.0,
                "retract_distance_m": 0.02,
            },
            "scan": {"force_n": 3.0},
        }
    )
    assert cfg.control.retract_distance_m == 0.02
    assert cfg.control.pause_timeout_s == 60.0  # every pause ends, after a minute by default
    cfg = config_from_dict({"control": {"pause_timeout_s": 10.0}, "auth": {"hold_timeout_s": 10.0}})
    assert (cfg.control.pause_timeout_s, cfg.auth.hold_timeout_s) == (10.0, 10.0)

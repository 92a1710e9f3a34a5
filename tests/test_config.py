import pytest

from rus_service.config import Config, ConfigError, config_from_dict, load_config


def test_defaults_are_the_papers():
    cfg = config_from_dict({})
    assert cfg == Config()
    assert cfg.scan.force_n == 3.0 and cfg.scan.speed_mm_s == 4.86 and cfg.control.max_force_n == 10.0


def test_a_file_round_trip(tmp_path):
    path = tmp_path / "rus.toml"
    path.write_text('[bus]\nrobot = "bench-1"\n[control]\nmax_force_n = 8\nworkspace_min_m = [0.3, -0.3, 0.05]\n'
                    '[sim]\nphantom = "A"\nseed = 4\n')
    cfg = load_config(path)
    assert cfg.bus.robot == "bench-1" and cfg.control.max_force_n == 8.0
    assert cfg.control.workspace_min_m == (0.3, -0.3, 0.05) and cfg.sim.seed == 4


@pytest.mark.parametrize("data, field", [
    ({"controll": {}}, "controll"),
    ({"control": {"max_forse_n": 3}}, "control.max_forse_n"),
    ({"control": {"max_force_n": "ten"}}, "control.max_force_n"),
    ({"control": {"max_force_n": 100.0}}, "control.max_force_n"),
    ({"fri": {"version": "3.0"}}, "fri.version"),
    ({"fri": {"port": 0}}, "fri.port"),
    ({"grabber": {"buffers": 8}}, "grabber.buffers"),
    ({"sim": {"random_pose": 1}}, "sim.random_pose"),
    ({"control": {"workspace_min_m": [0.0, 0.0]}}, "control.workspace_min_m"),
    ({"control": {"workspace_min_m": [1.0, 0.0, 0.0]}}, "control.workspace_min_m"),
    ({"scan": {"corners_source": "camera"}}, "scan.corners_source"),
    ({"bus": "peer"}, "bus"),
    ({"bus": {"robto": "x"}}, "bus.robto"),
    ({"publish": {"image_rate_hz": 500.0}}, "publish.image_rate_hz"),
])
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

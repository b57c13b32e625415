import pytest

from companion.config import ServiceConfig, load_config, parse_config
from companion.errors import ConfigError


def test_defaults_work_without_a_file():
    cfg = parse_config("")
    assert cfg == ServiceConfig(base_dir=".")
    assert cfg.safety.abort_action == "rtl"


def test_full_file(tmp_path):
    p = tmp_path / "drone.toml"
    p.write_text(
        '[drone]\nid = "d7"\nmission = "m.toml"\n'
        '[autopilot]\nurl = "tcp:127.0.0.1:5760"\nbackend = "mavsdk"\nheartbeat_timeout = 2.0\n'
        '[bus]\nport = 1884\nmission = "m1"\n'
        '[safety]\nabort_action = "land"\n'
    )
    cfg = load_config(p)
    assert cfg.drone.id == "d7"
    assert cfg.autopilot.heartbeat_timeout == 2.0 and cfg.autopilot.backend == "mavsdk"
    assert cfg.bus.port == 1884 and cfg.bus.prefix == "swarm/m1"
    assert cfg.path(cfg.drone.mission) == tmp_path / "m.toml"


@pytest.mark.parametrize(
    "text,message",
    [
        ("[drone]\nid = 3\n", "drone.id: must be str"),
        ("[safety]\nabort_action = \"explode\"\n", "safety.abort_action: must be one of rtl, land, hold"),
        ("[planner]\ntick_s = -1\n", "planner.tick_s: must be > 0"),
        ("[nonsense]\n", "unknown section [nonsense]"),
        ("[bus]\nhots = \"x\"\n", "bus: unknown option(s) hots"),
        ("[autopilot]\nsigning_key = \"abc\"\n", "[autopilot]: "),
        ("[autopilot]\nurl = \"carrier-pigeon:1\"\n", "[autopilot]: "),
        ("[drone\n", "not valid TOML"),
        ("[camera]\nwidth = true\n", "camera.width: must be int"),
    ],
)
def test_bad_files_name_the_field(text, message):
    with pytest.raises(ConfigError, match=None) as err:
        parse_config(text, label="drone.toml")
    assert message in str(err.value)
    assert str(err.value).startswith("drone.toml: ")
    assert "\n" not in str(err.value)


def test_missing_file_is_a_usage_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot read config"):
        load_config(tmp_path / "nope.toml")

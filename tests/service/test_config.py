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
        ("[drone]\nid = 3\n", "drone.id: must be a string, got int 3"),
        ('[drone]\nid = "operator"\n', "drone.id: 'operator' is reserved"),
        ('[drone]\nid = "a/b"\n', "drone.id: 'a/b' must match"),
        (
            '[safety]\nabort_action = "explode"\n',
            "safety.abort_action: must be one of rtl, land, hold",
        ),
        ("[safety]\nlow_battery_pct = 100\n", "safety.low_battery_pct: must be < 100, got 100"),
        ("[planner]\ntick_s = -1\n", "planner.tick_s: must be > 0"),
        ('[planner]\nsurvey = "no"\n', "planner.survey: must be true or false, got a string 'no'"),
        (
            "[nonsense]\n",
            "nonsense: unknown key (allowed: drone, autopilot, bus, camera, perception, planner, safety)",
        ),
        ("bus = 3\n", "bus: must be a table, got int"),
        ('[bus]\nhots = "x"\n', "bus.hots: unknown key (allowed: host, port,"),
        ('[autopilot]\nsigning_key = "abc"\n', "autopilot.signing_key: "),
        ('[autopilot]\nurl = "carrier-pigeon:1"\n', "autopilot.url: "),
        ('[autopilot]\nurl = ""\n', "autopilot.url: must not be empty"),
        ('[autopilot]\nbackend = "grpc"\n', "autopilot.backend: must be one of pymavlink, mavsdk"),
        ("[drone\n", "not valid TOML"),
        ("[camera]\nwidth = true\n", "camera.width: must be an integer, got a boolean True"),
        ("[camera]\nhfov_deg = inf\n", "camera.hfov_deg: must be finite, got inf"),
        # issue 17's list: accepted before, refused now
        (
            '[autopilot]\naccept_unsigned = "false"\n',
            "autopilot.accept_unsigned: must be true or false, got a string 'false'",
        ),
        ("[autopilot]\ntlog = 2\n", "autopilot.tlog: must be a string, got int 2"),
        (
            "[autopilot]\ntarget_system = 999\n",
            "autopilot.target_system: must be an integer in 1..255, got 999",
        ),
        (
            "[autopilot]\nheartbeat_timeout = nan\n",
            "autopilot.heartbeat_timeout: must be finite, got nan",
        ),
        (
            "[autopilot]\ncommand_retries = 1.5\n",
            "autopilot.command_retries: must be an integer, got float 1.5",
        ),
        ('[bus]\nhost = ""\n', "bus.host: must not be empty"),
        ("[bus]\nhost = 5\n", "bus.host: must be a string, got int 5"),
        ("[bus]\nkeepalive_s = -5\n", "bus.keepalive_s: must be an integer in 1..65535, got -5"),
        ("[bus]\nport = 1883.5\n", "bus.port: must be an integer, got float 1883.5"),
        ("[bus]\nport = 70000\n", "bus.port: must be an integer in 1..65535, got 70000"),
        (
            '[bus]\ntls_ca = "missing-ca.pem"\n',
            "bus.tls_ca: missing-ca.pem: cannot read (No such file",
        ),
        ("[bus]\nstale_timeout_s = inf\n", "bus.stale_timeout_s: must be finite, got inf"),
        ("[bus]\nsummary_k = 2.5\n", "bus.summary_k: must be an integer, got float 2.5"),
        ('[bus]\npersist_state = "false"\n', "bus.persist_state: must be true or false"),
        ("[planner]\ntick_s = nan\n", "planner.tick_s: must be finite, got nan"),
        ("[safety]\nbus_timeout_s = inf\n", "safety.bus_timeout_s: must be finite, got inf"),
        ("[safety]\npeer_stale_s = nan\n", "safety.peer_stale_s: must be finite, got nan"),
        ("[drone]\n" + "x = " + "[" * 100_000 + "]" * 100_000 + "\n", "nested more than"),
    ],
)
def test_bad_files_name_the_field(text, message):
    with pytest.raises(ConfigError, match=None) as err:
        parse_config(text, label="drone.toml")
    assert message in str(err.value)
    assert str(err.value).startswith("drone.toml: ")
    assert "\n" not in str(err.value)


def test_missing_file_is_a_usage_error(tmp_path):
    with pytest.raises(ConfigError, match=r"/nope.toml: cannot read \(No such file"):
        load_config(tmp_path / "nope.toml")


def test_config_files_are_bounded_regular_utf8_files(tmp_path):
    import os

    (tmp_path / "latin1.toml").write_bytes(b'[drone]\nid = "caf\xe9"\n')
    with pytest.raises(ConfigError, match=r"latin1.toml: is not UTF-8 text \(byte 17"):
        load_config(tmp_path / "latin1.toml")
    os.mkfifo(tmp_path / "fifo.toml")
    with pytest.raises(ConfigError, match="fifo.toml: is a FIFO, not a regular file"):
        load_config(tmp_path / "fifo.toml")  # refused at once, not waited on
    with pytest.raises(ConfigError, match="is a device, not a regular file"):
        load_config("/dev/zero")


def test_files_the_config_names_resolve_against_its_folder(tmp_path):
    (tmp_path / "ca.pem").write_text("not checked here, only that it is a file\n")
    (tmp_path / "drone.toml").write_text('[bus]\ntls_ca = "ca.pem"\n')
    cfg = load_config(tmp_path / "drone.toml")
    assert cfg.bus.tls_ca == str(tmp_path / "ca.pem")


def test_a_field_is_validated_by_its_declaration_alone():
    """A plain typed field added to a section is checked by its type: no parser change."""
    import dataclasses

    from companion.config import SafetySection

    for f in dataclasses.fields(SafetySection):
        if f.type in ("float", float):
            with pytest.raises(ConfigError, match=f"safety.{f.name}: must be finite"):
                parse_config(f"[safety]\n{f.name} = nan\n")
        elif f.type in ("int", int):
            with pytest.raises(ConfigError, match=f"safety.{f.name}: must be an integer"):
                parse_config(f"[safety]\n{f.name} = 2.5\n")
        elif f.type in ("bool", bool):
            with pytest.raises(ConfigError, match=f"safety.{f.name}: must be true or false"):
                parse_config(f'[safety]\n{f.name} = "false"\n')
    with pytest.raises(ConfigError, match="safety.bus_timeout_s: must be > 0"):
        SafetySection(bus_timeout_s=0)  # direct construction is checked too


def test_tls_ca_is_resolved_and_bus_config_checked_when_built_directly():
    from companion.bus import BusConfig

    with pytest.raises(ConfigError, match="^bus.host: must not be empty"):
        BusConfig(host="")
    with pytest.raises(ConfigError, match="^bus.summary_k: must be an integer"):
        BusConfig(summary_k=2.5)

"""Issue 17's bad-input list, through the real CLI: every case is one line on stderr and
exit status 2 (no traceback, no hang, no unbounded read), and what `mission-file check`
accepts is exactly what `mission start` and `run` accept (issue 14 items 7, 8, 12)."""

from __future__ import annotations

import asyncio
import json
import os
import time
from pathlib import Path

import pytest

from swarm_companion.cli import main

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "missions" / "amatrice.toml"

RING = "[[42.6284998, 13.2880809], [42.6284998, 13.2905191], [42.6303002, 13.2905191], [42.6303002, 13.2880809]]"


def mission_text(
    area: str = f"polygon = {RING}", cell: float = 20.0, drones: str = 'id = "a"', extra: str = ""
) -> str:
    return (
        f'[mission]\nid = "t"\n\n[area]\n{area}\n\n[grid]\ncell_size = {cell}\n{extra}\n'
        f"[[drones]]\n{drones}\n"
    )


def bad(capsys, *argv: str, match: str = "", logs: bool = False) -> str:
    """Run the CLI; assert exit 2 with one line on stderr (containing ``match``); with
    ``logs``, log records (timestamped lines) may come before it."""
    t0 = time.monotonic()
    rc = main(list(argv))
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip() and not (logs and ln[:4].isdigit())]
    assert rc == 2, (rc, err)
    assert len(lines) == 1 and lines[0].startswith("swarm-companion: error: "), err
    assert "Traceback" not in err
    assert match in lines[0], lines[0]
    assert time.monotonic() - t0 < 30, "bad input must be refused at once"
    return lines[0]


def write(tmp_path: Path, name: str, text: str | bytes) -> Path:
    p = tmp_path / name
    if isinstance(text, bytes):
        p.write_bytes(text)
    else:
        p.write_text(text, encoding="utf-8")
    return p


# -- tracebacks before ------------------------------------------------------------------


def test_deeply_nested_geojson_is_one_line(tmp_path, capsys):
    write(tmp_path, "deep.geojson", "[" * 100_000 + "]" * 100_000)
    m = write(tmp_path, "m.toml", mission_text('file = "deep.geojson"'))
    bad(
        capsys,
        "mission-file",
        "check",
        str(m),
        match="m.toml: area.file: deep.geojson: GeoJSON: nested more than 64 levels",
    )
    inline = write(tmp_path, "i.toml", mission_text("geojson = '" + "[" * 100_000 + "'"))
    bad(
        capsys,
        "mission-file",
        "check",
        str(inline),
        match="i.toml: area.geojson: GeoJSON: nested more than",
    )
    toml = write(
        tmp_path, "t.toml", mission_text() + "[sim]\nx = " + "[" * 100_000 + "]" * 100_000 + "\n"
    )
    bad(capsys, "mission-file", "check", str(toml), match="t.toml: nested more than")


def test_non_utf8_mission_and_config(tmp_path, capsys):
    m = write(
        tmp_path,
        "m.toml",
        mission_text().replace('id = "t"', 'id = "t"\ndescription = "caf\xe9"').encode("latin-1"),
    )
    bad(capsys, "mission-file", "check", str(m), match="m.toml: is not UTF-8 text")
    c = write(tmp_path, "drone.toml", b'[drone]\nid = "caf\xe9"\n')
    bad(capsys, "run", "--config", str(c), match="drone.toml: is not UTF-8 text")
    write(tmp_path, "a.geojson", b'{"type": "Polygon", "name": "\xff"}')
    m2 = write(tmp_path, "m2.toml", mission_text('file = "a.geojson"'))
    bad(
        capsys,
        "mission-file",
        "check",
        str(m2),
        match="m2.toml: area.file: a.geojson: is not UTF-8 text",
    )


def test_mission_start_dev_zero_is_not_read(capsys):
    bad(capsys, "mission", "start", "/dev/zero", match="/dev/zero: is a device, not a regular file")
    bad(capsys, "mission-file", "check", "/dev/zero", match="is a device")
    bad(capsys, "run", "--mission", "/dev/zero", match="is a device")


def test_area_file_symlink_to_dev_zero_and_fifo(tmp_path, capsys):
    os.symlink("/dev/zero", tmp_path / "zero.geojson")
    m = write(tmp_path, "m.toml", mission_text('file = "zero.geojson"'))
    bad(
        capsys,
        "mission-file",
        "check",
        str(m),
        match="m.toml: area.file: zero.geojson: is a device, not a regular file",
    )
    os.mkfifo(tmp_path / "fifo.geojson")
    m = write(tmp_path, "f.toml", mission_text('file = "fifo.geojson"'))
    bad(
        capsys, "mission-file", "check", str(m), match="f.toml: area.file: fifo.geojson: is a FIFO"
    )  # no hang
    os.mkfifo(tmp_path / "mission-fifo.toml")
    bad(capsys, "mission", "start", str(tmp_path / "mission-fifo.toml"), match="is a FIFO")


def test_reserved_drone_id(tmp_path, capsys):
    m = write(tmp_path, "m.toml", mission_text(drones='id = "operator"'))
    bad(
        capsys,
        "mission-file",
        "check",
        str(m),
        match="m.toml: drones[0].id: 'operator' is reserved",
    )


def strip_polygon(length_m: float, width_m: float) -> str:
    dlat = width_m / 111_320.0
    dlon = length_m / 111_320.0
    return f"polygon = [[0.0, 0.0], [0.0, {dlon}], [{dlat}, {dlon}], [{dlat}, 0.0]]"


def test_grids_the_bus_cannot_carry(tmp_path, capsys):
    huge = write(
        tmp_path, "huge.toml", mission_text(strip_polygon(2000, 2000), cell=1.0)
    )  # 4 M cells
    bad(
        capsys,
        "mission-file",
        "check",
        str(huge),
        match="cells is more than 1000000; use larger cells",
    )
    strip = write(
        tmp_path, "strip.toml", mission_text(strip_polygon(96_112, 1.0), cell=1.0)
    )  # 1 x 96,112
    bad(
        capsys,
        "mission-file",
        "check",
        str(strip),
        match="strip.toml: grid: 1 x 96113 cells: at most 65534 cells a side",
    )
    bad(capsys, "mission", "start", str(strip), match="at most 65534")


def test_digest_blocks_use_the_drones_summary_k(tmp_path, capsys):
    """300 x 300 cells fit the default digest (k = 4) but not k = 1: check --config and
    run agree, with the same message."""
    m = write(tmp_path, "m.toml", mission_text(strip_polygon(3000, 3000), cell=10.0))
    cfg = write(tmp_path, "drone.toml", '[drone]\nid = "a"\n[bus]\nsummary_k = 1\n')
    assert main(["mission-file", "check", str(m)]) == 0
    capsys.readouterr()
    one = bad(capsys, "mission-file", "check", str(m), "--config", str(cfg), match="digest blocks")
    two = bad(capsys, "run", "--config", str(cfg), "--mission", str(m), match="digest blocks")
    assert one == two


def test_target_system_out_of_range(tmp_path, capsys):
    c = write(tmp_path, "drone.toml", "[autopilot]\ntarget_system = 999\n")
    bad(
        capsys,
        "run",
        "--config",
        str(c),
        match="drone.toml: autopilot.target_system: must be an integer in 1..255, got 999",
    )


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--speedup", "nan"], "--speedup: must be finite, got nan"),
        (["--cell-size", "inf"], "--cell-size: must be finite, got inf"),
        (["--camera-fps", "0"], "--camera-fps: must be > 0, got 0"),
        (["--out", "/proc/x"], "--out: /proc/x: cannot create the output folder"),
        (["--policy", "bogus"], "unknown policy 'bogus'"),
    ],
)
def test_sim_arguments(capsys, argv, match):
    bad(capsys, "sim", *argv, match=match)


def test_operator_empty_host(capsys):
    bad(capsys, "mission", "abort", "--host", "", match="bus.host: must not be empty")
    bad(capsys, "mission", "status", "--wait", "nan", match="--wait: must be finite")


# -- accepted before, refused now ---------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (
            '[autopilot]\naccept_unsigned = "false"\n',
            "autopilot.accept_unsigned: must be true or false, got a string 'false'",
        ),
        ("[autopilot]\ntlog = 2\n", "autopilot.tlog: must be a string, got int 2"),
        ('[bus]\nhost = ""\n', "bus.host: must not be empty"),
        ("[bus]\nhost = 5\n", "bus.host: must be a string, got int 5"),
        ("[bus]\nkeepalive_s = -5\n", "bus.keepalive_s: must be an integer in 1..65535, got -5"),
        ("[bus]\nport = 1883.5\n", "bus.port: must be an integer, got float 1883.5"),
        (
            '[bus]\ntls_ca = "no-such-ca.pem"\n',
            "bus.tls_ca: no-such-ca.pem: cannot read (No such file or directory)",
        ),
        ("[planner]\ntick_s = nan\n", "planner.tick_s: must be finite, got nan"),
        ("[planner]\ntick_s = inf\n", "planner.tick_s: must be finite, got inf"),
        ("[safety]\nbus_timeout_s = nan\n", "safety.bus_timeout_s: must be finite, got nan"),
        ("[safety]\npeer_stale_s = inf\n", "safety.peer_stale_s: must be finite, got inf"),
        ("[bus]\nstale_timeout_s = nan\n", "bus.stale_timeout_s: must be finite, got nan"),
        (
            "[autopilot]\nheartbeat_timeout = inf\n",
            "autopilot.heartbeat_timeout: must be finite, got inf",
        ),
        ("[bus]\nsummary_k = 2.5\n", "bus.summary_k: must be an integer, got float 2.5"),
    ],
)
def test_config_values_refused(tmp_path, capsys, text, match):
    c = write(tmp_path, "drone.toml", text)
    bad(capsys, "run", "--config", str(c), match=f"drone.toml: {match}")
    if text.startswith("[bus]"):  # the operator reads the same [bus] table with the same rules
        bad(capsys, "mission", "status", "--config", str(c), match=f"drone.toml: {match}")


def test_tls_files_resolve_against_the_config(tmp_path, capsys):
    write(tmp_path, "ca.pem", "x")
    c = write(tmp_path, "drone.toml", '[bus]\ntls_ca = "ca.pem"\n')
    from companion.config import load_config

    assert load_config(c).bus.tls_ca == str(tmp_path / "ca.pem")
    os.mkfifo(tmp_path / "fifo.pem")
    c2 = write(tmp_path, "d2.toml", '[bus]\ntls_ca = "fifo.pem"\n')
    bad(capsys, "run", "--config", str(c2), match="d2.toml: bus.tls_ca: fifo.pem: is a FIFO")


# -- check, start and run accept the same missions ----------------------------------------


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        ("[altitudes]\ncover = 6000\n", "altitudes.cover: must be <= 5000, got 6000"),
        (
            "[altitudes]\ncover = 4990\ntransit = 4995\nlayer_spacing = 10\n",
            "drones[1].transit_altitude: 5005 m is above the 5000 m the autopilot link sends",
        ),
        ("[speeds]\ncover = 50\n", "speeds.cover: must be <= 20, got 50"),
        ("[speeds]\ntransit = nan\n", "speeds.transit: must be finite, got nan"),
        (
            '[[drones]]\nid = "b"\nsysid = 999\n',
            "drones[1].sysid: must be an integer in 1..255, got 999",
        ),
    ],
)
def test_missions_the_link_refuses_fail_check_start_and_run(tmp_path, capsys, extra, match):
    text = mission_text(drones='id = "a"\n\n[[drones]]\nid = "a2"') + "\n" + extra
    if "drones[1].sysid" in match:
        text = mission_text(drones='id = "a"') + "\n" + extra
    m = write(tmp_path, "m.toml", text)
    line = bad(capsys, "mission-file", "check", str(m), match=f"m.toml: {match}")
    assert bad(capsys, "mission", "start", str(m)) == line
    assert bad(capsys, "run", "--drone-id", "a", "--mission", str(m)) == line


def test_mission_start_sends_the_self_contained_copy_from_anywhere(monkeypatch, tmp_path, capsys):
    """`mission start examples/missions/amatrice.toml` from the repository root (docs):
    area.file resolves against the mission's folder; the swarm gets the inlined copy."""
    import companion.bus

    sent: list[str] = []

    class FakeOperator:
        refused = None
        last_error = None

        def __init__(self, cfg):
            pass

        async def __aenter__(self):
            return self

        async def __aexit__(self, *exc):
            return None

        async def wait_connected(self, timeout):
            return True

        latest: dict = {}  # no drone answers: the CLI says who confirmed (nobody)

        class clock:
            @staticmethod
            def now():
                return 0.0

        async def start(self, text, drones="", start_in=None):
            from companion.bus.operator import StartSent

            sent.append(text)
            return StartSent(stamp_us=1, start_at_us=0)

    monkeypatch.setattr(companion.bus, "OperatorClient", FakeOperator)
    monkeypatch.setattr("swarm_companion.commands.mission.CONFIRM_S", 0.0)
    monkeypatch.chdir(ROOT)
    assert main(["mission", "start", "examples/missions/amatrice.toml"]) == 0
    monkeypatch.chdir(tmp_path)
    assert main(["mission", "start", str(EXAMPLE)]) == 0
    assert len(sent) == 2 and sent[0] == sent[1]
    assert "amatrice.geojson" not in sent[0] and "geojson" in sent[0]
    from geo.mission import loads_mission

    assert loads_mission(sent[0], base_dir=tmp_path, files=False).grid().shape == (10, 10)
    capsys.readouterr()
    bad(capsys, "mission", "start", str(EXAMPLE), "--drone", "nobody", match="no drone 'nobody'")


# -- a mission over the bus -----------------------------------------------------------------


@pytest.mark.parametrize("target", ["fifo", "/dev/zero", "amatrice"])
def test_bus_mission_never_touches_local_files(tmp_path, target):
    from companion.config import ServiceConfig, load_mission_for
    from companion.errors import ConfigError

    if target == "fifo":
        os.mkfifo(tmp_path / "area.geojson")
        ref = str(tmp_path / "area.geojson")
    elif target == "amatrice":
        ref = str(EXAMPLE.parent / "amatrice.geojson")  # a perfectly good file: still refused
    else:
        ref = target
    text = mission_text(f"file = {json.dumps(ref)}", drones='id = "d1"')
    t0 = time.monotonic()
    with pytest.raises(ConfigError, match="operator mission: area.file: .*must be self-contained"):
        load_mission_for(ServiceConfig(), text=text, source="operator mission", files=False)
    assert time.monotonic() - t0 < 1.0


def test_service_start_parses_bus_missions_off_the_loop_and_refuses_file_references(
    tmp_path, caplog
):
    from companion.config import ServiceConfig
    from companion.errors import ConfigError
    from companion.service import Companion

    os.mkfifo(tmp_path / "area.geojson")
    text = mission_text(f"file = {json.dumps(str(tmp_path / 'area.geojson'))}", drones='id = "d1"')

    async def go():
        comp = Companion(ServiceConfig())
        with pytest.raises(ConfigError, match="must be self-contained"):
            await asyncio.wait_for(comp._start(text), 5)
        assert comp.mission is None

    asyncio.run(go())


def test_bus_mission_size_is_bounded():
    from geo.errors import MissionFileError
    from geo.mission import loads_mission

    with pytest.raises(MissionFileError, match="is more than 1048576 bytes"):
        loads_mission(mission_text() + "# " + "x" * (1 << 20) + "\n", files=False)


# -- a broker that refuses the credentials ---------------------------------------------------


def test_broker_refusing_credentials_is_one_clear_error(tmp_path, capsys):
    from tests.brokers import Mosquitto, have_mosquitto

    if not have_mosquitto():
        pytest.skip("mosquitto not installed")
    with Mosquitto(tmp_path, passwords={"operator": "right"}) as mq:
        c = write(
            tmp_path,
            "op.toml",
            f'[bus]\nport = {mq.port}\nusername = "operator"\n'
            'password = "wrong"\nconnect_timeout_s = 20.0\n',
        )
        # one refusal, not retried until connect_timeout_s (that would say "not confirmed")
        bad(
            capsys,
            "mission",
            "abort",
            "--config",
            str(c),
            match="refused the connection ([code:135] Not authorized)",
            logs=True,
        )

"""Replay of a sim run folder: the tlog reader (against pymavlink's encoder, MAVLink 1 and
2, a damaged record) and the timeline from mission.toml, tlogs and companion logs."""

from __future__ import annotations

import json

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from swarm_companion.errors import UsageError
from swarm_companion.web.replay import load_run, read_tlog
from tests.web.conftest import small_mission

MISSION = small_mission("replay-test", ["d1"])


class _Buf:
    def __init__(self) -> None:
        self.data = b""

    def write(self, b: bytes) -> None:
        self.data += b


def frame(sysid: int, msg, v1: bool = False) -> bytes:
    link = mav.MAVLink(_Buf(), srcSystem=sysid, srcComponent=1)
    if v1:
        link.WIRE_PROTOCOL_VERSION = "1.0"
    return msg.pack(link, force_mavlink1=v1)


def record(t: float, data: bytes) -> bytes:
    return int(t * 1e6).to_bytes(8, "big") + data


def write_tlog(path) -> None:
    guided = 4  # ArduCopter GUIDED
    recs = [
        record(100.0, frame(1, mav.MAVLink_heartbeat_message(2, 3, 0, guided, 4, 3))),
        record(100.1, frame(255, mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))),  # the GCS
        record(100.2, frame(1, mav.MAVLink_global_position_int_message(1, 426285000, 132897000, 0, 30000, 0, 0, 0, 9000))),
        record(100.3, b"\x00garbage\xfd\x01"),  # a damaged record: skipped
        record(100.5, frame(1, mav.MAVLink_global_position_int_message(2, 426286000, 132898000, 0, 31000, 0, 0, 0, 65535), v1=True)),
        record(100.6, frame(1, mav.MAVLink_sys_status_message(0, 0, 0, 0, 12000, 0, 87, 0, 0, 0, 0, 0, 0))),
        record(100.7, frame(2, mav.MAVLink_global_position_int_message(3, 0, 0, 0, 0, 0, 0, 0, 0))),  # another vehicle
    ]  # fmt: skip
    path.write_bytes(b"".join(recs))


def test_tlog_reader_keeps_this_vehicles_position_mode_and_battery(tmp_path):
    write_tlog(tmp_path / "vehicle_1.tlog")
    out = read_tlog(tmp_path / "vehicle_1.tlog", 1)
    assert out["track"] == [
        [100.2, 42.6285, 13.2897, 30.0, 90.0],
        [100.5, 42.6286, 13.2898, 31.0, None],
    ]
    assert out["modes"] == [[100.0, "GUIDED"]]
    assert out["battery"] == [[100.6, 87]]


def test_run_folder_becomes_a_timeline(tmp_path):
    (tmp_path / "mission.toml").write_text(MISSION)
    (tmp_path / "tlogs").mkdir()
    write_tlog(tmp_path / "tlogs" / "vehicle_1.tlog")
    (tmp_path / "logs").mkdir()
    events = [
        {"ts": 100.05, "msg": "mission state", "drone": "d1", "from": "idle", "to": "cover"},
        {"ts": 100.4, "msg": "point found", "drone": "d1", "cell": [1, 2], "confidence": 0.8},
        {"ts": 100.6, "msg": "point visited", "drone": "d1", "cell": [1, 2]},
        {"ts": 100.8, "msg": "mission state", "drone": "d1", "from": "cover", "to": "landed"},
    ]
    (tmp_path / "logs" / "d1.jsonl").write_text(
        "\n".join(json.dumps(e) for e in events) + "\nnot json\n"
    )
    run = load_run(tmp_path)
    assert run["mission"]["id"] == "replay-test" and run["mission"]["drones"] == ["d1"]
    d1 = run["drones"]["d1"]
    assert [s for _, s in d1["states"]] == ["cover", "landed"] and len(d1["track"]) == 2
    assert run["points"] == [{"cell": [1, 2], "by": "d1", "t": 100.4, "conf": 0.8}]
    assert run["visits"] == [{"cell": [1, 2], "by": "d1", "t": 100.6}]
    assert run["t0"] == 100.05 and run["t1"] == 100.8
    assert [e["level"] for e in run["log"]] == ["info", "find", "visit", "info"]


def test_not_a_run_folder_is_one_clear_error(tmp_path):
    with pytest.raises(UsageError, match="not a sim run folder"):
        load_run(tmp_path)
    (tmp_path / "mission.toml").write_text("[mission\n")
    with pytest.raises(UsageError, match="--replay"):
        load_run(tmp_path)

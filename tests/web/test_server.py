"""The web view's server without a browser: binding rule, token, read-only, request
checks, and the bus side (a real Mosquitto: signed frames in, signed commands out)."""

from __future__ import annotations

import asyncio
import json
import math

import aiomqtt
import pytest

from companion.bus import BusConfig
from companion.bus.clock import HybridClock
from companion.bus.codec import Command, Kind, Records, Status
from companion.bus.security import OPERATOR, Rejected, Sealer, Verifier
from companion.bus.shared_map import PointInfo, VisitInfo
from companion.bus.sync import command_topic, drone_topic
from swarm_companion.cli import main
from swarm_companion.errors import UsageError
from swarm_companion.web.server import READ_ONLY, WebServer, check_binding, parse_listen
from tests.web.conftest import small_mission

TOKEN = "correct-horse-battery"


async def request(port, method="GET", path="/api/config", body=None, headers=None, raw=None):
    """(status, JSON or text) of one raw HTTP request (we choose every header)."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    data = raw if raw is not None else b"" if body is None else json.dumps(body).encode()
    head = {"Host": f"127.0.0.1:{port}", "Content-Length": str(len(data))}
    if body is not None:
        head["Content-Type"] = "application/json"
    head.update(headers or {})
    lines = [f"{method} {path} HTTP/1.1"] + [f"{k}: {v}" for k, v in head.items() if v is not None]
    writer.write(("\r\n".join(lines) + "\r\n\r\n").encode() + data)
    raw = await asyncio.wait_for(reader.read(), 10)
    writer.close()
    status = int(raw.split(b" ", 2)[1])
    payload = raw.split(b"\r\n\r\n", 1)[1]
    try:
        return status, json.loads(payload)
    except ValueError:
        return status, payload.decode(errors="replace")


@pytest.fixture
async def server(request_params=None):
    srv = await WebServer("127.0.0.1", 0).start()
    yield srv
    await srv.close()


def test_binding_rule():
    check_binding("127.0.0.1", "")
    check_binding("::1", "")
    check_binding("localhost", "")
    with pytest.raises(UsageError, match="needs a token"):
        check_binding("0.0.0.0", "")
    with pytest.raises(UsageError, match="needs a token"):
        check_binding("192.168.1.20", "")
    with pytest.raises(UsageError, match="at least 12"):
        check_binding("0.0.0.0", "short")
    check_binding("0.0.0.0", TOKEN)
    assert parse_listen("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_listen(":9000") == ("127.0.0.1", 9000)
    with pytest.raises(UsageError, match="HOST:PORT"):
        parse_listen("127.0.0.1:http")


def test_cli_refuses_open_binding_without_token(capsys, monkeypatch):
    monkeypatch.delenv("SWARM_OPERATOR_TOKEN", raising=False)
    assert main(["operator", "--web", "--listen", "0.0.0.0:0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "needs a token" in err
    assert main(["operator"]) == 2
    assert "needs --web" in capsys.readouterr().err


async def test_token_refused_and_accepted():
    srv = await WebServer("127.0.0.1", 0, token=TOKEN).start()
    try:
        assert (await request(srv.port))[0] == 401
        assert (await request(srv.port, path="/api/config?token=wrong-token-xyz"))[0] == 401
        assert (await request(srv.port, path="/api/stream"))[0] == 401
        assert (await request(srv.port, path="/"))[0] == 200  # the page holds no data
        status, doc = await request(srv.port, path=f"/api/config?token={TOKEN}")
        assert status == 200 and doc["mode"] == "live" and doc["control"] is False
        bearer = {"Authorization": f"Bearer {TOKEN}"}
        assert (await request(srv.port, headers=bearer))[0] == 200
        # with a token the Host header may be anything (the server was told to be reachable)
        assert (await request(srv.port, headers=bearer | {"Host": "ops.example:80"}))[0] == 200
        assert srv.counters["unauthorized"] == 3
    finally:
        await srv.close()


async def test_read_only_refuses_start_and_abort(server):
    for path, body in (("/api/abort", {"action": "rtl"}), ("/api/start", {"mission": "x"})):
        status, doc = await request(server.port, "POST", path, body)
        assert status == 403 and doc["error"] == READ_ONLY
    assert server.counters["read_only"] == 2 and server.counters["commands"] == 0


async def test_page_and_assets_are_served_and_nothing_else(server):
    status, text = await request(server.port, path="/")
    assert status == 200 and '<canvas id="map"' in text and "/static/app.js" in text
    for name in ("app.js", "style.css"):
        assert (await request(server.port, path=f"/static/{name}"))[0] == 200
    assert (await request(server.port, path="/static/../server.py"))[0] == 404
    assert (await request(server.port, path="/api/replay"))[0] == 404


async def test_dns_rebinding_and_cross_origin_requests_are_refused(server):
    status, doc = await request(server.port, headers={"Host": "evil.example:8765"})
    assert status == 403 and "loopback Host" in doc["error"]
    origin = {"Origin": "http://evil.example"}
    status, doc = await request(server.port, "POST", "/api/check", {"mission": "x"}, origin)
    assert status == 403 and "cross-origin" in doc["error"]


async def test_bad_requests_are_counted_and_dropped(server):
    reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
    writer.write(b"NONSENSE\r\n\r\n")
    assert b" 400 " in await reader.read()
    json_type = {"Content-Type": "application/json"}
    status, doc = await request(server.port, "POST", "/api/check", None, json_type, b"hello")
    assert status == 400 and "not valid JSON" in doc["error"]
    status, doc = await request(server.port, "POST", "/api/check", None, None, b"{}")
    assert status == 415
    status, doc = await request(
        server.port, "POST", "/api/check", None, {"Content-Length": str(10**7)}
    )
    assert status == 413
    status, doc = await request(server.port, "POST", "/api/check", {"mission": "[[[ nope"})
    assert status == 400 and "\n" not in doc["error"] and "mission file" in doc["error"]
    assert server.counters["bad"] >= 3
    assert (await request(server.port))[0] == 200  # still serving


def test_mission_check_explains_a_bad_mission_in_one_line(tmp_path):
    srv = WebServer("127.0.0.1", 0)
    from swarm_companion.web.server import HttpError

    with pytest.raises(HttpError) as exc:
        srv._mission({"mission": "[mission]\nid = 'x'\n", "name": "broken.toml"})
    assert exc.value.status == 400 and "broken.toml" in str(exc.value)
    assert "\n" not in str(exc.value)


# ---- the bus side: a real broker ---------------------------------------------------------
MISSION = small_mission("web-test", ["d1", "d2"])


async def publish(port: int, topic: str, frame: bytes, retain: bool = False) -> None:
    async with aiomqtt.Client("127.0.0.1", port) as c:
        await c.publish(topic, frame, qos=1, retain=retain)


async def until(cond, timeout: float = 10.0) -> None:
    for _ in range(int(timeout / 0.05)):
        if cond():
            return
        await asyncio.sleep(0.05)
    raise AssertionError("condition not met in time")


async def test_drone_frames_reach_the_view_and_forgeries_do_not(mosquitto_fixture):
    cfg = BusConfig(port=mosquitto_fixture.port, mission="webview1")
    srv = await WebServer("127.0.0.1", 0).start()
    try:
        await srv.attach(cfg)
        assert await srv.op.wait_connected(10)
        drone = Sealer("d1", cfg.keys(), cfg.prefix, HybridClock())
        st = Status(
            "cover:cover", "GUIDED", (1, 2), 80.0, 0.2, 1, 0, (2, 2), 42.6285, 13.2897, 30.0, 90.0
        )
        await publish(
            cfg.port, drone_topic(cfg.prefix, "d1", "status"), drone.seal(Kind.STATUS, st)
        )
        rec = Records([((2, 2), PointInfo(0.9, "d1", 1.0))], [((2, 2), VisitInfo("d1", 2.0))])
        await publish(
            cfg.port, drone_topic(cfg.prefix, "d1", "events"), drone.seal(Kind.EVENTS, rec)
        )
        # a forged point: signed with the wrong key
        forger = Sealer(
            "d2", BusConfig(secret="not-the-swarm-secret-at-all").keys(), cfg.prefix, HybridClock()
        )
        fake = Records([((3, 3), PointInfo(1.0, "d2", 1.0))], [])
        await publish(
            cfg.port, drone_topic(cfg.prefix, "d2", "events"), forger.seal(Kind.EVENTS, fake)
        )
        await until(lambda: (2, 2) in srv.view.visited and srv.op.counters.received >= 3)
        assert srv.view.found[(2, 2)] == {"by": "d1", "t": 1.0, "conf": 0.9}
        assert (3, 3) not in srv.view.found
        assert srv.op.counters.rejected.get("unauthenticated", 0) == 1
        d1 = srv.view.init()["drones"][0]
        assert d1["id"] == "d1" and d1["heading"] == 90.0 and d1["target"] == [2, 2]
        assert math.isclose(d1["lat"], 42.6285)
        # the page's stream: an init, then frames at the server's rate
        reader, writer = await asyncio.open_connection("127.0.0.1", srv.port)
        writer.write(f"GET /api/stream HTTP/1.1\r\nHost: 127.0.0.1:{srv.port}\r\n\r\n".encode())
        seen = b""
        while seen.count(b"event: frame") < 2:
            seen += await asyncio.wait_for(reader.read(65536), 5)
        writer.close()
        init = json.loads(seen.split(b"event: init\ndata: ", 1)[1].split(b"\n", 1)[0])
        assert init["points"][0]["cell"] == [2, 2] and init["points"][0]["visited_by"] == "d1"
    finally:
        await srv.close()


async def test_control_sends_signed_commands_and_bad_missions_send_nothing(
    mosquitto_fixture, tmp_path
):
    cfg = BusConfig(port=mosquitto_fixture.port, mission="webview2")
    heard: list[Command] = []
    verifier = Verifier(cfg.keys(), cfg.prefix, HybridClock())

    async def drone_side() -> None:
        async with aiomqtt.Client("127.0.0.1", cfg.port) as c:
            await c.subscribe(command_topic(cfg.prefix), qos=1)
            ready.set()
            async for msg in c.messages:
                try:
                    _, body = verifier.open(msg.payload, OPERATOR, (Kind.COMMAND,))
                except Rejected:
                    continue
                heard.append(body)

    ready = asyncio.Event()
    task = asyncio.create_task(drone_side())
    srv = await WebServer("127.0.0.1", 0, control=True).start()
    try:
        await ready.wait()
        await srv.attach(cfg)
        status, doc = await request(
            srv.port, "POST", "/api/start", {"mission": "[mission\nid=", "name": "bad.toml"}
        )
        assert status == 400 and "bad.toml" in doc["error"] and "\n" not in doc["error"]
        status, doc = await request(srv.port, "POST", "/api/abort", {"action": "explode"})
        assert status == 400 and "rtl" in doc["error"]
        status, doc = await request(
            srv.port, "POST", "/api/check", {"mission": MISSION, "name": "m.toml"}
        )
        assert status == 200 and doc["summary"]["drones"] == ["d1", "d2"], doc
        status, doc = await request(
            srv.port, "POST", "/api/abort", {"action": "land", "drone": "d2"}
        )
        assert status == 200, doc
        await until(lambda: heard)
        assert heard == [Command("abort", abort_action="land", target="d2")]
        status, doc = await request(srv.port, "POST", "/api/start", {"mission": MISSION})
        assert status == 200, doc
        await until(lambda: len(heard) == 2)
        assert heard[1].action == "start" and "web-test" in heard[1].mission
        assert srv.counters["commands"] == 2
        assert srv.view.geometry["id"] == "web-test"  # the page now draws the started mission
    finally:
        await srv.close()
        task.cancel()

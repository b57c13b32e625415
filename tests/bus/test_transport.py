"""PeerBus and OperatorClient against a real Mosquitto on loopback."""

from __future__ import annotations

import aiomqtt
import pytest

from companion.bus import OperatorClient, PeerBus, SharedMap
from companion.bus.codec import Kind, State
from companion.bus.security import Keyring, Sealer
from companion.bus.transport import Connection
from companion.errors import ConfigError

pytestmark = pytest.mark.timeout(60)
DRONES = ("d1", "d2", "d3")


async def start_swarm(make_cfg, **kw):
    cfg = make_cfg(**kw)
    maps = {d: SharedMap(16, 16, owner=d) for d in DRONES}
    buses = {d: PeerBus(cfg, d, maps[d]) for d in DRONES}
    for i, d in enumerate(DRONES):
        maps[d].set_agent(d, (i, i))
        await buses[d].__aenter__()
    for b in buses.values():
        assert await b.wait_connected(5)
    return cfg, maps, buses


async def stop_swarm(buses):
    for b in buses.values():
        await b.close()


def same_maps(maps):
    ref = maps["d1"].content()[1:]
    return all(m.content()[1:] == ref for m in maps.values())


async def test_round_trip_and_convergence(make_cfg, until):
    cfg, maps, buses = await start_swarm(make_cfg)
    try:
        maps["d1"].add_point((5, 5), 0.9, "d1")
        await buses["d1"].publish_state((1, 1), target=(5, 5))
        await until(lambda: (5, 5) in maps["d3"].found, 5, "point at d3")
        maps["d2"].mark_visited((5, 5), "d2")
        await buses["d2"].publish_state((5, 5))
        await until(lambda: all((5, 5) in m.visited for m in maps.values()), 5, "visit everywhere")
        await until(lambda: all(len(m.agents) == 3 for m in maps.values()), 5, "all agents known")
        assert maps["d3"].agents["d1"].target == (5, 5)
        assert maps["d3"].unvisited() == set()
        assert same_maps(maps)
        for b in buses.values():
            assert b.counters.dropped == 0
    finally:
        await stop_swarm(buses)


async def test_forged_and_replayed_payloads_rejected_on_open_broker(make_cfg, until, mosquitto):
    cfg, maps, buses = await start_swarm(make_cfg)
    try:
        topic = f"{cfg.prefix}/drones/d2/state"
        forger = Sealer("d2", Keyring.generate(["d2"]), cfg.prefix, maps["d1"].clock)
        genuine = Sealer("d2", cfg.keys(), cfg.prefix, maps["d2"].clock)
        real = genuine.seal(Kind.STATE, State((9, 9)))
        async with aiomqtt.Client("127.0.0.1", mosquitto.port) as attacker:
            await attacker.publish(topic, forger.seal(Kind.STATE, State((15, 15))), qos=1)
            await attacker.publish(topic, real, qos=1)
            await attacker.publish(topic, real, qos=1)  # replay
            await attacker.publish(topic, b"\x01\x02garbage", qos=1)
            await attacker.publish(topic, b"\x01" * 100_000, qos=1)
        c = buses["d1"].counters
        await until(
            lambda: (
                c.rejected["unauthenticated"] >= 1
                and c.rejected["replayed"] >= 1
                and c.rejected["malformed"] + c.rejected["truncated"] >= 1
                and c.rejected["oversized"] >= 1
            ),
            5,
            "rejections",
        )
        assert maps["d1"].agents["d2"].cell != (15, 15)  # the forgery never merged
    finally:
        await stop_swarm(buses)


async def test_commands_and_status(make_cfg, until):
    cfg, maps, buses = await start_swarm(make_cfg)
    got: dict[str, list] = {d: [] for d in DRONES}

    async def collect(d):
        async for cmd in buses[d].commands():
            got[d].append(cmd)

    import asyncio

    tasks = [asyncio.create_task(collect(d)) for d in DRONES]
    try:
        async with OperatorClient(cfg) as op:
            assert await op.wait_connected(5)
            mission = 'name = "quake"\n[area]\npolygon = [[47.0, 8.0], [47.1, 8.0], [47.1, 8.1]]\n'
            await op.start(mission)
            await until(lambda: all(got[d] for d in DRONES), 5, "start everywhere")
            assert got["d3"][0].action == "start" and got["d3"][0].mission == mission
            await op.abort("land", drones="d2")
            await until(lambda: len(got["d2"]) == 2, 5, "abort at d2")
            assert got["d2"][1].abort_action == "land" and len(got["d1"]) == 1
            with pytest.raises(ConfigError):
                await op.abort("explode")
            with pytest.raises(ConfigError):
                await op.start("this is = = not toml")
            with pytest.raises(ConfigError):
                await op.start("x = '" + "a" * 70_000 + "'")
            await buses["d1"].publish_status(
                state="surveying",
                mode="GUIDED",
                cell=(1, 1),
                battery_pct=76.5,
                link_age_s=0.2,
                found=3,
                visited=1,
            )
            report = await asyncio.wait_for(anext(aiter(op.status())), 5)
            assert report.drone == "d1" and report.status.state == "surveying"
            assert report.status.cell == (1, 1) and report.status.battery_pct == pytest.approx(76.5)
            await until(lambda: op.online.get("d2") is True, 5, "presence")
    finally:
        await stop_swarm(buses)
        for t in tasks:
            await asyncio.wait_for(t, 5)  # commands() ends when the bus closes


async def test_forged_command_is_ignored(make_cfg, until, mosquitto):
    cfg, maps, buses = await start_swarm(make_cfg)
    try:
        fake_op = Sealer("operator", Keyring.generate([]), cfg.prefix, maps["d1"].clock)
        from companion.bus.codec import Command

        async with aiomqtt.Client("127.0.0.1", mosquitto.port) as attacker:
            await attacker.publish(
                f"{cfg.prefix}/ops/command",
                fake_op.seal(Kind.COMMAND, Command("abort", abort_action="land")),
                qos=1,
            )
        await until(lambda: buses["d1"].counters.rejected["unauthenticated"] >= 1, 5, "rejection")
        assert buses["d1"]._commands.empty()
    finally:
        await stop_swarm(buses)


async def test_last_will_marks_peer_stale_and_releases_target(make_cfg, until):
    cfg, maps, buses = await start_swarm(make_cfg, keepalive_s=1)
    try:
        await buses["d3"].publish_state((4, 4), target=(8, 8))
        await until(lambda: maps["d1"].claimed_targets().get("d3") == (8, 8), 5, "claim seen")
        # kill d3's socket without a goodbye: the broker publishes its will
        import socket

        buses["d3"]._closing = True  # and do not come back
        buses["d3"]._client._client.socket().shutdown(socket.SHUT_RDWR)
        await until(lambda: "d3" not in maps["d1"].claimed_targets(), 10, "target released")
        assert "d3" in maps["d1"].stale_ids
    finally:
        await stop_swarm(buses)


async def test_silent_peer_goes_stale_by_timeout(make_cfg, until):
    cfg, maps, buses = await start_swarm(make_cfg, stale_timeout_s=1.0)
    try:
        await buses["d2"].publish_state((2, 2), target=(3, 3))
        await until(lambda: "d2" in maps["d1"].claimed_targets(), 5, "claim")
        # d2 falls silent: no goodbye, and a clean MQTT disconnect, so no last will either
        buses["d2"]._closing = True
        buses["d2"]._task.cancel()
        await until(lambda: "d2" in maps["d1"].stale_ids, 5, "stale by timeout")
        assert "d2" not in maps["d1"].claimed_targets()
        assert "d3" not in maps["d1"].stale_ids  # the live peer keeps heart-beating
    finally:
        await stop_swarm(buses)


async def test_broker_restart_reconnect_and_converge(make_cfg, until, tmp_path):
    from tests.brokers import Mosquitto

    with Mosquitto(tmp_path) as mq:
        cfg, maps, buses = await start_swarm(make_cfg, port=mq.port)
        try:
            maps["d1"].add_point((1, 9), 0.8, "d1")
            await buses["d1"].publish_state()
            await until(lambda: all((1, 9) in m.found for m in maps.values()), 5, "before restart")
            mq.stop()
            await until(
                lambda: not any(b.connected.is_set() for b in buses.values()), 10, "all down"
            )
            # news made while the broker is down
            maps["d2"].add_point((7, 7), 0.6, "d2")
            maps["d3"].mark_visited((1, 9), "d3")
            assert await buses["d2"].publish_state() == 0  # nothing could go out
            assert maps["d2"].pending() == 1  # ...and the delta is kept
            mq.start()
            for b in buses.values():
                assert await b.wait_connected(10)
            await until(
                lambda: (
                    same_maps(maps) and (7, 7) in maps["d1"].found and (1, 9) in maps["d1"].visited
                ),
                10,
                "converged after restart",
            )
            assert all(b.connects >= 2 for b in buses.values())
        finally:
            await stop_swarm(buses)


def test_backoff_grows_and_is_capped(make_cfg):
    cfg = make_cfg(reconnect_min_s=0.1, reconnect_max_s=2.0)
    c = Connection(cfg, "x")
    delays = [c.backoff(n) for n in range(10)]
    assert 0.05 <= delays[0] <= 0.1
    assert all(d <= 2.0 for d in delays) and delays[-1] >= 1.0
    assert len({round(c.backoff(3), 6) for _ in range(10)}) > 1  # jittered


async def test_late_joiner_gets_positions_and_points(make_cfg, until):
    cfg = make_cfg()
    maps = {d: SharedMap(16, 16, owner=d) for d in DRONES}
    early = {d: PeerBus(cfg, d, maps[d]) for d in ("d1", "d2")}
    for i, (d, b) in enumerate(early.items()):
        maps[d].set_agent(d, (i, 0), target=(9, 9) if d == "d1" else None)
        for c in range(4):
            maps[d].add_point((c, 8 + i), 0.6, d)
        await b.__aenter__()
        assert await b.wait_connected(5)
    maps["d2"].mark_visited((0, 8), "d2")
    for b in early.values():
        await b.publish_state()
    await until(lambda: maps["d1"].content()[1:] == maps["d2"].content()[1:], 5, "early pair")
    late = PeerBus(cfg, "d3", maps["d3"])
    maps["d3"].set_agent("d3", (15, 15))
    await late.__aenter__()
    try:
        # positions from the retained states, points and visits from the repairs
        await until(
            lambda: (
                {"d1", "d2"} <= set(maps["d3"].agents)
                and maps["d3"].content()[1:] == maps["d1"].content()[1:]
            ),
            5,
            "late joiner",
        )
        assert maps["d3"].claimed_targets() == {"d1": (9, 9)}
        assert late.counters.dropped == late.counters.rejected["duplicates"], (
            late.counters.as_dict()
        )
    finally:
        for b in [late, *early.values()]:
            await b.close()


async def test_status_stream_ends_when_the_operator_closes(make_cfg):
    import asyncio

    op = OperatorClient(make_cfg())
    reports = []

    async def read():
        async for r in op.status():
            reports.append(r)

    task = asyncio.create_task(read())
    assert await op.wait_connected(5)
    await op.close()
    await asyncio.wait_for(task, 5)
    assert reports == []

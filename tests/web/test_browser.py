"""The operator's page in a real headless Chromium (Debian's `chromium`, over the DevTools
protocol) against a real simulation: mock autopilots over MAVLink, a broker, one companion
process per drone. The page loads, drones move on the map, points appear and get visited,
a malformed mission file chosen in the page shows one clear error and sends nothing, the
abort button brings every drone home (checked on the autopilots), and the finished run
replays on the same page. Screenshots: $WEB_TEST_ARTEFACTS, else the test's tmp folder."""

from __future__ import annotations

import asyncio
import json
import time

import pytest

from geo.mission import loads_mission
from sitl_harness.sim import SimOptions, Simulation
from swarm_companion.web.replay import load_run
from swarm_companion.web.server import WebServer, WebThread
from tests.web.cdp import Browser

pytestmark = [pytest.mark.slow, pytest.mark.timeout(420)]

ERROR = (
    "(() => { const e = document.getElementById('error'); return !e.hidden && e.textContent; })()"
)
NOTICE = (
    "(() => { const e = document.getElementById('notice'); return !e.hidden && e.textContent; })()"
)


async def until(cond, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.1)


async def test_live_sim_page_shows_the_swarm_refuses_bad_input_and_aborts(
    tmp_path, artefacts, chromium
):
    web = WebThread(WebServer("127.0.0.1", 0, control=True)).start()
    srv = web.server

    def on_bus(cfg, text):
        web.attach(cfg, loads_mission(text, source="sim mission", files=False))

    out = tmp_path / "run"
    opts = SimOptions(
        drones=2,
        grid=10,
        damaged=10,
        seed=7,
        perception=False,
        policy="insertion",
        speedup=4.0,
        out=str(out),
        timeout_s=240.0,
        plot=False,
        on_bus=on_bus,
    )
    sim = Simulation(opts)
    flight = asyncio.create_task(sim.run())
    try:
        async with Browser() as page:
            await page.goto(srv.url)
            await page.wait_for("swarmView.mission && swarmView.mission.rows === 10", 120, "map")
            await page.wait_for(
                "swarmView.drones.filter(d => d.lat != null).length === 2", 120, "drones"
            )
            assert await page.eval("document.getElementById('mode-badge').textContent") == (
                "control enabled"
            )
            await page.screenshot(artefacts / "1-loaded.png")
            # bad input: a malformed mission file chosen in the page
            bad = tmp_path / "broken.toml"
            bad.write_text('[mission]\nid = "x"\n[area\npolygon = 3\n')
            await page.set_files("#mission-file", [str(bad)])
            sent = srv.counters["commands"]
            await page.click("#start")
            error = await page.wait_for(ERROR, 10, "the error")
            assert "broken.toml" in error and "\n" not in error, error
            assert await page.eval("document.getElementById('modal').hidden")
            assert srv.counters["commands"] == sent  # nothing sent ...
            assert await page.eval("swarmView.mission.id") == "sim-7"  # ... nothing changed
            await page.screenshot(artefacts / "2-bad-mission.png")
            # the browser logs the refused check (HTTP 400) as a failed load; nothing else
            assert len(page.errors) == 1 and "status of 400" in page.errors[0], page.errors
            page.errors.clear()
            # drones move on the map: tracks of distinct positions, drawn after they arrived
            await page.wait_for(
                "Object.values(swarmView.tracks).filter(t => t.length > 3).length === 2",
                120,
                "both drones moving",
            )
            assert await page.eval("swarmView.drawnAt >= Date.now() - 2000")
            # points appear on the map, then get visited (EVENTS decoded from the bus)
            await page.wait_for("swarmView.points.length >= 1", 60, "points")
            await page.wait_for("swarmView.points.some(p => p.visited_by)", 120, "a visit")
            n_points = await page.eval("swarmView.points.length")
            # abort every drone, through the confirmation step
            await page.click("#abort-all")
            await page.wait_for("!document.getElementById('modal').hidden", 5, "confirmation")
            assert "EVERY drone" in await page.eval(
                "document.getElementById('modal-text').textContent"
            )
            await page.click("#modal-ok")
            notice = await page.wait_for(NOTICE, 20, "the abort's confirmation")
            assert notice == "abort (rtl) sent to all drones", notice
            assert not await page.eval(ERROR)
            await page.screenshot(artefacts / "3-abort-sent.png")
            # on the autopilots: every vehicle returns (RTL) and lands, disarmed
            await until(
                lambda: all(v.mode == "RTL" for v in sim.views().values()),
                60,
                "RTL on every vehicle",
            )
            await page.wait_for(
                "swarmView.drones.every(d => ['returning', 'landing', 'landed'].includes(d.state))",
                60,
                "the page showing them return",
            )
            await page.screenshot(artefacts / "4-aborted.png")
            report = await asyncio.wait_for(flight, 240)
            assert all(v["mode"] == "RTL" for v in report.vehicles.values()), report.text()
            assert all(v["on_ground"] and not v["armed"] for v in report.vehicles.values())
            assert len(report.visited_cells) < n_points, report.text()  # really cut short
            aborts = [
                json.loads(line)
                for f in (out / "logs").glob("*.jsonl")
                for line in f.read_text().splitlines()
                if '"abort commanded"' in line
            ]
            assert sorted(e["drone"] for e in aborts) == ["d1", "d2"], aborts
            assert page.errors == [], page.errors
    finally:
        if not flight.done():
            flight.cancel()
            await asyncio.gather(flight, return_exceptions=True)
        web.stop()

    # the finished run replays on the same page (time slider)
    replay = await WebServer("127.0.0.1", 0, replay=load_run(out)).start()
    try:
        async with Browser() as page:
            await page.goto(replay.url)
            await page.wait_for("swarmView.replay && !document.getElementById('replay-bar').hidden")
            assert await page.eval("document.getElementById('controls').hidden")  # no control
            t1 = await page.eval("swarmView.replay.t1")
            await page.eval(
                f"(() => {{ const s = document.getElementById('slider'); s.value = {t1}; s.dispatchEvent(new Event('input')); }})()"
            )
            await page.wait_for(
                "swarmView.drones.length === 2 && swarmView.drones.every(d => d.lat != null)"
            )
            assert await page.eval("swarmView.drones.every(d => d.state === 'landed')")
            assert await page.eval("swarmView.points.some(p => p.visited_by)")
            assert await page.eval("Object.values(swarmView.tracks).every(t => t.length > 10)")
            await page.screenshot(artefacts / "5-replay-end.png")
            t0 = await page.eval("swarmView.replay.t0")
            await page.eval(
                f"(() => {{ const s = document.getElementById('slider'); s.value = {t0 + (t1 - t0) / 2}; s.dispatchEvent(new Event('input')); }})()"
            )
            assert await page.eval("swarmView.points.filter(p => p.visited_by).length") <= len(
                load_run(out)["visits"]
            )
            await page.screenshot(artefacts / "6-replay-middle.png")
            assert page.errors == [], page.errors
    finally:
        await replay.close()

"""Operator web view benchmark: update latency (bus message -> drawn in the browser) and
the server's CPU with 20 and 50 drones.

    python bench/bench_web.py                    # 20 and 50 drones, 20 s each
    python bench/bench_web.py --drones 50 --seconds 30

Setup: a real broker (companion.bus.EmbeddedBroker), the server as its own process
(`swarm-companion operator --web`, default 4 updates/s, with a 20 x 20 mission drawn), a
synthetic swarm publishing signed STATUS reports (every drone at 2 Hz, as the service
does, moving on circles) and a found point every 2 s, and the page in a real headless
Chromium (Debian's, driven over the DevTools protocol as in tests/web). Drone d1's
status carries a sequence number (its `found` field); the page records, after each draw,
when it first drew each number (Date.now(), same machine clock as the publisher).
Latency = drawn - published, per probe message: it includes the server's update period
(up to 1/rate s) and the next animation frame. Server CPU = its process's user + system
time over the measuring window / wall time (100 % = one core).
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import aiomqtt  # noqa: E402
import numpy as np  # noqa: E402

from companion.bus import BusConfig, EmbeddedBroker  # noqa: E402
from companion.bus.clock import HybridClock  # noqa: E402
from companion.bus.codec import Kind, Records, Status  # noqa: E402
from companion.bus.security import Sealer  # noqa: E402
from companion.bus.shared_map import PointInfo  # noqa: E402
from companion.bus.sync import drone_topic  # noqa: E402
from sitl_harness.sim import free_port  # noqa: E402
from tests.web.cdp import Browser, find_chromium  # noqa: E402

LAT0, LON0, CELL = 42.6290, 13.2900, 20.0
GRID = 20
M_LAT = 111_320.0
M_LON = M_LAT * math.cos(math.radians(LAT0))


def mission_toml(n: int) -> str:
    half = GRID * CELL / 2
    dlat, dlon = half / M_LAT, half / M_LON
    ring = [
        [LAT0 - dlat, LON0 - dlon],
        [LAT0 - dlat, LON0 + dlon],
        [LAT0 + dlat, LON0 + dlon],
        [LAT0 + dlat, LON0 - dlon],
    ]
    drones = "".join(f'[[drones]]\nid = "d{i + 1}"\n' for i in range(n))
    return (
        f'[mission]\nid = "bench-web"\n[area]\npolygon = {ring}\n[grid]\ncell_size = {CELL}\n'
        f"[altitudes]\ntransit = 40.0\ncover = 30.0\nlayer_spacing = 1.0\n{drones}"
    )


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def publish_swarm(cfg: BusConfig, n: int, stop: asyncio.Event, sent: dict) -> None:
    keys = cfg.keys()
    sealers = [Sealer(f"d{i + 1}", keys, cfg.prefix, HybridClock()) for i in range(n)]
    rng = np.random.default_rng(0)
    phase = rng.uniform(0, 2 * math.pi, n)
    centre = rng.uniform(-150, 150, (n, 2))
    seq = 0
    t0 = time.time()
    async with aiomqtt.Client(cfg.host, cfg.port) as client:
        k = 0
        while not stop.is_set():
            t = time.time() - t0
            for i, sealer in enumerate(sealers):
                a = phase[i] + t / 10
                e, nn = centre[i] + 40 * np.array([math.cos(a), math.sin(a)])
                lat, lon = LAT0 + nn / M_LAT, LON0 + e / M_LON
                col, row = int((e + GRID * CELL / 2) // CELL), int((nn + GRID * CELL / 2) // CELL)
                cell = (min(max(row, 0), GRID - 1), min(max(col, 0), GRID - 1))
                found = seq if i == 0 else k // 4
                st = Status(
                    "cover:cover", "GUIDED", cell, 80.0 - t / 60, 0.1, found, 0, cell,
                    lat, lon, 30.0 + i, (math.degrees(a) + 90) % 360,
                )  # fmt: skip
                frame = sealer.seal(Kind.STATUS, st)
                if i == 0:
                    sent[seq] = time.time() * 1000
                    seq += 1
                await client.publish(drone_topic(cfg.prefix, sealer.sender, "status"), frame)
            if k % 4 == 0:  # a find every 2 s
                s = sealers[k % n]
                cell = (int(rng.integers(GRID)), int(rng.integers(GRID)))
                rec = Records([(cell, PointInfo(0.8, s.sender, time.time()))], [])
                await client.publish(
                    drone_topic(cfg.prefix, s.sender, "events"), s.seal(Kind.EVENTS, rec), qos=1
                )
            k += 1
            await asyncio.sleep(max(0.0, t0 + k * 0.5 - time.time()))


async def run_one(n: int, seconds: float, tmp: Path) -> dict:
    port = free_port()
    broker = await EmbeddedBroker("127.0.0.1", port).start()
    cfg = BusConfig(host="127.0.0.1", port=port, mission="bench-web")
    mission = tmp / f"mission-{n}.toml"
    mission.write_text(mission_toml(n))
    web_port = free_port()
    server = subprocess.Popen(
        [sys.executable, "-m", "swarm_companion.cli", "--log-level", "WARNING", "operator",
         "--web", "--listen", f"127.0.0.1:{web_port}", "--port", str(port),
         "--mission-id", "bench-web", "--mission", str(mission)],
        stdout=subprocess.PIPE, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"),
    )  # fmt: skip
    stop = asyncio.Event()
    sent: dict[int, float] = {}
    pub = None
    try:
        assert server.stdout is not None
        line = await asyncio.to_thread(server.stdout.readline)
        assert "operator view" in line, line
        pub = asyncio.create_task(publish_swarm(cfg, n, stop, sent))
        async with Browser() as page:
            await page.goto(f"http://127.0.0.1:{web_port}/")
            await page.wait_for(f"swarmView.drones.filter(d => d.lat != null).length === {n}", 30)
            await page.eval(
                "(() => { window.__drawn = {}; window.__draw = [];"
                " swarmView.onDrawn.push((S) => { const d = S.drones.find((x) => x.id === 'd1');"
                " if (d && !(d.found in window.__drawn)) window.__drawn[d.found] = Date.now();"
                " window.__draw.push(S.drawMs); }); })()"
            )
            await asyncio.sleep(2.0)  # settle
            first = max(sent) + 1
            c0, w0 = cpu_s(server.pid), time.time()
            await asyncio.sleep(seconds)
            c1, w1 = cpu_s(server.pid), time.time()
            last = max(sent)
            await asyncio.sleep(1.5)
            drawn = await page.eval("window.__drawn")
            draw_ms = await page.eval("window.__draw")
            frames = await page.eval("swarmView.frames")
        lat = [
            drawn[str(s)] - sent[s] for s in range(first, last + 1) if str(s) in drawn and s in sent
        ]
        return {
            "drones": n,
            "msgs_per_s": n * 2 + 0.5,
            "probes": last - first + 1,
            "drawn": len(lat),
            "p50_ms": float(np.percentile(lat, 50)),
            "p95_ms": float(np.percentile(lat, 95)),
            "max_ms": float(max(lat)),
            "server_cpu_pct": 100 * (c1 - c0) / (w1 - w0),
            "draw_p50_ms": float(np.percentile(draw_ms, 50)),
            "draw_p95_ms": float(np.percentile(draw_ms, 95)),
            "page_frames": frames,
        }
    finally:
        stop.set()
        if pub is not None:
            await asyncio.gather(pub, return_exceptions=True)
        server.terminate()
        server.wait(10)
        await broker.stop()


async def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drones", type=int, action="append", help="swarm sizes (default 20, 50)")
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    if find_chromium() is None:
        sys.exit("bench_web: needs chromium (apt-get install chromium)")
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        print(
            "| drones | bus status msgs/s | probes drawn | latency p50 / p95 / max ms | "
            "server CPU % of a core | page draw p50 / p95 ms |"
        )
        print("|---|---|---|---|---|---|")
        for n in args.drones or [20, 50]:
            r = await run_one(n, args.seconds, Path(tmp))
            print(
                f"| {r['drones']} | {r['msgs_per_s']:.1f} | {r['drawn']}/{r['probes']} | "
                f"{r['p50_ms']:.0f} / {r['p95_ms']:.0f} / {r['max_ms']:.0f} | "
                f"{r['server_cpu_pct']:.1f} | {r['draw_p50_ms']:.1f} / {r['draw_p95_ms']:.1f} |",
                flush=True,
            )


if __name__ == "__main__":
    asyncio.run(main())

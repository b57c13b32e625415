"""Peer-bus benchmark: bytes/s per drone, ours (deltas + digests) vs naive (full map
every tick), from real encoded frames; the same through a real Mosquitto; mission
completion under both schemes; and the time for a visit to reach every peer (p50/p99).

    python bench/bench_bus.py                 # everything (needs /usr/sbin/mosquitto)
    python bench/bench_bus.py --only sizes    # sizes | completion | embedded | broker | latency

Scenario (sizes): a mission in progress on an S x S grid with N drones and
P = max(5, S*S/16) interest points; at the start half of them are known and half of those
visited. Every drone runs a greedy planner on its own SharedMap (nearest unclaimed
unvisited point, else explore), moves one cell per 1 s tick, finds hidden points within
one cell and visits points it reaches. Every frame a drone publishes is delivered to
every drone (MQTT broadcast, own echo included, as Mosquitto does with MQTT 3.1.1), so
"received per drone" = all bytes published by the swarm. "payload" counts frame bytes,
"wire" adds MQTT PUBLISH framing (fixed header, topic, packet id).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tqdm import tqdm  # noqa: E402

from companion.bus import (  # noqa: E402
    BusConfig,
    HybridClock,
    Keyring,
    PointInfo,
    Replicator,
    SharedMap,
    VisitInfo,
)
from companion.bus.sync import Outgoing  # noqa: E402

KEYS = Keyring.from_secret(b"bench-bus-secret-0123456789abcdef")


def wire_bytes(o: Outgoing) -> int:
    """Size of the MQTT 3.1.1 PUBLISH packet carrying `o`."""
    rest = 2 + len(o.topic.encode()) + (2 if o.qos else 0) + len(o.payload)
    varint = 1 if rest < 128 else 2 if rest < 16384 else 3
    return 1 + varint + rest


def manhattan(a, b) -> int:
    return abs(a[0] - b[0]) + abs(a[1] - b[1])


class Drone:
    """Greedy planner over the drone's own SharedMap."""

    def __init__(self, ident: str, smap: SharedMap, size: int, rng: random.Random) -> None:
        self.id, self.smap, self.size, self.rng = ident, smap, size, rng
        self.explore: tuple[int, int] | None = None

    def step(self, hidden: set) -> None:
        me = self.smap.agents[self.id]
        cell = me.cell
        # a point claimed by a closer drone (ties: smaller id) is left to that drone
        agents = self.smap.agents
        taken = {
            t
            for o, t in self.smap.claimed_targets(exclude=self.id).items()
            if (manhattan(agents[o].cell, t), o) < (manhattan(cell, t), self.id)
        }
        options = [c for c in self.smap.unvisited() if c not in taken]
        if options:
            target = min(options, key=lambda c: (manhattan(c, cell), c))
        else:
            if self.explore is None or self.explore == cell:
                self.explore = (self.rng.randrange(self.size), self.rng.randrange(self.size))
            target = self.explore
        r, c = cell
        if r != target[0]:
            r += 1 if target[0] > r else -1
        elif c != target[1]:
            c += 1 if target[1] > c else -1
        cell = (r, c)
        for p in [p for p in hidden if max(abs(p[0] - r), abs(p[1] - c)) <= 1]:
            self.smap.add_point(p, 0.5 + 0.5 * self.rng.random(), self.id)
        if cell in self.smap.found and cell not in self.smap.visited:
            self.smap.mark_visited(cell, self.id)
        self.smap.set_agent(self.id, cell, target if options else None)


class SimTime:
    """Simulated wall clock shared by the drones' HLCs (in-process runs)."""

    def __init__(self, t: float) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def make_mission(
    n: int,
    size: int,
    seed: int,
    scheme: str,
    mid_mission: bool,
    sim: SimTime | None = None,
    **cfg_kw,
):
    rng = random.Random(seed)
    n_points = max(5, size * size // 16)
    cells = [(r, c) for r in range(size) for c in range(size)]
    points = rng.sample(cells, n_points)
    cfg = BusConfig(keyring=KEYS, scheme=scheme, **cfg_kw)
    ids = [f"d{i:02d}" for i in range(n)]
    maps = {
        d: SharedMap(size, size, owner=d, clock=HybridClock(wall=sim) if sim else None) for d in ids
    }
    reps = {d: Replicator(cfg, d, maps[d], random.Random(seed + i)) for i, d in enumerate(ids)}
    drones = {d: Drone(d, maps[d], size, random.Random(seed * 1000 + i)) for i, d in enumerate(ids)}
    hidden = set(points)
    t0 = 1.7e9
    if not mid_mission:  # every point is known to one drone only, which must share it
        for p in points:
            owner = rng.choice(ids)
            maps[owner].add_point(p, 0.9, owner, stamp=t0)
        hidden = set()
    else:
        # the same known half for everybody, as if shared earlier
        known = points[: n_points // 2]
        for i, p in enumerate(known):
            for m in maps.values():
                m.merge_point(p, PointInfo(0.8, ids[i % n], t0))
                if i % 2 == 0:
                    m.merge_visit(p, VisitInfo(ids[i % n], t0 + 1))
        hidden -= set(known)
    for d in ids:
        start = cells[rng.randrange(len(cells))]
        for m in maps.values():  # everybody starts knowing everybody's start cell
            m.set_agent(d, start, None, stamp=t0)
    return cfg, ids, maps, reps, drones, hidden, set(points)


def run_sizes(n: int, size: int, scheme: str, ticks: int, seed: int = 0) -> dict:
    """Mid-mission bandwidth from real frames; lossless, instantaneous broadcast.

    Delivery is exact for the first drone (every frame verified, decoded and merged); the
    other drones get the same merged map via a CRDT join, which is what lossless delivery
    gives them, at a fraction of the CPU.
    """
    sim = SimTime(1.7e9 + 10)
    cfg, ids, maps, reps, drones, hidden, _ = make_mission(n, size, seed, scheme, True, sim)
    now = sim.t
    payload = wire = frames = 0
    kinds: dict[str, int] = {}
    for _ in range(ticks):
        now += 1.0
        sim.t = now
        outs = []
        for d in ids:
            drones[d].step(hidden)
            hidden -= set(maps[d].found)
            o = reps[d].tick(now)
            outs += o
        for o in outs:
            payload += len(o.payload)
            wire += wire_bytes(o)
            frames += 1
            kinds[o.kind.name] = kinds.get(o.kind.name, 0) + len(o.payload)
            reps[ids[0]].receive(o.topic, o.payload, False, now)
        for d in ids[1:]:
            maps[d].merge_map(maps[ids[0]])
    assert reps[ids[0]].counters.dropped == 0, reps[ids[0]].counters
    return {
        "payload_Bps": payload / ticks,
        "wire_Bps": wire / ticks,
        "frames_ps": frames / ticks,
        "kinds": {k: v / ticks for k, v in kinds.items()},
    }


def run_completion(
    n: int, size: int, scheme: str, loss: float, seed: int = 0, max_ticks: int | None = None
) -> tuple[int, bool]:
    """Ticks until every point is visited, each drone planning on its own map.

    Each point starts known to one random drone only, so the others learn it over the
    bus. QoS-0 frames are lost independently per receiver with probability `loss` (QoS 1
    is delivered, as a broker does)."""
    sim = SimTime(1.7e9 + 10)
    cfg, ids, maps, reps, drones, hidden, points = make_mission(n, size, seed, scheme, False, sim)
    rng = random.Random(seed + 99)
    now = sim.t
    max_ticks = max_ticks or 10 * size
    for t in range(1, max_ticks + 1):
        now += 1.0
        sim.t = now
        outs = []
        for d in ids:
            drones[d].step(hidden)
            hidden -= set(maps[d].found)
            outs += reps[d].tick(now)
        for o in outs:
            for d in ids:
                if o.qos == 0 and loss and rng.random() < loss:
                    continue
                reps[d].receive(o.topic, o.payload, False, now)
        truth = set().union(*(m.visited for m in maps.values()))
        if points <= truth:
            return t, True
    return max_ticks, False


# ---- through a real broker ---------------------------------------------------------------
def _listener(count: dict):
    async def listen(probe) -> None:
        async for m in probe.messages:
            count["payload"] += len(m.payload)
            count["frames"] += 1
            count["wire"] += wire_bytes(Outgoing(m.topic.value, m.payload, m.qos, False, None))

    return listen


async def broker_bandwidth(n: int, size: int, seconds: float, port: int) -> dict:
    """Bytes/s a subscriber with a drone's subscriptions receives, per scheme."""
    import aiomqtt

    from companion.bus import PeerBus

    out = {}
    for scheme in ("delta", "naive"):
        mission = f"bench-{scheme}"
        cfg, ids, maps, _, drones, hidden, _ = make_mission(
            n, size, 3, scheme, True, port=port, mission=mission, repair_jitter_s=0.1
        )
        buses = {d: PeerBus(cfg, d, maps[d]) for d in ids}
        count = {"payload": 0, "frames": 0, "wire": 0}
        listen = _listener(count)
        async with aiomqtt.Client("127.0.0.1", port, identifier=f"probe-{scheme}") as probe:
            for topic, qos in buses[ids[0]].subscriptions():
                await probe.subscribe(topic, qos=qos)

            listener = asyncio.create_task(listen(probe))
            for b in buses.values():
                await b.__aenter__()
            for b in buses.values():
                await b.wait_connected(10)
            await asyncio.sleep(1.0)  # let the connect-time resync settle
            for k in count:
                count[k] = 0
            t0 = time.perf_counter()
            ticks = 0
            while time.perf_counter() - t0 < seconds:
                for d in ids:
                    drones[d].step(hidden)
                    hidden -= set(maps[d].found)
                await asyncio.gather(*(b.publish_state() for b in buses.values()))
                ticks += 1
                await asyncio.sleep(max(0.0, t0 + ticks - time.perf_counter()))
            await asyncio.sleep(0.3)
            elapsed = time.perf_counter() - t0
            listener.cancel()
            for b in buses.values():
                await b.close()
        out[scheme] = {k: v / elapsed for k, v in count.items()} | {"ticks": ticks}
    return out


async def visit_latency(n: int, trials: int, port: int) -> list[float]:
    """Seconds from mark_visited + publish to the visit being in every peer's map."""
    from companion.bus import PeerBus

    cfg = BusConfig(keyring=KEYS, port=port, mission="bench-lat")
    ids = [f"d{i:02d}" for i in range(n)]
    maps = {d: SharedMap(32, 32, owner=d) for d in ids}
    buses = {d: PeerBus(cfg, d, maps[d]) for d in ids}
    arrived: dict[str, float] = {}
    cell_now: list = [None]

    def hook(d):
        def on_merge(m):
            if cell_now[0] in maps[d].visited and d not in arrived:
                arrived[d] = time.perf_counter()

        return on_merge

    for d in ids:
        maps[d].set_agent(d, (0, int(d[1:]) % 32))
        buses[d].replicator.on_merge = hook(d)
        await buses[d].__aenter__()
    for b in buses.values():
        await b.wait_connected(10)
    await asyncio.sleep(1.0)
    lat = []
    rng = random.Random(5)
    for i in tqdm(range(trials), desc="visit latency", file=sys.stderr, leave=False):
        src = ids[i % n]
        cell = (1 + i // 32 % 31, i % 32)
        cell_now[0] = cell
        arrived.clear()
        t0 = time.perf_counter()
        maps[src].mark_visited(cell, src)
        await buses[src].publish_state()
        while len(arrived) < n - 1 and time.perf_counter() - t0 < 5:
            await asyncio.sleep(0.0005)
        if len(arrived) == n - 1:
            lat.append(max(arrived.values()) - t0)
        await asyncio.sleep(rng.uniform(0.01, 0.05))
    for b in buses.values():
        await b.close()
    return lat


async def embedded_convergence(n: int, ticks: int, grace: float, timeout: float = 30.0) -> float:
    """Seconds from the start of the last of `ticks` busy ticks (every drone finds a point
    each tick and publishes) to every map being equal, over the embedded amqtt broker in
    this same process."""
    from companion.bus import EmbeddedBroker, PeerBus

    async with EmbeddedBroker() as broker:
        cfg = BusConfig(keyring=KEYS, port=broker.port, mission="bench-emb", repair_grace_s=grace)
        ids = [f"d{i:02d}" for i in range(n)]
        maps = {d: SharedMap(32, 32, owner=d) for d in ids}
        buses = {d: PeerBus(cfg, d, maps[d]) for d in ids}
        for i, d in enumerate(ids):
            maps[d].set_agent(d, (i % 32, 0))
            await buses[d].__aenter__()
        for b in buses.values():
            await b.wait_connected(10)
        for t in range(ticks):
            if t:
                await asyncio.sleep(1.0)
            for i, d in enumerate(ids):
                maps[d].add_point((t, i % 32), 0.5, d)
            t0 = time.perf_counter()
            await asyncio.gather(*(b.publish_state() for b in buses.values()))
        ref = maps[ids[0]]
        while time.perf_counter() - t0 < timeout:
            if all(m.content()[1:] == ref.content()[1:] for m in maps.values()) and len(
                ref.found
            ) == ticks * min(n, 32):
                break
            await asyncio.sleep(0.05)
        took = time.perf_counter() - t0
        for b in buses.values():
            await b.close()
    return took


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q / 100 * (len(xs) - 1))))]


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--only", choices=["sizes", "completion", "embedded", "broker", "latency"], action="append"
    )
    ap.add_argument("--ticks", type=int, default=30, help="measured ticks (1 s each) for sizes")
    ap.add_argument("--seeds", type=int, default=3, help="missions per completion figure")
    ap.add_argument("--broker-seconds", type=float, default=10.0)
    ap.add_argument("--trials", type=int, default=200, help="visits timed for the latency")
    args = ap.parse_args()
    parts = set(args.only or ["sizes", "completion", "embedded", "broker", "latency"])
    print(
        f"# bench_bus  host={os.uname().nodename} cpus={os.cpu_count()}  python={sys.version.split()[0]}"
    )

    if "sizes" in parts:
        print(
            "\n## bytes/s received per drone (1 Hz ticks, digest every 5 s, k=4), computed from real frames"
        )
        print(
            "| drones | grid | ours payload B/s | naive payload B/s | ratio | ours wire B/s | naive wire B/s | wire ratio |"
        )
        print("|---:|---:|---:|---:|---:|---:|---:|---:|")
        configs = [(n, s) for n in (5, 20, 50) for s in (10, 32, 64)]
        for n, s in tqdm(configs, desc="sizes", file=sys.stderr, leave=False):
            ours = run_sizes(n, s, "delta", args.ticks)
            naive = run_sizes(n, s, "naive", args.ticks)
            print(
                f"| {n} | {s}x{s} | {ours['payload_Bps']:.0f} | {naive['payload_Bps']:.0f} | "
                f"{naive['payload_Bps'] / ours['payload_Bps']:.1f}x | {ours['wire_Bps']:.0f} | "
                f"{naive['wire_Bps']:.0f} | {naive['wire_Bps'] / ours['wire_Bps']:.1f}x |"
            )
            if (n, s) == (20, 32):
                split = ", ".join(f"{k} {v:.0f}" for k, v in sorted(ours["kinds"].items()))
                target_line = f"20 drones 32x32, ours by kind (payload B/s): {split}"
        if (20, 32) in configs:
            print(f"\n{target_line}")

    if "completion" in parts:
        print(
            "\n## mission completion (ticks until every point is visited; 20 drones, 32x32, 64 points,"
            " each known at first to one drone)"
        )
        print("| QoS-0 loss | ours (delta) | naive | seeds |")
        print("|---:|---:|---:|---:|")
        seeds = range(args.seeds)
        for loss in (0.0, 0.2):
            res = {
                sch: [
                    run_completion(20, 32, sch, loss, seed)
                    for seed in tqdm(
                        seeds, desc=f"completion {sch} loss={loss}", file=sys.stderr, leave=False
                    )
                ]
                for sch in ("delta", "naive")
            }

            def fmt(rs):
                return " / ".join(f"{t}{'' if ok else '(unfinished)'}" for t, ok in rs)

            print(f"| {loss:.0%} | {fmt(res['delta'])} | {fmt(res['naive'])} | {len(seeds)} |")

    if "embedded" in parts:
        logging.getLogger("amqtt").setLevel(logging.CRITICAL)
        print(
            "\n## embedded amqtt broker, 20 drones in one process: 5 busy ticks (every drone finds a"
            " point each tick), seconds from the last tick's publish until every map is equal"
        )
        print("| repair_grace_s | seconds to converge |")
        print("|---:|---:|")
        for grace in (2.0, 0.0):
            took = asyncio.run(embedded_convergence(20, 5, grace))
            print(f"| {grace:g}{' (default)' if grace else ' (repair at once)'} | {took:.1f} |")

    if parts & {"broker", "latency"}:
        import subprocess

        from tests.brokers import MOSQUITTO, Mosquitto, have_mosquitto

        def mq_binary() -> str:
            return MOSQUITTO

        if not have_mosquitto():
            print("\n(mosquitto not installed: broker measurements skipped)")
            return 0
        import tempfile

        with tempfile.TemporaryDirectory() as tmp, Mosquitto(Path(tmp)) as mq:
            version = subprocess.run(
                [mq_binary(), "-h"], capture_output=True, text=True
            ).stdout.split("\n")[0]
            print(f"\nbroker: {version}, set_tcp_nodelay true unless said otherwise")
            if "broker" in parts:
                res = asyncio.run(broker_bandwidth(20, 32, args.broker_seconds, mq.port))
                o, nv = res["delta"], res["naive"]
                print(
                    f"\n## through Mosquitto 2.0 on loopback: 20 drones, 32x32, {args.broker_seconds:.0f} s per scheme"
                )
                print("| scheme | frames/s | payload B/s | wire B/s | ticks |")
                print("|---|---:|---:|---:|---:|")
                for name, r in (("ours (delta)", o), ("naive", nv)):
                    print(
                        f"| {name} | {r['frames']:.0f} | {r['payload']:.0f} | {r['wire']:.0f} | {r['ticks']} |"
                    )
                print(
                    f"\nratio naive/ours: payload {nv['payload'] / o['payload']:.1f}x, wire {nv['wire'] / o['wire']:.1f}x"
                )
        if "latency" in parts:
            print("\n## visit -> every peer, 10 drones in one process via Mosquitto on loopback")
            print("| broker set_tcp_nodelay | visits | p50 ms | p99 ms | max ms |")
            print("|---|---:|---:|---:|---:|")
            for nodelay in (True, False):
                with (
                    tempfile.TemporaryDirectory() as tmp,
                    Mosquitto(Path(tmp), nodelay=nodelay) as mq,
                ):
                    lat = asyncio.run(visit_latency(10, args.trials, mq.port))
                print(
                    f"| {str(nodelay).lower()}{'' if nodelay else ' (Mosquitto default)'} | "
                    f"{len(lat)} of {args.trials} | {pct(lat, 50) * 1e3:.1f} | "
                    f"{pct(lat, 99) * 1e3:.1f} | {max(lat) * 1e3:.1f} |"
                )
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)

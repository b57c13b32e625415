"""Broker benchmark: does the embedded broker carry the swarm? amqtt vs Mosquitto.

    python bench/bench_broker.py                          # both brokers, 20 / 50 / 100 drones
    python bench/bench_broker.py --broker amqtt --drones 50 --seconds 20

N drone clients (real MQTT clients over loopback, in ``--procs`` subprocesses, as the
companions are other processes) publish like companions do: STATE (retained, QoS 0,
120 B) ``--state-hz`` times a second, STATUS (retained, QoS 0, 170 B) once a second,
EVENTS (QoS 1, 80 B) every 2 s, each subscribed to every peer's state, events, digest,
repair, presence and track and to the operator's command topic, so the broker fans every
peer frame out to N subscribers. The operator (the benchmark process, where the
simulation runs its embedded broker too) then sends ``--commands`` starts (QoS 1, with a
4 KiB mission) and measures, for each:

* confirmed: publish -> the broker hands the command back to the operator (what
  OperatorClient waits for before it says "sent");
* delivered: publish -> the last drone's acknowledgement (each drone answers a command
  on its own topic): the whole swarm has it.

A command that is not back within ``--timeout`` s counts as lost. Payloads are random
bytes of the real frames' sizes (no HMAC work at the drones: the broker is measured, the
companions' own cost is not).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import random
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import aiomqtt  # noqa: E402

PREFIX = "swarm/bench"
LEAVES = ("state", "events", "digest", "repair", "presence", "track")


async def drone(port: int, ident: str, state_hz: float, stop_at: float) -> None:
    """One companion-like client until `stop_at` (wall clock)."""
    rng = random.Random(ident)
    async with aiomqtt.Client(
        "127.0.0.1", port, identifier=f"bench-{ident}", keepalive=30, timeout=30
    ) as c:
        for leaf in LEAVES:
            await c.subscribe(f"{PREFIX}/drones/+/{leaf}", qos=1)
        await c.subscribe(f"{PREFIX}/ops/command", qos=1)
        await c.publish(f"{PREFIX}/drones/{ident}/presence", b"\x01" * 40, qos=1, retain=True)

        async def publish() -> None:
            with contextlib.suppress(aiomqtt.MqttError):  # a swamped client: its lost frames
                await publish_loop()

        async def publish_loop() -> None:
            await asyncio.sleep(rng.uniform(0, 1))
            k = 0
            period = 1.0 / state_hz
            while time.time() < stop_at:
                await c.publish(
                    f"{PREFIX}/drones/{ident}/state", rng.randbytes(120), qos=0, retain=True
                )
                if k % max(1, round(state_hz)) == 0:
                    await c.publish(
                        f"{PREFIX}/drones/{ident}/status", rng.randbytes(170), qos=0, retain=True
                    )
                if k % max(1, round(2 * state_hz)) == 0:
                    await c.publish(f"{PREFIX}/drones/{ident}/events", rng.randbytes(80), qos=1)
                k += 1
                await asyncio.sleep(period)

        task = asyncio.create_task(publish())
        try:
            async with asyncio.timeout(max(0.0, stop_at - time.time())):
                async for msg in c.messages:
                    if msg.topic.value.endswith("/ops/command"):
                        await c.publish(
                            f"{PREFIX}/drones/{ident}/ack", bytes(msg.payload)[:8], qos=0
                        )
        except TimeoutError:
            pass
        finally:
            task.cancel()


async def swarm(port: int, first: int, count: int, state_hz: float, stop_at: float) -> None:
    # a client the broker drops (swamped) is simply gone: the operator counts who answered
    await asyncio.gather(
        *(drone(port, f"d{i}", state_hz, stop_at) for i in range(first, first + count)),
        return_exceptions=True,
    )


async def measure(port: int, n: int, args: argparse.Namespace) -> dict:
    """Start the drones, let them run, send the commands; figures for one (broker, N)."""
    stop_at = time.time() + args.warmup + args.commands * args.spacing + args.timeout + 5
    procs = []
    per = -(-n // args.procs)
    for first in range(0, n, per):
        count = min(per, n - first)
        procs.append(
            subprocess.Popen(
                [
                    sys.executable,
                    __file__,
                    "--_swarm",
                    json.dumps([port, first, count, args.state_hz, stop_at]),
                ]
            )
        )
    confirmed: list[float] = []
    delivered: list[float] = []
    lost = 0
    acks_short: list[int] = []
    try:
        async with aiomqtt.Client(
            "127.0.0.1", port, identifier="bench-operator", keepalive=30, timeout=30
        ) as op:
            await op.subscribe(f"{PREFIX}/ops/command", qos=1)
            await op.subscribe(f"{PREFIX}/drones/+/ack", qos=0)
            await asyncio.sleep(args.warmup)
            sent: dict[bytes, float] = {}
            echo: dict[bytes, float] = {}
            acks: dict[bytes, dict[str, float]] = {}

            async def listen() -> None:
                async for msg in op.messages:
                    now = time.perf_counter()
                    key = bytes(msg.payload)[:8]
                    if msg.topic.value.endswith("/ops/command"):
                        echo.setdefault(key, now)
                    else:
                        acks.setdefault(key, {}).setdefault(msg.topic.value.split("/")[3], now)

            listener = asyncio.create_task(listen())
            for _ in range(args.commands):
                key = os.urandom(8)
                sent[key] = time.perf_counter()
                await op.publish(f"{PREFIX}/ops/command", key + os.urandom(4096), qos=1)
                await asyncio.sleep(args.spacing)
            await asyncio.sleep(args.timeout)
            listener.cancel()
            for key, t0 in sent.items():
                if key in echo and echo[key] - t0 <= args.timeout:
                    confirmed.append(echo[key] - t0)
                else:
                    lost += 1
                got = acks.get(key, {})
                if len(got) == n:
                    delivered.append(max(got.values()) - t0)
                else:
                    acks_short.append(n - len(got))
    finally:
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:  # swamped clients still reading their backlog
                p.kill()
                p.wait()
    return {
        "drones": n,
        "confirmed_s": confirmed,
        "lost": lost,
        "delivered_s": delivered,
        "drones_missing": acks_short,
    }


def fmt(xs: list[float]) -> str:
    if not xs:
        return "-"
    return f"median {statistics.median(xs):.3f} s, max {max(xs):.3f} s"


async def main(args: argparse.Namespace) -> None:
    from companion.bus import EmbeddedBroker

    for kind in args.broker:
        for n in args.drones:
            async with EmbeddedBroker(kind=kind) as broker:
                r = await measure(broker.port, n, args)
            print(
                f"{kind:9} {n:4} drones: confirmed {fmt(r['confirmed_s'])} "
                f"({len(r['confirmed_s'])}/{args.commands}, lost {r['lost']}); "
                f"all drones have it: {fmt(r['delivered_s'])}"
                + (f" (short of drones: {r['drones_missing']})" if r["drones_missing"] else ""),
                flush=True,
            )


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--_swarm":
        asyncio.run(swarm(*json.loads(sys.argv[2])))
        sys.exit(0)
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--broker", nargs="+", default=["amqtt", "mosquitto"])
    p.add_argument("--drones", nargs="+", type=int, default=[20, 50, 100])
    p.add_argument("--state-hz", type=float, default=2.0, help="STATE frames per drone per s")
    p.add_argument("--procs", type=int, default=2, help="processes the drones run in")
    p.add_argument("--warmup", type=float, default=5.0, help="s of traffic before the commands")
    p.add_argument("--commands", type=int, default=5)
    p.add_argument("--spacing", type=float, default=2.0, help="s between commands")
    p.add_argument("--timeout", type=float, default=10.0, help="s a command may take")
    asyncio.run(main(p.parse_args()))

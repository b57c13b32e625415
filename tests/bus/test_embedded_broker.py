"""The embedded broker carries a small swarm: amqtt in-process, and the mosquitto binary
that ``kind="auto"`` (the default) starts when one is installed."""

from __future__ import annotations

import pytest

from companion.bus import BusConfig, EmbeddedBroker, Keyring, OperatorClient, PeerBus, SharedMap
from companion.bus.broker import find_mosquitto
from companion.errors import ConfigError

pytestmark = pytest.mark.timeout(60)


@pytest.mark.parametrize("kind", ["amqtt", "auto"])
async def test_two_drones_and_operator_over_the_embedded_broker(kind, until):
    if kind == "auto" and find_mosquitto() is None:
        pytest.skip("mosquitto not installed")
    keys = Keyring.generate(["a", "b"])
    async with EmbeddedBroker(kind=kind) as broker:
        assert broker.port > 0
        assert broker.kind_used == ("amqtt" if kind == "amqtt" else "mosquitto")
        assert broker.kind_used in broker.describe()
        cfg = BusConfig(
            port=broker.port, mission="emb", keyring=keys, digest_period_s=0.5, repair_jitter_s=0.05
        )
        maps = {d: SharedMap(10, 10, owner=d) for d in ("a", "b")}
        buses = [PeerBus(cfg, d, maps[d]) for d in maps]
        for b in buses:
            await b.__aenter__()
        try:
            for b in buses:
                assert await b.wait_connected(5)
            maps["a"].add_point((2, 8), 0.9, "a")
            await buses[0].publish_state((0, 0), target=(2, 8))
            await until(lambda: (2, 8) in maps["b"].found and "a" in maps["b"].agents, 5, "share")
            async with OperatorClient(cfg) as op:
                await op.start('name = "m"\n')
                cmd = await anext(aiter(buses[1].commands()))
                assert cmd.action == "start"
        finally:
            for b in buses:
                await b.close()


async def test_mosquitto_restarts_on_its_port_and_is_gone_after_close(until):
    if find_mosquitto() is None:
        pytest.skip("mosquitto not installed")
    import socket

    def accepts(port: int) -> bool:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return True
        except OSError:
            return False

    broker = await EmbeddedBroker(kind="mosquitto").start()
    port = broker.port
    assert accepts(port)
    await broker.stop()
    assert not accepts(port)
    await broker.start()
    assert broker.port == port and accepts(port)
    await broker.close()
    assert not accepts(port)


def test_unknown_kind_is_one_clear_error():
    with pytest.raises(ConfigError, match="broker kind must be one of auto, mosquitto, amqtt"):
        EmbeddedBroker(kind="rabbit")


def test_embedded_mosquitto_does_not_outlive_a_killed_simulation(tmp_path):
    """SIGKILL of the process that started it (no stop(), no clean-up of any kind): the
    broker goes with it (parent-death signal), never left listening as an orphan."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from companion.bus.broker import _die_with_us

    if find_mosquitto() is None or not _die_with_us():
        pytest.skip("needs mosquitto and setpriv (Linux)")
    code = (
        "import asyncio, sys, time\n"
        "from companion.bus import EmbeddedBroker\n"
        "async def main():\n"
        "    b = await EmbeddedBroker(kind='mosquitto').start()\n"
        "    print(b._proc.pid, flush=True)\n"
        "    time.sleep(60)\n"
        "asyncio.run(main())\n"
    )
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        broker_pid = int(child.stdout.readline())
        os.kill(broker_pid, 0)  # running
        child.send_signal(signal.SIGKILL)
        child.wait(10)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                os.kill(broker_pid, 0)
            except ProcessLookupError:
                break
            with open(f"/proc/{broker_pid}/stat") as f:  # reaped by init, or a zombie of it
                if f.read().split()[2] == "Z":
                    break
            time.sleep(0.05)
        else:
            os.kill(broker_pid, signal.SIGKILL)
            pytest.fail("the broker outlived the process that started it")
    finally:
        if child.poll() is None:
            child.kill()

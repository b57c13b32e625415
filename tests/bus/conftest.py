"""Fixtures of the bus tests: a real Mosquitto (open, and a secured one), configs, waits."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable

import pytest

from companion.bus import BusConfig, Keyring
from tests.brokers import Mosquitto, have_mosquitto, make_tls, mosquitto_fixture  # noqa: F401

DRONES = ("d1", "d2", "d3")
PASSWORDS = {"d1": "pw-d1", "d2": "pw-d2", "d3": "pw-d3", "operator": "pw-op"}
# the deploy/mosquitto ACL, inlined so the test proves exactly what we ship
ACL_FILE = "deploy/mosquitto/acl"


@pytest.fixture(autouse=True)
def _own_state_dir(tmp_path, monkeypatch):
    """Every test persists the bus state (replay state, clock) in a directory of its own."""
    monkeypatch.delenv("STATE_DIRECTORY", raising=False)
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xdg-state"))


@pytest.fixture(scope="session")
def mosquitto(mosquitto_fixture):  # noqa: F811
    return mosquitto_fixture


@pytest.fixture(scope="session")
def keyring() -> Keyring:
    return Keyring.generate(DRONES)


@pytest.fixture
def mission(request) -> str:
    """A mission name of its own per test, so tests sharing a broker never see each other."""
    return "t" + str(abs(hash(request.node.nodeid)) % 10**8)


@pytest.fixture
def make_cfg(mosquitto, keyring, mission) -> Callable[..., BusConfig]:
    def make(**kw) -> BusConfig:
        base = dict(
            host="127.0.0.1",
            port=mosquitto.port,
            mission=mission,
            keyring=keyring,
            digest_period_s=0.5,
            stale_timeout_s=2.0,
            repair_jitter_s=0.05,
            reconnect_min_s=0.05,
            reconnect_max_s=0.5,
            connect_timeout_s=3.0,
        )
        base.update(kw)
        return BusConfig(**base)

    return make


@pytest.fixture(scope="module")
def secure_broker(tmp_path_factory):
    """Mosquitto with passwords, the shipped per-drone ACL, and a TLS listener."""
    if not have_mosquitto():
        pytest.skip("mosquitto not installed")
    from pathlib import Path

    d = tmp_path_factory.mktemp("secure-mq")
    acl = (Path(__file__).resolve().parents[2] / ACL_FILE).read_text()
    with Mosquitto(d, passwords=PASSWORDS, acl=acl, tls=make_tls(d)) as mq:
        yield mq


async def _until(
    pred: Callable[[], bool | Awaitable[bool]], timeout: float = 10.0, what: str = "condition"
) -> None:
    deadline = time.monotonic() + timeout
    while True:
        ok = pred()
        if asyncio.iscoroutine(ok):
            ok = await ok
        if ok:
            return
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.02)


@pytest.fixture
def until():
    """await until(lambda: ..., timeout, what): poll a condition."""
    return _until

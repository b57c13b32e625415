"""Fixtures shared by the mock-autopilot tests: a running MockSwarm and a raw client.

A test module sets ``SWARM_COUNT`` for more than one vehicle."""

import pytest

from sitl_harness.mock_autopilot import MockSwarm
from tests.mavlink.mockclient import HOME, SPEEDUP, Client


@pytest.fixture
def swarm(request):
    s = MockSwarm(
        count=getattr(request.module, "SWARM_COUNT", 1), home=HOME, speedup=SPEEDUP
    ).start()
    yield s
    s.stop()
    assert s.errors == 0  # nothing raised inside the mock's loop


@pytest.fixture
def gcs(swarm):
    c = Client(swarm.endpoint(0))
    assert c.wait("HEARTBEAT") is not None
    yield c
    c.close()

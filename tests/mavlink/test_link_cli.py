"""`swarm-companion link`: watch a mock vehicle; bad input exits 2 with one line."""

from __future__ import annotations

import socket

import pytest

from sitl_harness.mock_autopilot import MockSwarm
from swarm_companion.cli import main

pytestmark = pytest.mark.timeout(60)


def test_link_command_shows_telemetry(capsys):
    with MockSwarm(count=1, speedup=5.0) as swarm:
        rc = main(["link", swarm.endpoint(0), "--seconds", "1.5"])
    out = capsys.readouterr().out
    assert rc == 0
    assert f"connected: sysid {swarm.vehicles[0].sysid}" in out
    assert "mode=STABILIZE" in out and "link_ok=True" in out and "gps_fix=3" in out
    assert "bad_data=0" in out


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["link", "udpout:localhost"], "expected udpout:HOST:PORT"),
        (["link", "udpout:127.0.0.1:14550", "--flavour", "inav"], "unknown autopilot flavour"),
        (["link", "udpout:127.0.0.1:14550", "--signing-key", "abc"], "64 hex digits"),
        (["link", "udpout:127.0.0.1:14550", "--seconds", "-1"], "--seconds"),
    ],
)
def test_link_command_bad_input(argv, needle, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_link_command_nothing_answers(capsys):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        rc = main(["link", f"udpout:127.0.0.1:{s.getsockname()[1]}", "--connect-timeout", "0.5"])
    assert rc == 1 and "no heartbeat" in capsys.readouterr().err

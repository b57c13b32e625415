import os
from pathlib import Path

import pytest

from tests.brokers import mosquitto_fixture  # noqa: F401
from tests.web.cdp import find_chromium


@pytest.fixture
def artefacts(tmp_path) -> Path:
    """Where the browser tests keep their screenshots: $WEB_TEST_ARTEFACTS if set (CI
    uploads it), else the test's tmp folder."""
    base = os.environ.get("WEB_TEST_ARTEFACTS")
    path = Path(base) if base else tmp_path / "screenshots"
    path.mkdir(parents=True, exist_ok=True)
    return path


@pytest.fixture
def chromium() -> str:
    exe = find_chromium()
    if exe is None:
        pytest.skip("chromium is not installed (apt-get install chromium; scripts/test.sh does)")
    return exe


def small_mission(mission_id: str, drones: list[str]) -> str:
    """A mission TOML over a ~120 x 120 m area in Amatrice (a 6 x 6 grid of 20 m cells)."""
    text = f"""
[mission]
id = "{mission_id}"
[area]
polygon = [[42.6280, 13.2890], [42.6280, 13.2905], [42.6291, 13.2905], [42.6291, 13.2890]]
[grid]
cell_size = 20.0
[altitudes]
transit = 40.0
cover = 30.0
"""
    for i, d in enumerate(drones, start=1):
        text += f'[[drones]]\nid = "{d}"\nsysid = {i}\n'
    return text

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

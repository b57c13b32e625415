"""A companion without a camera source does not load the perception stack (issue 16):
checked in a fresh interpreter, whose sys.modules tells what was imported. (The
start-up check ``companion.perception.perception_needed`` lives in that module, which
imports numpy only; the stack is OpenCV, torch and the detector/DAN models.)"""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

SCRIPT = """
import asyncio, dataclasses, json, sys
import swarm_companion.cli  # the entry point of `swarm-companion run`
import companion.autopilot.pymavlink_backend, companion.bus, companion.supervisor
from companion.config import ServiceConfig, load_mission_for
from companion.perception import perception_needed
from companion.service import Companion
from tests.service.fault_rig import mission_toml

cfg = ServiceConfig()
cfg = dataclasses.replace(
    cfg,
    drone=dataclasses.replace(cfg.drone, id="d1"),
    planner=dataclasses.replace(cfg.planner, policy="bottleneck"),
)
mission = load_mission_for(cfg, text=mission_toml(), source="test", files=False)
comp = Companion(cfg, mission)
comp._use_mission(mission)  # grid, policy, survey routes, shared map
assert not perception_needed(cfg, mission)  # what run() checks before loading weights
asyncio.run(comp._perception_loop())  # no camera source: returns at once
if sys.argv[1:] == ["--with-perception"]:
    import models.detector  # the control: the check sees the stack when it is there
print(json.dumps(sorted(m for m in sys.modules if m.split(".")[0] in ("cv2", "torch")
                        or m in ("models.detector", "models.dan", "models.tiling"))))
"""


def loaded(*args: str) -> list[str]:
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT, *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,  # a loaded 2-core box: torch alone takes a while to import
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_companion_without_a_camera_does_not_import_the_perception_stack():
    assert loaded() == []


def test_the_check_sees_the_perception_stack_when_it_is_loaded():
    mods = loaded("--with-perception")
    assert "models.detector" in mods and "torch" in mods

"""`swarm-companion harness scene | sequence | camera`: outputs, bad input exits 2."""

import json
import re
import threading
import time
import urllib.request

import cv2
import numpy as np
import pytest

from sitl_harness.sequences import read_mot
from swarm_companion.cli import main


def test_harness_scene_writes_image_and_ground_truth(tmp_path, capsys):
    out = tmp_path / "town" / "scene.png"
    assert (
        main(
            [
                "harness",
                "scene",
                "--seed",
                "4",
                "--size",
                "60,40",
                "--gsd",
                "0.2",
                "--overlay",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    img = cv2.imread(str(out))
    assert img.shape == (200, 300, 3)
    doc = json.loads(out.with_suffix(".json").read_text())
    assert doc["gsd"] == 0.2 and doc["size_m"] == [60.0, 40.0] and doc["buildings"]
    b = doc["buildings"][0]
    assert b["class"] in ("healthy", "damaged") and len(b["footprint_latlon"]) == len(
        b["footprint_en"]
    )
    assert (tmp_path / "town" / "scene_overlay.png").exists()
    assert f"{len(doc['buildings'])} buildings" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv",
    [
        ["harness", "scene", "--size", "10,x"],
        ["harness", "scene", "--gsd", "-1"],
        ["harness", "scene", "--out", "scene.tiff"],
        ["harness", "sequence", "--size", "big"],
        ["harness", "sequence", "--count", "0"],
        ["harness", "camera", "--fps", "0"],
    ],
)
def test_bad_input_exits_2(argv, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("swarm-companion: error: ")


def test_harness_sequence_writes_mot_folders(tmp_path):
    assert (
        main(
            [
                "harness",
                "sequence",
                "--seed",
                "5",
                "--count",
                "2",
                "--frames",
                "6",
                "--size",
                "128,96",
                "--mode",
                "low_fps",
                "--drop-prob",
                "0",
                "--scene-size",
                "70,70",
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    dirs = sorted(p.name for p in tmp_path.iterdir())
    assert dirs == ["SYN-0005-low_fps", "SYN-0006-low_fps"]
    seq = read_mot(tmp_path / dirs[0])
    assert len(seq) == 6 and seq.fps == 2.0 and (seq.width, seq.height) == (128, 96)
    assert all(f.image is not None and f.image.shape == (96, 128, 3) for f in seq.frames)


def test_harness_camera_serves_mjpeg(capsys):
    result = {}
    t = threading.Thread(
        target=lambda: result.setdefault(
            "rc",
            main(
                [
                    "harness",
                    "camera",
                    "--seed",
                    "2",
                    "--fps",
                    "10",
                    "--duration",
                    "3",
                    "--scene-size",
                    "90,90",
                ]
            ),
        )
    )
    t.start()
    url = None
    deadline = time.monotonic() + 30
    while url is None and time.monotonic() < deadline:
        m = re.search(r"snapshot: (http://\S+)\)", capsys.readouterr().out)
        url = m.group(1) if m else None
        time.sleep(0.1)
    assert url, "the command did not print its URL"
    data = urllib.request.urlopen(url, timeout=10).read()
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (480, 640, 3) and img.std() > 5
    t.join(30)
    assert result == {"rc": 0}

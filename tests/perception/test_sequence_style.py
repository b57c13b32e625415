"""Flown sequences over varied scene styles (sitl_harness.sequences.sequence_scene, opt-in
``style``): the default stays bit for bit the old sequences; a style changes the town and
its look, never the flight."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from sitl_harness.errors import HarnessError
from sitl_harness.sequences import generate_sequence, make_sequences, sequence_scene
from swarm_companion import cli

SMALL = {"size_m": (80.0, 80.0)}
# sha256 of the frames and ground truth of generate_sequence(3, 4, mode="fast_turn") over
# generate_scene(3, size_m=(80, 80)), computed with the code before styles existed
# (commit 83b5e18; numpy / OpenCV of the project venv)
LEGACY_SHA256 = "9402059791d5139b73e93824a2b0ea9019a465eb13a8d53269b778492cad829a"


def _digest(seq) -> str:
    h = hashlib.sha256()
    for f in seq.frames:
        if f.image is not None:
            h.update(f.image.tobytes())
        for g in f.gt:
            key = (g.id, g.cls, *(round(v, 3) for v in (g.x, g.y, g.w, g.h, g.visibility)))
            h.update(repr(key).encode())
    return h.hexdigest()


def test_the_default_is_the_old_sequence_bit_for_bit():
    seq = generate_sequence(3, 4, mode="fast_turn", scene_kwargs=SMALL)
    assert _digest(seq) == LEGACY_SHA256
    assert seq.name == "SYN-0003-fast_turn" and "style" not in seq.meta
    same = generate_sequence(3, 4, mode="fast_turn", scene_kwargs=SMALL, style=None)
    assert _digest(same) == LEGACY_SHA256


def test_a_style_changes_the_town_and_look_not_the_flight():
    plain = generate_sequence(3, 4, mode="fast_turn", scene_kwargs=SMALL)
    varied = generate_sequence(3, 4, mode="fast_turn", scene_kwargs=SMALL, style=0)
    again = generate_sequence(3, 4, mode="fast_turn", scene_kwargs=SMALL, style=0)
    other = generate_sequence(3, 4, mode="fast_turn", scene_kwargs=SMALL, style=7)
    assert varied.name == "SYN-0003-fast_turn-s0" and varied.meta["style"] == 0
    assert [f.pose for f in varied.frames] == [f.pose for f in plain.frames]
    assert _digest(varied) == _digest(again)  # reproducible
    assert len({_digest(s) for s in (plain, varied, other)}) == 3
    shown = [f for f in varied.frames if f.image is not None]
    assert shown and all(f.gt for f in shown)
    for f, p in zip(varied.frames, plain.frames, strict=True):
        if f.image is not None and p.image is not None:
            assert np.abs(f.image.astype(int) - p.image.astype(int)).mean() > 5


def test_style_scenes_differ_per_seed_and_keep_their_ground_truth():
    a, b = sequence_scene(1, 0, **SMALL), sequence_scene(2, 0, **SMALL)
    assert a.buildings and b.buildings and not np.array_equal(a.image, b.image)
    assert sequence_scene(1, 0, **SMALL).image.tobytes() == a.image.tobytes()
    with pytest.raises(HarnessError):
        sequence_scene(1, -1, **SMALL)


def test_make_sequences_styles_every_mode_of_a_seed_alike():
    seqs = make_sequences([4], 2, ("normal", "low_fps"), progress=False, style=2)
    assert [s.meta["style"] for s in seqs] == [2, 2] and seqs[0].scene is seqs[1].scene


def test_harness_sequence_style_flag(tmp_path, capsys):
    argv = ["harness", "sequence", "--seed", "5", "--frames", "3", "--scene-size", "60,60"]
    assert cli.main([*argv, "--style", "varied", "--out", str(tmp_path)]) == 0
    out = tmp_path / "SYN-0005-normal-s0"
    assert json.loads((out / "meta.json").read_text())["style"] == 0
    assert (out / "gt" / "gt.txt").read_text().strip()
    capsys.readouterr()
    assert cli.main([*argv, "--style", "-3", "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--style" in err

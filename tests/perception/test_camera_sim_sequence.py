"""Flown sequences: flight, modes, MOT-challenge files (round trip and motmetrics' reader)."""

import configparser
import math

import numpy as np
import pytest

from geo import Camera
from sitl_harness.errors import HarnessError
from sitl_harness.scene import generate_scene
from sitl_harness.sequences import MOT_CLASSES, generate_sequence, read_mot, write_mot


@pytest.fixture(scope="module")
def scene():
    return generate_scene(31, size_m=(100.0, 100.0))


@pytest.fixture(scope="module")
def cam():
    return Camera.from_fov(160, 120, 70.0)


@pytest.fixture(scope="module")
def seq(scene, cam):
    return generate_sequence(
        7, 40, fps=10.0, altitude=25.0, speed=8.0, scene=scene, camera=cam, drop_prob=0.1
    )


def test_sequence_shape_stamps_and_motion(seq, scene):
    assert len(seq) == 40 and seq.fps == 10.0 and (seq.width, seq.height) == (160, 120)
    assert [f.index for f in seq.frames] == list(range(40))
    assert [f.stamp for f in seq.frames] == pytest.approx([k / 10 for k in range(40)])
    assert 0 < sum(f.dropped for f in seq.frames) < 15
    pos = np.array([scene.to_local(p.lat, p.lon) for p in seq.poses])
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    assert step.max() <= 8.0 / 10 + 1e-6 and step.mean() > 0.3  # flies, never faster than cruise
    assert all(abs(p.roll) < 0.6 and abs(p.pitch) < 0.6 and p.height == 25.0 for p in seq.poses)
    assert sum(len(f.gt) for f in seq.frames if not f.dropped) > 0


def test_same_seed_same_sequence(scene, cam):
    a = generate_sequence(3, 8, scene=scene, camera=cam)
    b = generate_sequence(3, 8, scene=scene, camera=cam)
    for fa, fb in zip(a.frames, b.frames, strict=True):
        assert fa.pose == fb.pose and fa.gt == fb.gt
        assert (fa.image is None and fb.image is None) or np.array_equal(fa.image, fb.image)


def test_low_fps_samples_the_same_flight_and_fast_turn_turns_faster(scene, cam):
    kw = dict(scene=scene, camera=cam, drop_prob=0.0, blur=False, noise=False, jpeg_quality=None)
    normal = generate_sequence(5, 41, **kw)
    low = generate_sequence(5, 9, mode="low_fps", **kw)
    assert normal.fps == 10.0 and low.fps == 2.0
    for k, f in enumerate(low.frames):  # 2 fps frame k is 10 fps frame 5k
        p, q = f.pose, normal.frames[5 * k].pose
        assert (p.lat, p.lon, p.yaw) == pytest.approx((q.lat, q.lon, q.yaw), abs=1e-9)

    def yaw_steps(s):
        y = np.array([p.yaw for p in s.poses])
        return np.abs((np.diff(y) + math.pi) % (2 * math.pi) - math.pi)

    fast = generate_sequence(5, 41, mode="fast_turn", **kw)
    assert fast.meta["yaw_rate"] == 2.0 and fast.meta["free_yaw"]
    # the nose swings at up to 2 rad/s (0.2 rad a frame), the normal flight turns at 0.6
    assert yaw_steps(normal).max() <= 0.06 + 1e-9
    assert yaw_steps(fast).max() > 0.15


def test_mot_directory_round_trip(seq, tmp_path):
    out = write_mot(seq, tmp_path)
    assert out == tmp_path / seq.name
    info = configparser.ConfigParser()
    info.read(out / "seqinfo.ini")
    s = info["Sequence"]
    assert (
        s["imDir"],
        s["seqLength"],
        s["frameRate"],
        s["imWidth"],
        s["imHeight"],
        s["imExt"],
    ) == ("img1", "40", "10", "160", "120", ".jpg")
    images = sorted(p.name for p in (out / "img1").iterdir())
    assert images == [f"{f.index + 1:06d}.jpg" for f in seq.frames if not f.dropped]
    lines = (out / "gt" / "gt.txt").read_text().splitlines()
    assert len(lines) == sum(len(f.gt) for f in seq.frames)
    for line in lines:
        v = line.split(",")
        assert len(v) == 9 and v[6] == "1" and int(v[7]) in MOT_CLASSES.values()
    back = read_mot(out)
    assert len(back) == 40 and back.fps == 10.0
    for a, b in zip(seq.frames, back.frames, strict=True):
        assert a.dropped == b.dropped and a.stamp == pytest.approx(b.stamp)
        if a.dropped:
            continue
        assert np.array_equal(a.image, b.image)  # the JPEG bytes are written as they are
        assert [(g.id, g.cls) for g in a.gt] == [(g.id, g.cls) for g in b.gt]
        for g, h in zip(a.gt, b.gt, strict=True):
            assert (g.x, g.y, g.w, g.h, g.visibility) == pytest.approx(
                (h.x, h.y, h.w, h.h, h.visibility), abs=0.01
            )
        assert (a.pose.lat, a.pose.lon, a.pose.yaw) == pytest.approx(
            (b.pose.lat, b.pose.lon, b.pose.yaw), abs=1e-6
        )


@pytest.mark.filterwarnings("ignore:Operation with tuple is deprecated")  # motmetrics vs pandas 3
def test_gt_is_readable_by_motmetrics(seq, tmp_path):
    mm = pytest.importorskip("motmetrics")
    out = write_mot(seq, tmp_path)
    df = mm.io.loadtxt(str(out / "gt" / "gt.txt"), fmt="mot15-2D")
    first = next(f for f in seq.frames if f.gt)
    g = first.gt[0]
    row = df.loc[(first.index + 1, g.id)]  # motmetrics turns MOT's 1-based X, Y 0-based
    assert (row["X"], row["Y"], row["Width"], row["Height"]) == pytest.approx(
        (g.x, g.y, g.w, g.h), abs=0.01
    )
    assert len(df) == sum(len(f.gt) for f in seq.frames)


def test_malformed_mot_and_bad_arguments(tmp_path, scene):
    with pytest.raises(HarnessError, match="seqinfo"):
        read_mot(tmp_path)
    (tmp_path / "gt").mkdir()
    (tmp_path / "seqinfo.ini").write_text(
        "[Sequence]\nname=x\nseqLength=2\nframeRate=5\nimWidth=4\nimHeight=4\n"
    )
    (tmp_path / "gt" / "gt.txt").write_text("1,2,3\n")
    with pytest.raises(HarnessError, match="gt.txt:1"):
        read_mot(tmp_path)
    (tmp_path / "seqinfo.ini").write_text(
        "[Sequence]\nseqLength=1000000000\nframeRate=5\nimWidth=4\nimHeight=4\n"
    )
    with pytest.raises(HarnessError, match="implausible"):
        read_mot(tmp_path)
    with pytest.raises(HarnessError, match="mode"):
        generate_sequence(0, 5, mode="sideways", scene=scene)
    with pytest.raises(HarnessError):
        generate_sequence(0, 0, scene=scene)

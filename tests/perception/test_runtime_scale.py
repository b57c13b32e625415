"""The runtime at the model's scale: each frame's metres per pixel from the camera model and
the drone's height, resampled and tiled (models.tiling.detect), detections in the frame's
pixels, no 64-box cap; the simulation's 640 x 480 frame at 40 m detects as before."""

from types import SimpleNamespace as NS

import numpy as np
import pytest
import torch

from companion.perception import Perception, Pipeline, frame_mpp
from geo import Camera, CoverageGrid, Pose
from models.detector import GENERATED_MPP
from models.sort import iou

torch.set_num_threads(1)
CAM = Camera.from_fov(640, 480, 70.0)  # the simulation's camera


@pytest.fixture(scope="module")
def pipeline():
    return Pipeline(threads=1)


@pytest.fixture(scope="module")
def frames():
    from sitl_harness.sequences import make_sequences

    return make_sequences([1007], 30, ("normal",), progress=False, drop_prob=0.0)[0].frames


def test_frame_scale_from_camera_and_height():
    assert frame_mpp(CAM, Pose(37.0, 37.0, 40.0), 640) == pytest.approx(GENERATED_MPP / 2, rel=2e-3)
    assert frame_mpp(CAM, Pose(37.0, 37.0, 80.0), 640) == pytest.approx(GENERATED_MPP, rel=2e-3)
    # a stream at half the calibration's width: twice the metres per pixel
    assert frame_mpp(CAM, Pose(37.0, 37.0, 40.0), 320) == pytest.approx(GENERATED_MPP, rel=2e-3)
    for pose in (None, Pose(37.0, 37.0, 0.0), Pose(37.0, 37.0, float("nan"))):
        assert frame_mpp(CAM, pose, 640) is None


def test_perception_hands_each_frame_its_scale_and_keeps_the_last_without_a_pose():
    class Recording:
        def __init__(self):
            self.mpps = []

        def step(self, image, mpp=None):
            self.mpps.append(mpp)
            return []

    poses = {1.0: Pose(37.0, 37.0, 40.0), 2.0: Pose(37.0, 37.0, 60.0)}
    rec = Recording()
    grid = CoverageGrid.from_origin(36.999, 36.999, 12, 12, 20.0)
    p = Perception("unused", CAM, grid, poses.get, pipeline=rec)
    frame = np.zeros((480, 640, 3), np.uint8)
    for stamp in (1.0, 2.0, 3.0):  # no pose at 3.0: the last known scale
        assert p._work(NS(take=lambda timeout, s=stamp: (frame, s))) == []
    assert rec.mpps == pytest.approx([CAM.gsd(40.0), CAM.gsd(60.0), CAM.gsd(60.0)])
    never = Perception("unused", CAM, grid, lambda s: None, pipeline=Recording())
    never._work(NS(take=lambda timeout: (frame, 1.0)))
    assert never.pipeline.mpps == [None]  # no scale known yet: the frame as a whole


def test_simulation_frame_detects_as_the_squashed_frame_did(pipeline, frames):
    """640 x 480 up to 56 m is within the scales the shipped model learnt whole
    (SCALE_BAND): detected whole, exactly as the old runtime did; coarser, tiled."""
    assert pipeline.fits_whole(640, 480, CAM.gsd(40.0))
    assert pipeline.fits_whole(640, 480, CAM.gsd(30.0))
    assert pipeline.fits_whole(640, 480, CAM.gsd(5.0))  # climbing: less ground than one input
    assert not pipeline.fits_whole(640, 480, CAM.gsd(120.0))  # 3x the model's scale
    assert not pipeline.fits_whole(1920, 1440, CAM.gsd(40.0))  # a big sharp frame: tiled
    assert not pipeline.fits_whole(640, 360, CAM.gsd(40.0))  # another aspect ratio
    n = 0
    for f in frames[::6]:
        mpp = frame_mpp(CAM, f.pose, 640)
        at_scale, af = pipeline.detect(f.image, mpp)
        whole, wf = pipeline.detect(f.image, None)
        assert np.array_equal(at_scale.boxes, whole.boxes)
        assert np.array_equal(at_scale.classes, whole.classes)
        assert torch.equal(af, wf)
        n += len(whole)
    assert n >= 10


@pytest.fixture(scope="module")
def wide():
    """A 1920 x 1440 camera 120 m over a generated town: 0.0875 m/px, as the simulation's
    frame at 40 m, across 168 x 126 m."""
    from sitl_harness.camera import SimCamera
    from sitl_harness.scene import generate_scene

    scene = generate_scene(1007)
    cam = Camera.from_fov(1920, 1440, 70.0)
    lat, lon = scene.to_latlon(0.0, 0.0)
    frame = SimCamera(scene, cam, seed=3, drop_prob=0.0).render(Pose(float(lat), float(lon), 120.0))
    return cam, frame


def test_large_frame_is_tiled_detections_in_its_pixels_no_64_cap(pipeline, wide):
    """Four copies of the wide frame side by side (3840 x 2880) hold over 64 buildings:
    resampled to 1920 x 1440 and cut into 20 tiles, they are found where they are in the
    big frame; squashed to 320 x 240 as the runtime did before, hardly any."""
    cam, f = wide
    w, h = 1920, 1440
    whole = [
        (b.x, b.y, b.w, b.h)
        for b in f.gt
        if b.visibility >= 0.5 and b.x > 2 and b.y > 2 and b.x + b.w < w - 2 and b.y + b.h < h - 2
    ]
    gt = np.array(
        [(x + dx, y + dy, bw, bh) for dx in (0, w) for dy in (0, h) for x, y, bw, bh in whole],
        np.float32,
    )
    big = np.tile(f.image, (2, 2, 1))
    mpp = frame_mpp(cam, f.pose, w)
    assert mpp == pytest.approx(GENERATED_MPP / 2, rel=2e-3) and len(gt) >= 40
    dets, feats = pipeline.detect(big, mpp)
    assert len(dets) > 64 and feats.shape == (len(dets), pipeline.dan.feat_dim)
    x, y, bw, bh = dets.boxes.T
    assert x.min() >= 0 and y.min() >= 0 and (x + bw).max() <= 2 * w and (y + bh).max() <= 2 * h
    recall = (iou(gt, dets.boxes).max(1) >= 0.5).mean()
    assert recall >= 0.85, f"recall {recall:.2f} of {len(gt)}"
    squashed = pipeline.detect(big, None)[0]
    assert (iou(gt, squashed.boxes).max(1, initial=0) >= 0.5).mean() < 0.25


def test_max_detections_keeps_the_best(wide):
    cam, f = wide
    full = Pipeline(threads=1)
    capped = Pipeline(threads=1, max_detections=5)
    mpp = frame_mpp(cam, f.pose, 1920)
    dets, few = full.detect(f.image, mpp)[0], capped.detect(f.image, mpp)[0]
    assert len(dets) > 5 and len(few) == 5
    assert np.allclose(few.scores, np.sort(dets.scores)[::-1][:5])

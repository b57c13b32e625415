"""Varied generated scenes (SceneStyle), sensor effects and labelled stills."""

from __future__ import annotations

import numpy as np
import pytest

from models.labelled import load_labelled
from sitl_harness.errors import HarnessError
from sitl_harness.scene import (
    DAMAGE_KINDS,
    LABELS,
    SceneStyle,
    SensorEffects,
    apply_sensor,
    generate_scene,
)
from sitl_harness.sequences import make_stills, write_stills_coco


def only(kind: str) -> tuple[float, ...]:
    return tuple(1.0 if k == kind else 0.0 for k in DAMAGE_KINDS)


def test_style_none_is_the_legacy_scene_and_a_style_changes_it():
    a = generate_scene(4, size_m=(50.0, 50.0), gsd=0.2)
    b = generate_scene(4, size_m=(50.0, 50.0), gsd=0.2, style=None)
    c = generate_scene(4, size_m=(50.0, 50.0), gsd=0.2, style=SceneStyle())
    assert np.array_equal(a.image, b.image)
    assert not np.array_equal(a.image, c.image)
    d = generate_scene(4, size_m=(50.0, 50.0), gsd=0.2, style=SceneStyle())
    assert np.array_equal(c.image, d.image)  # a style is as deterministic as the legacy look


@pytest.mark.parametrize(
    ("kind", "label"),
    [("burn", "collapse"), ("flood", "water"), ("partial", "collapse"), ("collapse", "rubble")],
)
def test_each_damage_kind_leaves_its_mark(kind, label):
    s = generate_scene(
        7, size_m=(60.0, 60.0), gsd=0.2, damaged_fraction=1.0, style=SceneStyle(damage=only(kind))
    )
    assert s.buildings and all(b.cls == "damaged" for b in s.buildings)
    assert (s.labels == LABELS[label]).any()


def test_healthy_only_scene_has_no_damage_marks_and_flood_share_draws_water():
    s = generate_scene(8, size_m=(60.0, 60.0), gsd=0.2, damaged_fraction=0.0, style=SceneStyle())
    assert not np.isin(s.labels, [LABELS["collapse"], LABELS["rubble"]]).any()
    assert not (s.labels == LABELS["water"]).any()
    wet = generate_scene(
        8, size_m=(60.0, 60.0), gsd=0.2, damaged_fraction=0.0, style=SceneStyle(flood=0.3)
    )
    share = (wet.labels == LABELS["water"]).mean()
    assert 0.05 < share < 0.4
    # flood water never covers a roof of the (healthy, dry) buildings
    assert (wet.labels == LABELS["roof"]).sum() == pytest.approx(
        (s.labels == LABELS["roof"]).sum(), rel=0.05
    )


@pytest.mark.parametrize(
    "kw", [{"damage": (1.0, 1.0)}, {"damage": (0.0,) * 5}, {"flood": 1.0}, {"trees": -1.0}]
)
def test_bad_style_is_one_harness_error(kw):
    with pytest.raises(HarnessError, match="scene style"):
        SceneStyle(**kw)


def test_sensor_effects():
    img = generate_scene(2, size_m=(30.0, 30.0), gsd=0.2).image
    rng = np.random.default_rng(0)
    assert np.array_equal(apply_sensor(img, SensorEffects(), rng), img)
    dark = apply_sensor(img, SensorEffects(gain=0.5), rng)
    assert dark.mean() < 0.6 * img.mean()
    blurred = apply_sensor(img, SensorEffects(blur=2.0), rng)
    assert (
        np.abs(np.diff(blurred.astype(float), axis=1)).mean()
        < 0.7 * np.abs(np.diff(img.astype(float), axis=1)).mean()
    )
    jpeg = apply_sensor(img, SensorEffects(jpeg=30), rng)
    assert jpeg.shape == img.shape and not np.array_equal(jpeg, img)


def test_stills_are_labelled_frames_at_their_scale(tmp_path):
    stills = make_stills([1, 2], size_m=(40.0, 40.0), gsd=(0.2, 0.5), progress=False)
    again = make_stills([1], size_m=(40.0, 40.0), gsd=(0.2, 0.5), progress=False)
    assert np.array_equal(stills[0].image, again[0].image)
    for f in stills:
        h, w = f.image.shape[:2]
        assert 0.2 <= f.mpp <= 0.5 + 1e-9
        assert w * f.mpp == pytest.approx(40.0, rel=0.02)
        assert f.gt and len(f.gt) == len(f.polygons)
        for g, (poly,) in zip(f.gt, f.polygons, strict=True):
            assert 0 <= g.x and g.x + g.w <= w and 0 <= g.y and g.y + g.h <= h
            assert poly[:, 0].min() == pytest.approx(g.x)
    labels = write_stills_coco(stills, tmp_path / "stills")
    back = load_labelled(f"coco:{labels}")
    frames = list(back.frames())
    assert [f.mpp for f in frames] == pytest.approx([f.mpp for f in stills])
    assert [len(f.gt) for f in frames] == [len(f.gt) for f in stills]
    assert back.summary()["damaged"] == sum(g.cls == "damaged" for f in stills for g in f.gt)

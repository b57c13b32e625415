"""Synthetic disaster scene: determinism, ground truth, and what damage looks like."""

import cv2
import numpy as np
import pytest

from sitl_harness.errors import HarnessError
from sitl_harness.scene import LABELS, generate_scene


def footprint_mask(scene, b, dilate_m: float = 0.0) -> np.ndarray:
    m = np.zeros(scene.labels.shape, np.uint8)
    x, y = scene.local_to_pixel(b.footprint[:, 0], b.footprint[:, 1])
    cv2.fillPoly(m, [np.round(np.c_[x, y]).astype(np.int32)], 1)
    if dilate_m > 0:
        k = 2 * int(round(dilate_m / scene.gsd)) + 1
        m = cv2.dilate(m, np.ones((k, k), np.uint8))
    return m > 0


@pytest.fixture(scope="module")
def scenes():
    return [generate_scene(s, size_m=(100.0, 100.0)) for s in (11, 12, 13)]


def test_same_seed_same_scene_other_seed_other_scene():
    a = generate_scene(5, size_m=(60.0, 50.0))
    b = generate_scene(5, size_m=(60.0, 50.0))
    c = generate_scene(6, size_m=(60.0, 50.0))
    assert np.array_equal(a.image, b.image) and np.array_equal(a.labels, b.labels)
    assert [(x.id, x.cls) for x in a.buildings] == [(x.id, x.cls) for x in b.buildings]
    for x, y in zip(a.buildings, b.buildings, strict=True):
        assert np.array_equal(x.footprint, y.footprint)
    assert not np.array_equal(a.image, c.image)


def test_shape_gsd_and_orientation():
    s = generate_scene(1, size_m=(50.0, 30.0), gsd=0.2)
    assert s.image.shape == (150, 250, 3) and s.image.dtype == np.uint8
    assert s.labels.shape == (150, 250)
    assert s.size_m == pytest.approx((50.0, 30.0))
    # row 0 is the north edge, column 0 the west edge
    x, y = s.local_to_pixel(-25.0 + 0.1, 15.0 - 0.1)
    assert (round(float(x)), round(float(y))) == (0, 0)
    e, n = s.pixel_to_local(249, 149)
    assert (float(e), float(n)) == pytest.approx((24.9, -14.9))


def test_latlon_round_trip_and_axes():
    s = generate_scene(2, size_m=(40.0, 40.0), centre=(-35.3632, 149.1652))
    e, n = s.to_local(*s.centre)
    assert abs(e) < 1e-6 and abs(n) < 1e-6
    lat, lon = s.to_latlon(30.0, 100.0)
    assert lat > s.centre[0] and lon > s.centre[1]
    e, n = s.to_local(lat, lon)
    assert (e, n) == pytest.approx((30.0, 100.0), abs=1e-6)


def test_building_ground_truth(scenes):
    for s in scenes:
        assert len(s.buildings) >= 5
        assert len({b.id for b in s.buildings}) == len(s.buildings)
        n_dam = sum(b.cls == "damaged" for b in s.buildings)
        # the classes are drawn as exact counts before placement
        assert 0 < n_dam < len(s.buildings)
        w_m, h_m = s.size_m
        for b in s.buildings:
            assert b.cls in ("healthy", "damaged")
            assert b.footprint.ndim == 2 and b.footprint.shape[1] == 2 and len(b.footprint) >= 4
            assert np.all(np.abs(b.footprint[:, 0]) <= w_m / 2) and np.all(
                np.abs(b.footprint[:, 1]) <= h_m / 2
            )
            assert b.centre == pytest.approx(tuple(b.footprint.mean(axis=0)))
            inside = s.labels[footprint_mask(s, b)]
            if b.cls == "healthy":
                assert (inside == LABELS["roof"]).mean() > 0.9
            else:  # the footprint is roof, collapsed void or rubble
                built = np.isin(inside, [LABELS["roof"], LABELS["collapse"], LABELS["rubble"]])
                assert built.mean() > 0.9
                assert (inside == LABELS["collapse"]).mean() > 0.02


def test_damaged_fraction_and_count():
    s = generate_scene(3, size_m=(120.0, 120.0), n_buildings=10, damaged_fraction=0.3)
    assert len(s.buildings) == 10
    assert sum(b.cls == "damaged" for b in s.buildings) == 3
    assert all(
        b.cls == "healthy"
        for b in generate_scene(3, size_m=(80.0, 80.0), damaged_fraction=0.0).buildings
    )


def test_damaged_buildings_have_debris_outside_the_footprint(scenes):
    """Measured on the image (not only the label map): the ring 0.3..4 m outside the
    footprint is rough with rubble around damaged buildings, smooth ground around healthy."""
    rough = {"healthy": [], "damaged": []}
    rubble = {"healthy": [], "damaged": []}
    for s in scenes:
        gray = cv2.cvtColor(s.image, cv2.COLOR_BGR2GRAY).astype(np.float32)
        lap = np.abs(cv2.Laplacian(gray, cv2.CV_32F))
        for b in s.buildings:
            ring = footprint_mask(s, b, 4.0) & ~footprint_mask(s, b, 0.3)
            rough[b.cls].append(float(lap[ring].mean()))
            rubble[b.cls].append(float((s.labels[ring] == LABELS["rubble"]).mean()))
    # (a healthy building next to a damaged one may catch a few of its pieces)
    assert min(rubble["damaged"]) > 0.05 and max(rubble["healthy"]) < 0.02
    assert np.median(rough["damaged"]) > 1.4 * np.median(rough["healthy"])


def test_healthy_and_damaged_roofs_share_the_palette(scenes):
    """Not a colour switch: roof colours of the two classes overlap."""
    hist = {"healthy": np.zeros(64), "damaged": np.zeros(64)}
    means = {"healthy": [], "damaged": []}
    for s in scenes:
        for b in s.buildings:
            sel = footprint_mask(s, b) & (s.labels == LABELS["roof"])
            px = s.image[sel].astype(int) // 64
            hist[b.cls] += np.bincount(px[:, 0] * 16 + px[:, 1] * 4 + px[:, 2], minlength=64)
            means[b.cls].append(s.image[sel].mean(axis=0))
    p, q = hist["healthy"] / hist["healthy"].sum(), hist["damaged"] / hist["damaged"].sum()
    assert np.sum(np.sqrt(p * q)) > 0.7  # Bhattacharyya coefficient of the roof colours
    # no single colour channel threshold separates the classes well
    x = np.array(means["healthy"] + means["damaged"])
    y = np.array([0] * len(means["healthy"]) + [1] * len(means["damaged"]))
    best = 0.0
    for c in range(3):
        for t in np.unique(x[:, c]):
            acc = ((x[:, c] > t) == y).mean()
            best = max(best, acc, 1 - acc)
    assert best < 0.85


def test_bad_arguments_are_usage_errors():
    with pytest.raises(HarnessError):
        generate_scene(0, size_m=(0.0, 10.0))
    with pytest.raises(HarnessError):
        generate_scene(0, gsd=-1.0)
    with pytest.raises(HarnessError):
        generate_scene(0, damaged_fraction=1.5)


def test_buildings_vary_in_shape_size_roof_and_orientation(scenes):
    bs = [b for s in scenes for b in s.buildings]
    assert {b.shape for b in bs} == {"rect", "L"} and {b.roof for b in bs} == {
        "flat",
        "gable",
        "hip",
    }

    def area(p):
        x, y = p[:, 0], p[:, 1]
        return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))

    areas = [area(b.footprint) for b in bs]
    assert max(areas) > 3 * min(areas)
    edge = [b.footprint[1] - b.footprint[0] for b in bs]
    angles = {round(float(np.degrees(np.arctan2(d[1], d[0]))) % 90) for d in edge}
    assert len(angles) >= 4  # street-aligned in several grids, and some at any angle
    for cls in ("healthy", "damaged"):  # both classes draw from the same shapes
        assert {b.shape for b in bs if b.cls == cls} == {"rect", "L"}

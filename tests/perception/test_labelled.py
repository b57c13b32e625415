"""Labelled real-image formats (models/labelled.py): COCO, xBD, VIA parsed exactly; malformed
files are one ModelError line; splits; a VIA project straight into train/evaluate_detector."""

import json
import math

import numpy as np
import pytest
import torch

from models.errors import ModelError
from models.labelled import load_labelled, parse_class_map, parse_wkt
from tests.perception.labelled_fixtures import (
    draw_images,
    write_coco,
    write_images,
    write_via2,
    write_xbd,
)

torch.set_num_threads(1)


@pytest.fixture
def coco(tmp_path):
    images = draw_images(3, seed=1)
    names = write_images(tmp_path / "images", images)
    return write_coco(tmp_path / "labels.json", images, names, gsd=0.3), images


def test_coco_boxes_polygons_classes_scale_and_default_images_folder(coco):
    path, images = coco
    s = load_labelled(f"coco:{path}")
    assert s.format == "coco" and len(s) == 3 and s.image_dir == path.parent / "images"
    img, buildings = images[0]
    item = s.images[0]
    assert item.mpp == 0.3 and item.size == (320, 240)
    assert item.classes == [c for _, c in buildings]
    np.testing.assert_allclose(item.polygons[0][0], buildings[0][0])
    x0, y0 = buildings[0][0].min(0)
    x1, y1 = buildings[0][0].max(0)
    np.testing.assert_allclose(item.boxes[0], [x0, y0, x1 - x0, y1 - y0])
    (f, *_) = list(s.frames())
    assert f.image.shape == (240, 320, 3) and f.mpp == 0.3 and f.name == "img_00.png"
    assert [g.cls for g in f.gt] == item.classes and all(g.visibility == 1.0 for g in f.gt)
    summary = s.summary()
    assert summary["healthy"] + summary["damaged"] == sum(len(b) for _, b in images)


def test_coco_class_map_iscrowd_and_mpp_override(tmp_path):
    images = draw_images(2, seed=2)
    names = write_images(tmp_path, images)
    path = write_coco(
        tmp_path / "c.json", images, names, classes={"healthy": "building", "damaged": "collapsed"}
    )
    doc = json.loads(path.read_text())
    doc["annotations"][0]["iscrowd"] = 1
    path.write_text(json.dumps(doc))
    with pytest.raises(
        ModelError, match="class 'building' is neither healthy nor damaged; map it with --class-map"
    ):
        load_labelled(f"coco:{path}")
    s = load_labelled(f"coco:{path}", class_map=parse_class_map("Building=healthy"), mpp=0.5)
    assert s.images[0].classes[0] == "ignore" and s.images[0].mpp is None
    frame = next(s.frames())
    assert (
        frame.mpp == 0.5 and frame.gt[0].visibility == 0.0
    )  # ignore region: neither taught nor scored
    dropped = load_labelled(f"coco:{path}", class_map={"building": "skip"}, mpp=0.5)
    assert all(c in ("damaged", "ignore") for i in dropped.images for c in i.classes)
    assert dropped.skipped["class:building"] > 0


def test_xbd_layout_gsd_and_subtypes(tmp_path):
    images = draw_images(2, seed=3)
    labels = write_xbd(tmp_path / "tier1", images, gsd=0.42)
    f0 = sorted(labels.glob("*.json"))[0]
    doc = json.loads(f0.read_text())
    xy = doc["features"]["xy"]
    xy[0]["properties"]["subtype"] = "un-classified"
    xy[1]["properties"]["subtype"] = "minor-damage"
    del xy[2]["properties"]["subtype"]  # pre-disaster labels have none
    xy.append({"properties": {"feature_type": "road"}, "wkt": "POLYGON ((0 0, 1 0, 1 1, 0 0))"})
    f0.write_text(json.dumps(doc))
    s = load_labelled(f"xbd:{labels}")
    assert s.image_dir == tmp_path / "tier1" / "images" and len(s) == 2
    item = s.images[0]
    assert item.mpp == 0.42 and item.filename == "town_0000_00.png"
    assert item.classes[:3] == ["ignore", "damaged", "healthy"]
    assert s.skipped == {"feature_type:road": 1}
    one = load_labelled(f"xbd:{f0}", class_map={"minor-damage": "healthy"})
    assert len(one) == 1 and one.images[0].classes[1] == "healthy"


def test_via_project_with_camera_scale(tmp_path):
    images = draw_images(2, seed=4)
    names = write_images(tmp_path, images)
    path = write_via2(tmp_path / "via.json", images, names)
    s = load_labelled(f"via:{path}", camera=(60.0, 70.0))
    assert s.images[1].classes == [c for _, c in images[1][1]]
    np.testing.assert_allclose(s.images[1].polygons[0][0], images[1][1][0][0])
    f = next(s.frames())  # 320 px across 70 degrees at 60 m
    assert f.mpp == pytest.approx(2 * 60 * math.tan(math.radians(35)) / 320, rel=1e-3)


def test_wkt_polygons():
    (ring,) = parse_wkt("POLYGON ((1 2, 3 4, 5 6, 1 2), (0 0, 1 1, 1 0))")
    assert ring.shape == (4, 2)
    parts = parse_wkt("MULTIPOLYGON (((1 2, 3 4, 5 6)), ((7 8, 9 10, 11 12), (0 0, 1 1, 2 2)))")
    assert [p[0].tolist() for p in parts] == [[1, 2], [7, 8]]
    assert parse_wkt("POLYGON EMPTY") is None
    for bad in (
        "POLYGON ((1 2, 3 4))",
        "POINT (1 2)",
        "POLYGON ((1 2, 3 4, 5 6)",
        "POLYGON ((a b, 1 2, 3 4))",
    ):
        with pytest.raises(ValueError):
            parse_wkt(bad)


def _break(kind, tmp_path):
    images = draw_images(2, seed=5)
    names = write_images(tmp_path / "images", images)
    path = write_coco(tmp_path / "c.json", images, names, gsd=0.3)
    doc = json.loads(path.read_text())
    if kind == "missing image":
        doc["images"][1]["file_name"] = "nope.png"
    elif kind == "bad polygon":
        doc["annotations"][2]["segmentation"] = [[1, 2, 3]]
    elif kind == "bad bbox":
        doc["annotations"][2].pop("segmentation")
        doc["annotations"][2]["bbox"] = [1, 2, -3, 4]
    elif kind == "unknown class":
        doc["categories"][0]["name"] = "car"
    elif kind == "unknown image":
        doc["annotations"][0]["image_id"] = 99
    elif kind == "not coco":
        doc = {"hello": 1}
    path.write_text(json.dumps(doc))
    return f"coco:{path}"


@pytest.mark.parametrize(
    "kind, message",
    [
        ("missing image", "coco: c.json: image not found: .*nope.png"),
        ("bad polygon", r"coco: c.json: annotations\[2\]: bad polygon"),
        ("bad bbox", r"coco: c.json: annotations\[2\]: bad bbox"),
        ("unknown class", "coco: c.json: annotations.*class 'car' is neither healthy nor damaged"),
        ("unknown image", "unknown image_id 99"),
        ("not coco", "not a COCO file"),
    ],
)
def test_malformed_coco_is_one_line(tmp_path, kind, message):
    with pytest.raises(ModelError, match=message) as err:
        load_labelled(_break(kind, tmp_path))
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda f: f.update(wkt="POLYGON ((1 2, 3 4))"), r"xbd: .*features.xy\[0\]: bad polygon"),
        (
            lambda f: f["properties"].update(subtype="flooded"),
            "class 'flooded' is neither healthy nor damaged",
        ),
    ],
)
def test_malformed_xbd_is_one_line(tmp_path, edit, message):
    labels = write_xbd(tmp_path, draw_images(1, seed=6))
    f0 = next(labels.glob("*.json"))
    doc = json.loads(f0.read_text())
    edit(doc["features"]["xy"][0])
    f0.write_text(json.dumps(doc))
    with pytest.raises(ModelError, match=message) as err:
        load_labelled(f"xbd:{labels}")
    assert "\n" not in str(err.value)


def test_other_bad_inputs(tmp_path):
    with pytest.raises(ModelError, match="expected FORMAT:PATH"):
        load_labelled("yolo:x.json")
    with pytest.raises(ModelError, match="no such file"):
        load_labelled(f"coco:{tmp_path / 'none.json'}")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ModelError, match="not JSON"):
        load_labelled(f"coco:{tmp_path / 'bad.json'}")
    with pytest.raises(ModelError, match="images folder not found"):
        images = draw_images(1)
        load_labelled(
            f"coco:{write_coco(tmp_path / 'c.json', images, ['a.png'])}",
            images=tmp_path / "nowhere",
        )
    with pytest.raises(ModelError, match="class map"):
        parse_class_map("building=roof")


def test_split_is_deterministic_and_needs_two_images(coco, tmp_path):
    s = load_labelled(f"coco:{coco[0]}")
    train, val = s.split(0.34, seed=0)
    assert len(train) == 2 and len(val) == 1
    assert {i.filename for i in train.images} | {i.filename for i in val.images} == {
        i.filename for i in s.images
    }
    assert [i.filename for i in s.split(0.34, seed=0)[1].images] == [i.filename for i in val.images]
    with pytest.raises(ModelError, match="at least 2 images"):
        val.split(0.5)


def test_via_project_goes_straight_into_train_and_evaluate_detector(tmp_path):
    """Issue 15: a ViaProject raised TypeError: 'method' object is not iterable."""
    from models.detector import Detector
    from models.perception_train import evaluate_detector, train_detector
    from models.via import load_via

    images = draw_images(2, seed=7)
    names = write_images(tmp_path, images)
    project = load_via(write_via2(tmp_path / "via.json", images, names))
    model, stats = train_detector(
        project,
        steps=2,
        batch=2,
        input_size=(160, 120),
        crop=(96, 96),
        model=Detector((8, 8, 8, 8), 8),
        progress=False,
    )
    assert stats["frames"] == 2
    scores = evaluate_detector(model, project, (160, 120), threshold=0.99)
    assert scores["tp"] + scores["fn"] == sum(len(b) for _, b in images)

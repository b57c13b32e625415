"""VIA 2 / VIA 3 import: fixtures parsed exactly, images loaded, malformed files refused."""

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from models.errors import ModelError
from models.via import iter_via, load_via

DATA = Path(__file__).parent / "data"


def by_name(project):
    return {i.filename: i for i in project.images}


def test_via2_project_file():
    p = load_via(DATA / "via2_project.json")
    assert p.version == 2 and len(p) == 3 and p.image_dir == DATA
    imgs = by_name(p)
    np.testing.assert_array_equal(imgs["before_01.jpg"].boxes, [[12, 20, 40, 30], [66, 15, 44, 45]])
    assert imgs["before_01.jpg"].classes == ["healthy", "healthy"]
    np.testing.assert_array_equal(
        imgs["after_01.jpg"].boxes, [[10.5, 22.25, 44, 31.5], [64, 14, 44, 47]]
    )
    assert imgs["after_01.jpg"].classes == ["damaged", "healthy"]  # "Healthy": any case
    np.testing.assert_array_equal(
        imgs["after_01.jpg"].polygons[1], [[71, 14], [108, 20], [101, 58], [80, 61], [64, 50]]
    )
    assert imgs["empty.jpg"].boxes.shape == (0, 4) and imgs["empty.jpg"].classes == []
    assert p.skipped == {"shape:point": 1, "class:car": 1}
    assert imgs["before_01.jpg"].boxes.dtype == np.float32


def test_via1_export_with_checkboxes_circles_and_ellipses():
    p = load_via(DATA / "via1_export.json", class_attr="damage")  # the attribute is "Damage"
    (img,) = p.images
    assert img.filename == "street.png"
    np.testing.assert_array_equal(img.boxes, [[3, 4, 20, 10], [34, 24, 12, 12]])
    assert img.classes == ["damaged", "healthy"]  # "intact" is healthy
    assert p.skipped == {"class:{'damaged': True, 'intact': True}": 1}  # two boxes ticked


def test_via3_project_file():
    p = load_via(DATA / "via3_project.json")
    assert p.version == 3
    imgs = by_name(p)
    np.testing.assert_array_equal(imgs["site_a.jpg"].boxes, [[8, 9, 30, 20], [50, 10, 40, 34]])
    assert imgs["site_a.jpg"].classes == ["damaged", "healthy"]
    np.testing.assert_array_equal(imgs["site_b.jpg"].boxes, [[0.5, 1.5, 60.25, 40]])
    assert imgs["site_b.jpg"].classes == ["healthy"]
    assert p.skipped == {"shape:point": 1, "no class": 1}


def test_via3_file_paths(tmp_path):
    doc = json.loads((DATA / "via3_project.json").read_text())
    doc["file"]["1"].update(loc=3, src="photos/a.jpg")
    doc["file"]["2"].update(loc=2, src="http://example.org/b.jpg")
    (tmp_path / "p.json").write_text(json.dumps(doc))
    assert sorted(i.filename for i in load_via(tmp_path / "p.json").images) == [
        "photos/a.jpg",
        "site_b.jpg",
    ]


def test_loader_yields_images_boxes_classes(tmp_path):
    shutil.copy(DATA / "via3_project.json", tmp_path / "project.json")
    for name, shape in (("site_a.jpg", (60, 100, 3)), ("site_b.jpg", (50, 80, 3))):
        cv2.imwrite(str(tmp_path / name), np.full(shape, 128, np.uint8))
    got = list(iter_via(tmp_path / "project.json"))
    assert [g[0].shape for g in got] == [(60, 100, 3), (50, 80, 3)]
    assert [g[2] for g in got] == [["damaged", "healthy"], ["healthy"]]
    assert got[1][1].tolist() == [[0.5, 1.5, 60.25, 40.0]]
    frames = list(load_via(tmp_path / "project.json").frames())
    assert [f.index for f in frames] == [0, 1] and frames[0].image.shape == (60, 100, 3)
    g = frames[0].gt[1]
    assert (g.id, g.cls, g.x, g.y, g.w, g.h, g.visibility) == (
        2,
        "healthy",
        50.0,
        10.0,
        40.0,
        34.0,
        1.0,
    )
    (tmp_path / "site_b.jpg").unlink()
    with pytest.raises(ModelError, match="cannot read image .*site_b.jpg"):
        list(iter_via(tmp_path / "project.json"))


def v2(regions):
    return {"_via_img_metadata": {"a.jpg1": {"filename": "a.jpg", "size": 1, "regions": regions}}}


def rect(**kw):
    sa = {"name": "rect", "x": 1, "y": 2, "width": 3, "height": 4} | kw
    return {"shape_attributes": sa, "region_attributes": {"class": "damaged"}}


V3 = json.loads((DATA / "via3_project.json").read_text())


def v3(**changes):
    doc = json.loads(json.dumps(V3))
    for dotted, value in changes.items():
        node = doc
        *path, last = dotted.split("__")
        for k in path:
            node = node[k]
        node[last] = value
    return doc


@pytest.mark.parametrize(
    "content, message",
    [
        ("{not json", "not JSON"),
        ("[1, 2]", "top level is not an object"),
        (json.dumps({"hello": "world"}), "not a VIA 2 or VIA 3 project"),
        (json.dumps(v2([{"region_attributes": {}}])), "region 0: no shape_attributes"),
        (json.dumps(v2([rect(width=-3)])), "non-positive size"),
        (json.dumps(v2([rect(x="12")])), "expected a number"),
        (
            json.dumps(
                v2(
                    [
                        rect(),
                        {
                            "shape_attributes": {
                                "name": "polygon",
                                "all_points_x": [1, 2, 3],
                                "all_points_y": [1, 2],
                            }
                        },
                    ]
                )
            ),
            "equal length",
        ),
        (json.dumps(v2([rect(height=None)])), "expected a number"),
        (
            json.dumps(v2([{"shape_attributes": {"name": "rect", "x": 1, "y": 1, "width": 2}}])),
            "without 'height'",
        ),
        (
            json.dumps(
                v2(
                    [
                        {
                            "shape_attributes": {
                                "name": "rect",
                                "x": 1,
                                "y": 1,
                                "width": 2,
                                "height": 2,
                            },
                            "region_attributes": {"type": "damaged"},
                        }
                    ]
                )
            ),
            "no region with a healthy/damaged",
        ),
        (json.dumps(v3(metadata__1_a1b2c3d4__xy=[11, 1, 2])), "unknown VIA 3 shape code 11"),
        (json.dumps(v3(metadata__1_a1b2c3d4__xy=[2, 1, 2, 3])), "rect needs 4 numbers"),
        (json.dumps(v3(metadata__1_a1b2c3d4__vid="9")), "unknown view '9'"),
        (json.dumps(v3(view__2__fid_list=["7"])), "unknown file '7'"),
        (json.dumps(v3(attribute__1__aname="kind")), "no attribute named 'class' .*kind"),
        (json.dumps(v3(metadata=[])), "without a 'metadata' object"),
    ],
)
def test_malformed_files_are_clear_usage_errors(tmp_path, content, message):
    f = tmp_path / "bad.json"
    f.write_text(content)
    with pytest.raises(ModelError, match=message) as err:
        load_via(f)
    text = str(err.value)
    assert "\n" not in text and text.startswith("via: bad.json: ")


def test_missing_file():
    with pytest.raises(ModelError, match="no such file"):
        load_via("/nonexistent/project.json")

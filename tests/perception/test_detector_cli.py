"""`train detector --data` and `eval detector` end to end on tiny labelled sets the test draws:
fine-tuned from the shipped weights, threshold from the validation split stored and used,
overlay written, exit 0; bad input is one line and exit 2."""

import json

import cv2
import pytest
import torch

from models.detector import GENERATED_MPP, load_meta
from swarm_companion import cli
from tests.perception.labelled_fixtures import draw_images, write_coco, write_images, write_xbd

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("labelled")
    images = draw_images(4, size=(256, 192), seed=11, per_image=5)
    names = write_images(root / "images", images)
    coco = write_coco(root / "train.json", images, names)  # no gsd: --mpp given
    labels = write_xbd(root / "xbd", draw_images(1, size=(256, 192), seed=12), gsd=0.3)
    return root, coco, labels


def run(argv, capsys):
    code = cli.main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_train_from_shipped_then_eval_with_overlay(data, tmp_path, capsys):
    root, coco, labels = data
    out = tmp_path / "det.pt"
    code, stdout, err = run(
        [
            "train",
            "detector",
            "--data",
            f"coco:{coco}",
            "--mpp",
            "0.3",
            "--steps",
            "3",
            "--batch",
            "2",
            "--crop",
            "96x96",
            "--val-split",
            "0.25",
            "--threads",
            "1",
            "--out",
            str(out),
        ],
        capsys,
    )
    assert code == 0, err
    assert "threshold" in stdout and "validation" in stdout
    meta = load_meta(out)
    assert meta["init"] == "shipped" and meta["mpp"] == GENERATED_MPP
    assert meta["budget"]["steps"] == 3 and meta["budget"]["balance"]["rule"].startswith("sampling")
    assert str(meta["threshold"]) in meta["threshold_from"]["f1"]
    assert len(meta["threshold_from"]["validation"][0]["images"]) == 1
    assert len(meta["data"]["labelled"][0]["images"]) == 3
    assert meta["continued_from"]["command"].startswith("swarm-companion train detector")
    assert meta["inference"]["max_detections"] >= 1000

    overlay = tmp_path / "overlay.png"
    code, stdout, err = run(
        [
            "eval",
            "detector",
            "--data",
            f"coco:{coco}",
            "--mpp",
            "0.3",
            "--detector",
            str(out),
            "--overlay",
            str(overlay),
            "--json",
        ],
        capsys,
    )
    assert code == 0, err
    result = json.loads(stdout)
    assert result["threshold"] == meta["threshold"] and result["threshold_from"] == "weights"
    assert result["images"] == 4 and result["buildings"] == 20
    for rule in ("iou50", "centre_in_polygon"):
        assert {
            "precision",
            "recall",
            "class_accuracy",
            "damaged_recall",
            "damaged_precision",
        } <= set(result[rule])
    img = cv2.imread(str(overlay))
    assert img is not None and img.shape == (192, 256, 3)

    # xBD: the labels carry the scale; the shipped weights by default; a table
    code, stdout, err = run(
        ["eval", "detector", "--data", f"xbd:{labels}", "--threshold", "0.3"], capsys
    )
    assert code == 0, err
    assert (
        "centre-in-polygon" in stdout and "damaged_recall" in stdout and "0.3 (argument)" in stdout
    )


@pytest.mark.parametrize(
    "argv, message",
    [
        (["eval", "detector", "--data", "coco:{coco}"], "has no metres per pixel: give --mpp"),
        (["eval", "detector", "--data", "coco:{root}/nope.json", "--mpp", "0.3"], "no such file"),
        (["eval", "detector", "--data", "yolo:{coco}"], "expected FORMAT:PATH"),
        (
            ["eval", "detector", "--data", "coco:{coco}", "--mpp", "0.3", "--images", "{root}"],
            "image not found",
        ),
        (
            ["eval", "detector", "--data", "coco:{coco}", "--mpp", "-1"],
            "--mpp must be a positive number",
        ),
        (
            ["eval", "detector", "--data", "coco:{coco}", "--altitude", "40"],
            "--altitude and --hfov go together",
        ),
        (
            [
                "eval",
                "detector",
                "--data",
                "coco:{coco}",
                "--mpp",
                "0.3",
                "--detector",
                "{root}/none.pt",
            ],
            "detector weights not found",
        ),
        (["eval", "detector"], "give labelled images"),
        (["eval", "detector", "--data", "coco:{coco}", "--mpp", "0.3", "--tile", "8x8"], "--tile"),
        (
            ["eval", "detector", "--data", "coco:{coco}", "--mpp", "0.3", "--class-map", "x=roof"],
            "class map",
        ),
        (["train", "detector", "--data", "xbd:{xbd}", "--steps", "1"], "at least 2 images"),
        (
            ["train", "detector", "--data", "coco:{coco}", "--mpp", "0.3", "--val-split", "1.5"],
            "--val-split",
        ),
        (
            [
                "train",
                "detector",
                "--data",
                "coco:{coco}",
                "--mpp",
                "0.3",
                "--init",
                "{root}/none.pt",
            ],
            "detector weights not found",
        ),
        (
            ["train", "detector", "--data", "coco:{coco}", "--mpp", "0.3", "--balance", "lots"],
            "--balance",
        ),
    ],
)
def test_bad_input_is_one_line_and_exit_2(data, capsys, argv, message):
    root, coco, labels = data
    argv = [a.format(root=root, coco=coco, xbd=labels) for a in argv]
    code, _, err = run(argv, capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], err

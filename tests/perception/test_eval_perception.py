"""`eval perception`: the scoring itself (oracle trackers on generated ground truth), the
CLI's input checks, and the shipped weights on a held-out sequence."""

import json

import numpy as np
import pytest

from companion.perception_eval import evaluate
from models.detector import CLASSES, Detections
from models.perception_train import MIN_VISIBILITY
from models.tracker import Track
from sitl_harness.sequences import make_sequences
from swarm_companion.cli import main
from swarm_companion.commands.eval_perception import parse_seeds
from swarm_companion.errors import UsageError

pytestmark = pytest.mark.timeout(240)


@pytest.fixture(scope="module")
def held_out():
    return make_sequences([1001], 40, ("normal",), progress=False)


def test_parse_seeds():
    assert parse_seeds("3-5,9") == [3, 4, 5, 9]
    for bad in ("", "x", "5-3", "-1"):
        with pytest.raises(UsageError):
            parse_seeds(bad)


class Oracle:
    """A 'pipeline' whose detections are the ground truth (looked up by image identity);
    its tracker reports them with their true ids, or swaps two ids from frame ``swap_at``."""

    def __init__(self, sequences, swap_at=None):
        self.gt = {id(f.image): f for s in sequences for f in s.frames if f.image is not None}
        self.swap_at = swap_at

    def detect(self, image):
        f = self.gt[id(image)]
        gts = [g for g in f.gt if g.visibility >= MIN_VISIBILITY]
        boxes = np.array([[g.x, g.y, g.w, g.h] for g in gts], np.float32).reshape(-1, 4)
        cls = np.array([CLASSES.index(g.cls) for g in gts], np.int64)
        probs = np.eye(2, dtype=np.float32)[cls].reshape(-1, 2)
        dets = Detections(
            boxes, np.ones(len(gts), np.float32), cls, probs, boxes[:, :2] + boxes[:, 2:] / 2
        )
        dets.ids = [g.id for g in gts]
        dets.frame = f.index
        return dets, None

    def make_tracker(self, kind):
        oracle = self

        class T:
            def update(self, dets, feats):
                ids = list(dets.ids)
                if oracle.swap_at is not None and dets.frame >= oracle.swap_at and len(ids) >= 2:
                    ids[0], ids[1] = ids[1], ids[0]
                return [
                    Track(i, b, p * 10, 1.0, hits=10, confirmed=True)
                    for i, b, p in zip(ids, dets.boxes, dets.class_probs, strict=True)
                ]

        return T()


def test_oracle_scores_perfectly(held_out):
    res = evaluate(Oracle(held_out), held_out, progress=False)["settings"]["normal"]
    for k in ("dan", "sort"):
        r = res[k]
        assert r["mota"] == 1.0 and r["idf1"] == 1.0 and r["id_switches"] == 0
        assert r["precision"] == 1.0 and r["recall"] == 1.0 and r["class_accuracy"] == 1.0
        assert r["false_interest_points"] == 0
        n_found, n_damaged = map(int, r["damaged_found"].split("/"))
        assert n_damaged > 0 and n_found > 0
        # box-centre geolocation of buildings (roof height, off-nadir) is metres-accurate
        assert r["geo_error_median_m"] < 3.0


def test_swapped_ids_are_counted(held_out):
    res = evaluate(Oracle(held_out, swap_at=20), held_out, progress=False)["settings"]["normal"]
    assert res["dan"]["id_switches"] >= 2 and res["dan"]["idf1"] < 1.0
    assert res["dan"]["mota"] < 1.0


def test_cli_rejects_bad_input(capsys):
    assert main(["eval", "perception", "--seeds", "x"]) == 2
    assert main(["eval", "perception", "--modes", "sideways"]) == 2
    assert main(["eval", "perception", "--dan", "/nonexistent/dan.pt"]) == 2
    err = capsys.readouterr().err
    assert "seeds" in err and "--modes" in err and "not found" in err


def test_cli_refuses_training_seeds(capsys):
    from models.detector import WEIGHTS_DIR, load_meta

    seed = load_meta(WEIGHTS_DIR / "dan.pt")["data"]["seeds"][0]
    assert main(["eval", "perception", "--seeds", str(seed), "--frames", "2"]) == 2
    assert "used in training" in capsys.readouterr().err


def test_shipped_weights_on_a_held_out_sequence(held_out, capsys):
    from companion.perception import Pipeline

    res = evaluate(Pipeline(threads=1), held_out, progress=False)["settings"]["normal"]
    for k in ("dan", "sort"):
        assert res[k]["gt_boxes"] > 100
    dan = res["dan"]
    print(json.dumps(res))
    assert dan["mota"] > 0.7 and dan["idf1"] > 0.7
    assert dan["class_accuracy"] > 0.9
    assert dan["geo_error_median_m"] is not None and dan["geo_error_median_m"] < 10.0


def test_hypotheses_on_barely_visible_buildings_are_ignored():
    from models.perception_train import ignore_mask

    scored = np.array([[0, 0, 10, 10]], np.float32)
    ignored = np.array([[100, 0, 10, 20]], np.float32)  # cut by the frame edge
    hyps = np.array([[0, 0, 10, 10], [100, 2, 10, 16], [50, 50, 10, 10]], np.float32)
    assert ignore_mask(hyps, scored, ignored).tolist() == [False, True, False]
    assert ignore_mask(hyps, scored, np.zeros((0, 4))).tolist() == [False, False, False]

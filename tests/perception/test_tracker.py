"""Online DAN tracker: association through the feature memory, birth, confirmation, death,
class voting. A stand-in affinity (scaled cosine similarity) makes the outcome exact."""

import numpy as np
import torch

from models.dan import DAN
from models.detector import Detections
from models.tracker import DANTracker, assign, camera_motion


class CosineDAN(DAN):
    """DAN whose affinity logits are 10 x cosine similarity, extra slot logit 2."""

    def __init__(self) -> None:
        super().__init__((4,), part_dim=4, feat_dim=4, hidden=4)
        self.extra.data.fill_(2.0)

    def affinity(self, f1, f2):
        return (
            10
            * torch.nn.functional.normalize(f1, dim=1)
            @ torch.nn.functional.normalize(f2, dim=1).T
        )


APPEAR = torch.eye(4)  # four perfectly distinct appearances


def dets(boxes, cls=None) -> Detections:
    boxes = np.asarray(boxes, np.float32).reshape(-1, 4)
    n = len(boxes)
    cls = np.zeros(n, np.int64) if cls is None else np.asarray(cls)
    probs = np.stack([1.0 - cls, cls.astype(float)], 1).astype(np.float32) * 0.8 + 0.1
    return Detections(
        boxes, np.full(n, 0.9, np.float32), cls, probs, boxes[:, :2] + boxes[:, 2:] / 2
    )


def test_assign_respects_threshold():
    m, ur, uc = assign(np.array([[0.9, 0.1], [0.2, 0.25]]), 0.3)
    assert m == [(0, 0)] and ur == [1] and uc == [1]
    assert assign(np.zeros((0, 3)), 0.5) == ([], [], [0, 1, 2])


def test_ids_follow_appearance_not_position():
    tr = DANTracker(CosineDAN(), memory=3, min_hits=2, max_misses=2, max_shift=None)
    box = [[0, 0, 10, 10], [100, 0, 10, 10], [200, 0, 10, 10]]
    assert tr.update(dets(box), APPEAR[:3]) == []  # tentative after one hit
    first = {t.id: t.box[0] for t in tr.update(dets(box), APPEAR[:3])}
    assert sorted(first) == [1, 2, 3]
    # objects swap places wildly (a fast turn): appearance keeps the ids
    order = [2, 0, 1]
    out = tr.update(dets([box[i] for i in range(3)]), APPEAR[order])
    by_id = {t.id: t.box[0] for t in out}
    assert by_id == {order[0] + 1: 0.0, order[1] + 1: 100.0, order[2] + 1: 200.0}


def test_birth_confirmation_and_death():
    tr = DANTracker(CosineDAN(), memory=3, min_hits=2, max_misses=2)
    tr.update(dets([[0, 0, 10, 10]]), APPEAR[:1])
    tr.update(dets([[0, 0, 10, 10]]), APPEAR[:1])
    assert [t.id for t in tr.tracks if t.confirmed] == [1]
    # a new object appears: tentative, and it dies at its first miss
    tr.update(dets([[0, 0, 10, 10], [50, 50, 10, 10]]), APPEAR[:2])
    assert len(tr.tracks) == 2 and not tr.tracks[1].confirmed
    tr.update(dets([[0, 0, 10, 10]]), APPEAR[:1])
    assert [t.id for t in tr.tracks] == [1]
    # the confirmed track survives max_misses empty frames, then dies
    for _ in range(2):
        tr.update(dets(np.zeros((0, 4))), torch.zeros(0, 4))
        assert [t.id for t in tr.tracks] == [1] and tr.reported() == []
    tr.update(dets(np.zeros((0, 4))), torch.zeros(0, 4))
    assert tr.tracks == []


def test_memory_bridges_an_occlusion():
    tr = DANTracker(CosineDAN(), memory=3, min_hits=1, max_misses=3, max_shift=None)
    tr.update(dets([[0, 0, 10, 10]]), APPEAR[:1])
    tr.update(dets(np.zeros((0, 4))), torch.zeros(0, 4))
    tr.update(dets(np.zeros((0, 4))), torch.zeros(0, 4))
    out = tr.update(dets([[80, 80, 10, 10]]), APPEAR[:1])
    assert [t.id for t in out] == [1] and out[0].box[0] == 80


def test_unlike_detection_starts_a_new_track():
    tr = DANTracker(CosineDAN(), memory=3, min_hits=1)
    tr.update(dets([[0, 0, 10, 10]]), APPEAR[:1])
    out = tr.update(dets([[0, 0, 10, 10]]), APPEAR[1:2])  # same place, other appearance
    assert [t.id for t in out] == [2]


def test_class_is_voted_over_the_track():
    tr = DANTracker(CosineDAN(), memory=2, min_hits=1)
    for c in (1, 1, 0, 1):
        out = tr.update(dets([[0, 0, 10, 10]], [c]), APPEAR[:1])
    t = out[0]
    assert t.cls == 1 and t.cls_name == "damaged" and t.hits == 4
    assert 0 < t.confidence < 0.9


def test_motion_gate_rules_out_a_look_alike_across_the_frame():
    tr = DANTracker(CosineDAN(), memory=3, min_hits=1, max_shift=3.0)
    tr.update(dets([[0, 0, 10, 10]]), APPEAR[:1])
    near = tr.update(dets([[25, 0, 10, 10]]), APPEAR[:1])  # 2.5 box sizes: same track
    assert [t.id for t in near] == [1]
    far = tr.update(dets([[200, 0, 10, 10]]), APPEAR[:1])  # 17.5 box sizes: a new one
    assert [t.id for t in far] == [2]


def test_camera_motion_fits_a_similarity_despite_an_outlier():
    rng = np.random.default_rng(0)
    src = rng.uniform(0, 600, (8, 2))
    a, s, t = 0.2, 1.1, np.array([30.0, -12.0])
    rot = s * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    dst = src @ rot.T + t
    dst[3] += 200.0  # one wrong match
    m = camera_motion(src, dst, tolerance=5.0)
    np.testing.assert_allclose(m[:, :2], rot, atol=1e-3)
    np.testing.assert_allclose(m[:, 2], t, atol=0.5)
    np.testing.assert_allclose(camera_motion(src[:2], src[:2] + [5.0, 1.0], 5.0)[:, 2], [5.0, 1.0])
    np.testing.assert_allclose(camera_motion(src[:0], src[:0], 5.0), np.eye(2, 3))


def test_a_building_back_in_view_gets_its_old_id():
    """The camera pans 30 px a frame; object 0 is out of view for 4 frames and comes back
    120 px (12 box sizes, the gate: 4) from where it was last seen: the camera motion the others show
    moved its track along, so the gate lets it match again."""
    tr = DANTracker(CosineDAN(), memory=3, min_hits=1, max_misses=10, max_shift=4.0)
    start = np.array([[0, 0, 10, 10], [100, 50, 10, 10], [200, 0, 10, 10]], np.float32)
    for k in range(8):
        boxes = start + [30 * k, 0, 0, 0]
        seen = [0, 1, 2] if k < 2 or k >= 6 else [1, 2]
        out = tr.update(dets(boxes[seen]), APPEAR[seen])
    assert sorted(t.id for t in out) == [1, 2, 3]
    assert {t.id: float(t.box[0]) for t in out}[1] == 30 * 7


def test_far_look_alikes_do_not_dilute_a_near_match():
    tr = DANTracker(CosineDAN(), memory=1, min_hits=1, max_shift=3.0)
    tr.update(
        dets([[0, 0, 10, 10], [200, 0, 10, 10], [400, 0, 10, 10], [600, 0, 10, 10]]),
        APPEAR[[0, 0, 0, 0]],
    )
    near = dets([[5, 0, 10, 10]])
    gate = tr.gate(near.boxes)
    assert gate[:, 0].tolist() == [True, False, False, False]
    assert tr.affinity(APPEAR[:1])[0, 0] < 0.7 < tr.affinity(APPEAR[:1], gate)[0, 0]

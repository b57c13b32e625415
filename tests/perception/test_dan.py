"""DAN: centre sampling, the match matrix with extra row/column, the four losses, training."""

from types import SimpleNamespace as NS

import numpy as np
import pytest
import torch

from models.dan import DAN, dan_loss, load_dan, match_matrix
from models.detector import Detector
from models.perception_train import sample_gt_features, train_dan

torch.set_num_threads(1)


def test_sample_reads_the_map_cell_under_the_centre():
    # stride-4 map of an input 80 x 40: value = column index (ch 0) and row index (ch 1)
    ys, xs = torch.meshgrid(torch.arange(10.0), torch.arange(20.0), indexing="ij")
    fm = torch.stack([xs, ys])[None]
    centres = torch.tensor([[(7 + 0.5) * 4, (3 + 0.5) * 4], [(0 + 0.5) * 4, (9 + 0.5) * 4]])
    raw = DAN.sample([fm], centres, (80, 40))
    np.testing.assert_allclose(raw.numpy(), [[7, 3], [0, 9]], atol=1e-5)


def test_match_matrix_has_leave_and_appear_slots():
    t = match_matrix(np.array([5, 6, 7]), np.array([7, 8]))
    expected = np.array(
        [
            [0, 0, 1],  # 5 leaves
            [0, 0, 1],  # 6 leaves
            [1, 0, 0],  # 7 -> 7
            [0, 1, 0],  # 8 appears
        ],
        np.float32,
    )
    np.testing.assert_array_equal(t, expected)


def test_extended_softmaxes_are_distributions():
    dan = DAN((4,), part_dim=4, feat_dim=8, hidden=8)
    f1, f2 = torch.randn(3, 8), torch.randn(5, 8)
    a1, a2 = dan.extended(dan.affinity(f1, f2))
    assert a1.shape == (3, 6) and a2.shape == (4, 5)
    torch.testing.assert_close(a1.sum(1), torch.ones(3))
    torch.testing.assert_close(a2.sum(0), torch.ones(5))


def test_losses_prefer_the_true_assignment():
    torch.manual_seed(0)
    dan = DAN((4,), part_dim=4, feat_dim=8, hidden=8)
    f = torch.nn.functional.normalize(torch.randn(4, 8), dim=1)
    target = torch.from_numpy(match_matrix(np.arange(4), np.arange(4)))
    wrong = torch.from_numpy(match_matrix(np.arange(4), np.array([1, 0, 3, 2])))
    opt = torch.optim.Adam(dan.parameters(), lr=1e-2)
    for _ in range(150):  # learn "same feature = same object" on random features
        g = torch.nn.functional.normalize(torch.randn(4, 8), dim=1)
        loss, _ = dan_loss(dan, g, g, target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    right_loss, parts = dan_loss(dan, f, f, target)
    assert right_loss < dan_loss(dan, f, f, wrong)[0]
    assert set(parts) == {"forward", "backward", "consistency", "assemble"}
    assert parts["forward"] < 0.5 and parts["backward"] < 0.5


def test_loss_handles_frames_without_objects():
    dan = DAN((4,), part_dim=4, feat_dim=8, hidden=8)
    f = torch.randn(3, 8)
    loss, _ = dan_loss(
        dan, f, torch.zeros(0, 8), torch.from_numpy(match_matrix(np.arange(3), np.zeros(0)))
    )
    assert torch.isfinite(loss)
    loss.backward()


def _toy_sequences() -> list:
    """Two sequences of moving distinct coloured squares (ids persist)."""
    seqs = []
    for s in range(2):
        rng = np.random.default_rng(s)
        objs = [
            (rng.uniform(20, 200), rng.uniform(20, 140), rng.integers(60, 255, 3)) for _ in range(4)
        ]
        frames = []
        for t in range(6):
            img = np.zeros((240, 320, 3), np.uint8)
            gt = []
            for k, (x, y, col) in enumerate(objs):
                img[int(y) : int(y) + 40, int(x + 4 * t) : int(x + 4 * t) + 40] = col
                gt.append(NS(id=k, cls="healthy", x=x + 4 * t, y=y, w=40, h=40, visibility=1.0))
            frames.append(NS(image=img if t != 2 else None, gt=gt))  # frame 2 dropped
        seqs.append(NS(frames=frames))
    return seqs


def test_gt_features_skip_dropped_frames():
    rows = sample_gt_features(
        Detector().eval(), _toy_sequences(), (160, 120), jitter=2, progress=False
    )
    assert [r[0] for r in rows[0]] == [0, 1, 3, 4, 5]
    idx, ids, raw = rows[0][0]
    assert list(ids) == [0, 1, 2, 3] and raw.shape == (3, 4, 32 + 64 + 64)


def test_short_dan_training_runs_and_round_trips(tmp_path):
    torch.manual_seed(0)
    det = Detector().eval()
    dan, stats = train_dan(
        det, _toy_sequences(), steps=20, pairs=4, max_gap=3, input_size=(160, 120), progress=False
    )
    assert stats["steps"] == 20 and np.isfinite(stats["final_loss"]["forward"])
    path = tmp_path / "dan.pt"
    torch.save(dan.state_dict(), path)
    path.with_suffix(".json").write_text(
        '{"arch": {"channels": [32, 64, 64], "part_dim": 32, "feat_dim": 64, "hidden": 64}}'
    )
    loaded, _ = load_dan(path)
    f = torch.randn(2, 64)
    torch.testing.assert_close(loaded.affinity(f, f), dan.affinity(f, f))


def test_untrained_inputs_are_rejected():
    with pytest.raises(ValueError):
        train_dan(Detector().eval(), [NS(frames=[])], steps=1, progress=False)

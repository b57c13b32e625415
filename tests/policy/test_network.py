"""The Q-network, its three global-branch variants, the Policy and model files."""

import numpy as np
import pytest
import torch

from models.ddqn import VARIANTS, DDQNPolicy, NetConfig, QNet, load_net, load_policy, save_model
from models.errors import ModelError
from models.registry import make_policy
from world.core import CoverageBatch, WorldSpec
from world.observation import observe

torch.set_num_threads(1)


@pytest.mark.parametrize("variant", VARIANTS)
def test_variants_give_four_q_values_per_episode(variant):
    cfg = NetConfig(10, 10, variant=variant, k=2)
    net = QNet(cfg)
    batch = CoverageBatch.random(WorldSpec(10, 10, 5, 5), 7, np.random.default_rng(0))
    local, glob = observe(batch, cfg.obs_spec)
    assert glob.shape[-1] == (10 if variant == "avg" else 19)  # only avg downsamples the input
    q = net(torch.from_numpy(local), torch.from_numpy(glob))
    assert q.shape == (7, 4) and torch.isfinite(q).all()


def test_maxpool_pools_the_conv_output_and_none_keeps_full_resolution():
    mp, none = (
        QNet(NetConfig(14, 14, variant="maxpool", k=2)),
        QNet(NetConfig(14, 14, variant="none")),
    )
    assert any(isinstance(m, torch.nn.MaxPool2d) for m in mp.glob)
    assert not any(isinstance(m, torch.nn.MaxPool2d) for m in none.glob)
    assert mp.trunk[0].in_features < none.trunk[0].in_features


def test_unknown_variant_is_a_usage_error():
    with pytest.raises(ModelError):
        NetConfig(10, 10, variant="median")


def test_extent_model_serves_any_grid_and_counts_up_to_its_extent():
    policy = DDQNPolicy(QNet(NetConfig(10, 10, k=4, extent=32)))
    rng = np.random.default_rng(1)
    for spec in (WorldSpec(8, 12, 3, 4), WorldSpec(32, 32, 20, 40), WorldSpec(5, 5, 1, 1)):
        batch = CoverageBatch.random(spec, 3, rng)
        policy.reset(batch)
        a = policy.act(batch)
        assert a.shape == (3,) and a.dtype == np.int64 and ((0 <= a) & (a < 4)).all()
    with pytest.raises(ModelError, match="33 x 33"):
        policy.reset(CoverageBatch.random(WorldSpec(33, 33, 2, 2), 1, rng))


def test_glimpse_model_has_a_fixed_input_for_any_grid_and_survives_its_file(tmp_path):
    net = QNet(
        NetConfig(10, 10, variant="none", local_size=7, extent=32, glimpse=11, scales=(3, 9))
    )
    assert (
        net.trunk[0].in_features == net.cfg.width * 7 * 7 + net.cfg.global_width * 11 * 11
    )  # any grid
    rng = np.random.default_rng(4)
    path = save_model(net, tmp_path / "g.pt", {})
    loaded = DDQNPolicy(load_net(str(path)))
    assert loaded.cfg.scales == (3, 9)
    for spec in (WorldSpec(7, 9, 2, 3), WorldSpec(32, 32, 20, 40)):
        batch = CoverageBatch.random(spec, 3, rng)
        assert np.array_equal(loaded.q_values(batch), DDQNPolicy(net).q_values(batch))
    with pytest.raises(ModelError, match="pooled already"):
        NetConfig(10, 10, variant="avg", glimpse=11)
    with pytest.raises(ModelError, match="odd"):
        NetConfig(10, 10, variant="none", glimpse=11, scales=(2,))


def test_fixed_grid_model_refuses_other_grids():
    policy = DDQNPolicy(QNet(NetConfig(10, 10)))
    with pytest.raises(ModelError, match="10 x 10"):
        policy.reset(CoverageBatch.random(WorldSpec(12, 12, 5, 5), 1, np.random.default_rng(0)))


def test_act_works_mid_step_and_on_finished_episodes():
    policy = DDQNPolicy(QNet(NetConfig(6, 6, turn_channel=True)))
    batch = CoverageBatch.random(WorldSpec(6, 6, 3, 2), 16, np.random.default_rng(2))
    policy.reset(batch)
    for _ in range(3 * 40):  # plays well past the end of every episode
        a = policy.act(batch)
        assert a.shape == (16,) and ((0 <= a) & (a < 4)).all()
        batch.move(a)
    assert batch.done.all()


def test_model_file_round_trip_and_registry(tmp_path):
    net = QNet(NetConfig(10, 10, variant="maxpool"))
    path = save_model(net, tmp_path / "m.pt", {"seed": 3})
    batch = CoverageBatch.random(WorldSpec(10, 10, 5, 5), 5, np.random.default_rng(3))
    before = DDQNPolicy(net).q_values(batch)
    assert np.array_equal(DDQNPolicy(load_net(str(path))).q_values(batch), before)
    assert (tmp_path / "m.json").is_file()
    via_registry = make_policy(f"ddqn:{path}")  # what `eval` and the planner do
    assert np.array_equal(via_registry.act(batch), before.argmax(1))
    assert load_policy(str(path)).name == "ddqn:m"


def test_missing_or_corrupt_model_is_a_usage_error(tmp_path):
    with pytest.raises(ModelError, match="no DDQN model"):
        load_policy("no-such-model")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a model")
    with pytest.raises(ModelError, match="not a DDQN model"):
        load_policy(str(bad))


def test_symmetry_averaged_policy_is_invariant_under_the_grid_symmetries(tmp_path):
    from world.observation import SYMMETRIES, symmetric_actions, transform_cells

    net = QNet(NetConfig(8, 8, variant="none", local_size=3))
    rng = np.random.default_rng(4)
    b = CoverageBatch.random(WorldSpec(8, 8, 3, 4), 6, rng)
    p8 = DDQNPolicy(net, symmetries=8)
    q = p8.q_values(b)
    for sym in SYMMETRIES[1:]:
        mirrored = CoverageBatch(
            b.spec, transform_cells(b.agents, 8, 8, sym), transform_cells(b.points, 8, 8, sym)
        )
        # the averaged value of action a here is the value of a's image in the mirrored grid
        assert np.allclose(p8.q_values(mirrored)[:, symmetric_actions(sym)], q, atol=1e-5)
    assert not np.allclose(DDQNPolicy(net).q_values(b), q)  # averaging changes the values
    # names and defaults: @N on the name, else the model's metadata, else 1
    path = save_model(net, tmp_path / "m.pt", {"symmetries": 4})
    assert load_policy(str(path)).name == "ddqn:m@4" and load_policy(f"{path}@1").name == "ddqn:m"
    assert make_policy(f"ddqn:{path}@8").symmetries == 8
    with pytest.raises(ModelError, match="1, 2, 4, 8"):
        load_policy(f"{path}@3")

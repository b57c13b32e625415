"""The torch-free DDQN inference (models/ddqn_numpy.py): the same Q-values as torch's network,
read from the same .pt files, and no torch in a process that only flies a policy."""

import io
import pickle
import subprocess
import sys
import zipfile

import numpy as np
import pytest
import torch

from models.ddqn import DDQNPolicy, NetConfig, QNet, load_net, save_model, shipped_models
from models.ddqn_numpy import load_numpy_net, load_numpy_policy, read_model_file
from models.errors import ModelError
from models.registry import make_policy
from world.core import CoverageBatch, WorldSpec

torch.set_num_threads(1)


def _states(spec: WorldSpec, n: int, seed: int):
    """Fresh episodes, then the same after a few random moves (mid-episode states; compare
    each before the next is made)."""
    rng = np.random.default_rng(seed)
    batch = CoverageBatch.random(spec, n, rng)
    yield batch
    for _ in range(3):
        for _ in range(int(rng.integers(1, 2 * spec.n_agents))):
            batch.move(rng.integers(0, 4, size=n))
        yield batch


def _agree(numpy_policy: DDQNPolicy, torch_policy: DDQNPolicy, batch: CoverageBatch) -> int:
    """Assert the two policies' Q-values agree (float32 sums in another order) and their
    actions wherever the best two Q-values are not tied; returns the states compared."""
    qn, qt = numpy_policy.q_values(batch), torch_policy.q_values(batch)
    scale = max(1.0, float(np.abs(qt).max()))
    assert np.allclose(qn, qt, rtol=0, atol=1e-5 * scale), float(np.abs(qn - qt).max())
    top2 = np.sort(qt, axis=1)[:, -2:]
    clear = (top2[:, 1] - top2[:, 0]) > 1e-4 * scale
    assert clear.mean() > 0.9  # the check below is not vacuous
    assert np.array_equal(numpy_policy.act(batch)[clear], torch_policy.act(batch)[clear])
    return len(qt)


SPECS = {
    "10x10": (WorldSpec(10, 10, 5, 5),),
    "12x12": (WorldSpec(12, 12, 5, 5),),
    "14x14": (WorldSpec(14, 14, 5, 5),),
    "any32": (WorldSpec(32, 32, 20, 40), WorldSpec(10, 10, 5, 5), WorldSpec(7, 19, 3, 6)),
}


@pytest.mark.parametrize("name", shipped_models())
def test_shipped_models_give_torchs_q_values_without_torch(name):
    numpy_policy = load_numpy_policy(name)
    torch_net = load_net(name)
    torch_policy = DDQNPolicy(torch_net, symmetries=numpy_policy.symmetries)
    assert numpy_policy.name == f"ddqn:{name}" + (
        f"@{numpy_policy.symmetries}" if numpy_policy.symmetries > 1 else ""
    )
    compared = 0
    n = 16 if name == "any32" else 48  # any32 averages over 8 symmetries: 8 x the work
    for i, spec in enumerate(SPECS.get(name, (WorldSpec(10, 10, 5, 5),))):
        for batch in _states(spec, n, seed=i):
            compared += _agree(numpy_policy, torch_policy, batch)
    assert compared >= 4 * n


@pytest.mark.parametrize(
    "cfg",
    [
        NetConfig(10, 10, variant="avg", k=2),
        NetConfig(9, 9, variant="maxpool", k=2, dueling=False),  # ceil mode: 17 -> 9
        NetConfig(8, 8, variant="maxpool", k=3, turn_channel=True, width=8, hidden=32),
        NetConfig(8, 8, variant="none", local_size=3, width=8, global_width=4, hidden=16),
        NetConfig(10, 10, variant="none", local_size=7, extent=16, glimpse=11, scales=(3, 9)),
    ],
    ids=["avg", "maxpool-ceil-nodueling", "maxpool-k3-turn", "none", "glimpse"],
)
def test_every_architecture_reads_back_exactly_and_computes_the_same(cfg, tmp_path):
    torch.manual_seed(0)
    net = QNet(cfg)
    with torch.no_grad():  # non-zero biases, so a bias read wrongly shows
        for p in net.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    path = save_model(net, tmp_path / "m.pt")
    config, state = read_model_file(path)
    assert NetConfig.from_dict(config) == cfg
    torch_state = net.state_dict()
    assert set(state) == set(torch_state)
    for k, v in torch_state.items():
        assert np.array_equal(state[k], v.numpy()), k  # bit for bit
    rows, cols = cfg.canvas
    spec = WorldSpec(rows, cols, 3, 4)
    numpy_policy, torch_policy = DDQNPolicy(load_numpy_net(str(path))), DDQNPolicy(net)
    assert numpy_policy.device is None and torch_policy.device is not None
    for batch in _states(spec, 32, seed=5):
        _agree(numpy_policy, torch_policy, batch)


def test_the_registry_flies_a_ddqn_without_importing_torch():
    code = (
        "import sys, numpy as np\n"
        "from models.registry import parse_policy\n"
        "from world.core import CoverageBatch, WorldSpec\n"
        "p = parse_policy('ddqn:any32').for_grid(32, 32)\n"
        "b = CoverageBatch.random(WorldSpec(32, 32, 20, 40), 1, np.random.default_rng(0))\n"
        "p.reset(b); a = p.act(b)\n"
        "print(p.name, int(a[0]), 'torch' in sys.modules)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.split()
    assert out[0] == "ddqn:any32@8" and 0 <= int(out[1]) < 4
    assert out[2] == "False"


def test_registry_device_option_picks_the_backend():
    assert make_policy("ddqn:10x10").device is None  # numpy
    assert make_policy("ddqn:10x10", device="cpu").device is None
    assert str(make_policy("ddqn:10x10", device="meta").device) == "meta"  # torch's
    with pytest.raises(ModelError, match="no options"):
        make_policy("ddqn:10x10", seed=3)


def _zip_with_pickle(path, payload: bytes) -> None:
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("m/data.pkl", payload)
        z.writestr("m/byteorder", b"little")


class _Evil:
    def __reduce__(self):
        return (print, ("pwned",))


@pytest.mark.parametrize(
    "make",
    [
        lambda p: p.write_bytes(b"not a model"),
        lambda p: _zip_with_pickle(p, pickle.dumps({"config": {}, "state_dict": _Evil()})),
        lambda p: _zip_with_pickle(p, pickle.dumps(["no", "dict"])),
        lambda p: _zip_with_pickle(p, b"\x80\x02garbage"),
    ],
    ids=["not-a-zip", "foreign-global", "no-config", "bad-pickle"],
)
def test_a_bad_model_file_is_one_model_error_and_runs_nothing(make, tmp_path, capsys):
    bad = tmp_path / "bad.pt"
    make(bad)
    with pytest.raises(ModelError, match="not a DDQN model file"):
        load_numpy_policy(str(bad))
    assert "pwned" not in capsys.readouterr().out


def test_weights_that_do_not_match_the_config_are_refused(tmp_path):
    net = QNet(NetConfig(10, 10))
    buf = io.BytesIO()
    state = {k: v for k, v in net.state_dict().items() if not k.startswith("value.")}
    torch.save({"config": {"rows": 10, "cols": 10}, "state_dict": state}, buf)
    (tmp_path / "m.pt").write_bytes(buf.getvalue())
    with pytest.raises(ModelError, match="value.weight"):
        load_numpy_policy(str(tmp_path / "m.pt"))

"""Double-DQN training: experiences, the target, the teacher, checkpoints that resume exactly."""

import json

import numpy as np
import pytest
import torch

from models.ddqn import load_metadata, load_policy
from models.errors import ModelError
from models.train_ddqn import Args, OptimalTeacher, Rollout, Trainer, expert_mask, make_guide, train
from swarm_companion.cli import main as cli_main
from world.core import DELTAS, WorldSpec
from world.evaluate import evaluate
from world.instances import InstanceSet
from world.observation import ObservationSpec
from world.policies import nearest_unvisited

torch.set_num_threads(1)

TINY = dict(
    world=["5x5:2:2"],
    num_envs=16,
    batch_size=32,
    buffer_size=4000,
    learning_starts=100,
    eval_every=300,
    eval_instances=10,
    eval_max_steps=12,
    hidden=32,
    width=8,
    global_width=4,
    threads=1,
)


@pytest.mark.parametrize("scale", [1.0, 1 / 3])  # 1/3: --per-agent-reward with 3 agents
def test_experiences_follow_each_agent_one_time_step_with_the_system_reward(scale):
    spec = WorldSpec(5, 5, 3, 4)
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(6):
        ro = Rollout(spec, 1, ObservationSpec(), rng, reward_scale=scale)
        moves, got = [], []
        while True:
            local, glob = ro.observe()
            d, before = ro.batch.turn, float(ro.batch.step_reward[0])
            exps, episodes = ro.advance(local, glob, rng.integers(0, 4, 1), rng)
            got += [(round(float(e["reward"][0]), 5), float(e["done"][0])) for e in exps]
            moves.append(float(ro.batch.step_reward[0]) - (before if d else 0.0))
            if episodes:
                break
        if episodes[0][0] < 0:
            continue  # truncated: windows cut by the step limit are dropped
        a, n = spec.n_agents, len(moves)
        # agent d's experience from move m sums the system reward of moves m .. m + A - 1
        want = sorted(
            (round(scale * sum(moves[m : m + a]), 5), float(m + a >= n)) for m in range(n)
        )
        assert sorted(got) == want
        checked += 1
    assert checked >= 3


def test_terminal_experiences_end_the_episode():
    spec = WorldSpec(4, 4, 2, 1)
    rng = np.random.default_rng(5)
    ro = Rollout(spec, 64, ObservationSpec(), rng)
    dones = 0
    for _ in range(2 * 30):
        local, glob = ro.observe()
        exps, _ = ro.advance(local, glob, rng.integers(0, 4, 64), rng)
        for e in exps:
            term = e["done"] == 1.0
            dones += int(term.sum())
            # the point's +r_p is in every terminal window (one point only)
            assert (e["reward"][term] > 0).all()
    assert dones > 0


def test_optimal_teacher_plays_the_exact_optimum():
    iset = InstanceSet.random(WorldSpec(8, 8, 3, 4), 60, seed=11)
    res = evaluate(OptimalTeacher(), iset)
    assert np.array_equal(res.completion, iset.optimum)


def test_any_move_the_teacher_labels_optimal_keeps_the_optimum():
    """Playing a random labelled move at every turn (not the teacher's tie-break) still
    finishes every instance in exactly the optimal time: the labels are the whole set."""
    iset = InstanceSet.random(WorldSpec(7, 7, 3, 4), 40, seed=3)
    batch = iset.batch()
    teacher, rng = OptimalTeacher(), np.random.default_rng(0)
    several = 0
    while not batch.done.all():
        mask = teacher.moves(batch)
        assert mask[~batch.done].any(1).all()
        assert mask[np.arange(batch.size), teacher.act(batch)].all()  # the tie-break is one of them
        several += int((mask[~batch.done].sum(1) > 1).sum())
        pick = (mask * rng.random(mask.shape)).argmax(1)
        batch.move(pick)
    assert np.array_equal(batch.completion, iset.optimum)
    assert several > 0  # ties do occur, so this is more than the teacher's own path


def test_teacher_labels_never_step_into_a_no_go_cell():
    """The optimum teacher moves by the rules (world.core.move) and measures around no-go
    cells (world.core.cell_distances): no labelled move, and not its own pick, steps into
    one, and following random labelled moves still finishes in the exact optimum."""
    blocked = np.zeros((7, 7), bool)
    blocked[1:6, 3] = True  # a wall with gaps in the top and bottom rows
    blocked[3, :2] = True
    iset = InstanceSet.random(WorldSpec(7, 7, 2, 4), 40, seed=5, blocked=blocked)
    batch = iset.batch()
    teacher, rng = OptimalTeacher(), np.random.default_rng(0)
    rows = np.arange(batch.size)
    near_wall = 0
    while not batch.done.all():
        live = ~batch.done
        nxt = batch.agents[:, batch.turn, None, :] + DELTAS[None]  # (B, 4, 2): where each move aims
        inside = ((nxt >= 0) & (nxt < 7)).all(-1)
        into = inside & blocked[nxt[..., 0].clip(0, 6), nxt[..., 1].clip(0, 6)]
        mask = teacher.moves(batch)
        assert mask[live].any(1).all()
        assert not (mask & into)[live].any()
        assert not into[rows, teacher.act(batch)][live].any()
        near_wall += int(into[live].any(1).sum())
        batch.move((mask * rng.random(mask.shape)).argmax(1))
    assert np.array_equal(batch.completion, iset.optimum)
    assert (
        near_wall > 50
    )  # the labels were tested next to the wall, where Manhattan would walk into it


def test_teacher_labels_are_stored_with_the_experience_of_their_state(tmp_path):
    tr = Trainer(Args(out=str(tmp_path), teacher="optimum", total_steps=0, **TINY))
    ro, teacher = tr.rollouts[0], tr.teachers[0]
    labels, checked = {}, 0
    for move in range(40):
        local, glob = ro.observe()
        n = ro.batch.size
        marker = move * n + np.arange(n)  # tag each state through its local window
        local = np.broadcast_to(marker[:, None, None, None], local.shape).astype(np.float32)
        mask = expert_mask(teacher, ro.batch)
        labels.update(zip(marker.tolist(), mask, strict=True))
        exps, _ = ro.advance(local, glob, tr.rng.integers(0, 4, n), tr.rng, mask)
        for e in exps:
            for tag, stored in zip(
                e["local"][:, 0, 0, 0].astype(int).tolist(), e["expert"], strict=True
            ):
                assert np.array_equal(stored, labels[tag]) and stored.any()
                checked += 1
    assert checked > 100


def test_baseline_teacher_labels_every_step_towards_its_target_and_best_picks_by_size():
    from world.core import CoverageBatch

    batch = CoverageBatch.random(WorldSpec(6, 6, 2, 3), 8, np.random.default_rng(1))
    greedy = make_guide("greedy")
    mask = expert_mask(greedy, batch)
    assert np.array_equal(mask.argmax(1), greedy.act(batch))
    # every labelled move is a first step of a shortest path to the nearest point
    target = batch.points[np.arange(8), nearest_unvisited(batch, batch.turn)]
    for i in range(8):
        me = batch.agents[i, batch.turn]
        for a in range(4):
            cell = np.clip(me + DELTAS[a], 0, 5)
            assert mask[i, a] == (np.abs(target[i] - cell).sum() < np.abs(target[i] - me).sum())
    assert (mask.sum(1) == 2).any()  # diagonal targets: two labelled moves
    assert isinstance(make_guide("best", WorldSpec(6, 6, 2, 3)), OptimalTeacher)
    assert make_guide("best", WorldSpec(32, 32, 20, 40)).name == "bottleneck"


def test_margin_term_lifts_the_labelled_moves_above_the_others(tmp_path):
    tr = Trainer(Args(out=str(tmp_path), teacher="optimum", margin=1.0, gamma=0.0, lr=3e-3, **TINY))
    ls, gs = tr.obs_spec.shapes(5, 5)
    rng = np.random.default_rng(0)
    n = 64
    expert = np.zeros((n, 4), bool)
    expert[np.arange(n), rng.integers(0, 4, n)] = True
    expert[: n // 2, 0] = True  # some states with two optimal moves
    exp = {
        "local": rng.random((n, *ls)).astype(np.float32),
        "glob": rng.random((n, *gs)).astype(np.float32),
        "next_local": rng.random((n, *ls)).astype(np.float32),
        "next_glob": rng.random((n, *gs)).astype(np.float32),
        "action": rng.integers(0, 4, n),
        "reward": np.zeros(n, np.float32),
        "done": np.ones(n, np.float32),
        "expert": expert,
    }
    tr.replay.add(exp)
    for _ in range(300):
        tr.update()
    with torch.no_grad():
        q = tr.net(torch.from_numpy(exp["local"]), torch.from_numpy(exp["glob"])).numpy()
    best = q.argmax(1)
    assert expert[np.arange(n), best].mean() >= 0.95


def test_learning_rate_anneals_to_lr_end_over_the_run(tmp_path):
    tr = Trainer(Args(out=str(tmp_path), lr=1e-3, lr_end=1e-4, total_steps=1000, **TINY))
    ls, gs = tr.obs_spec.shapes(5, 5)
    n = 64
    tr.replay.add(
        {
            "local": np.zeros((n, *ls), np.float32),
            "glob": np.zeros((n, *gs), np.float32),
            "next_local": np.zeros((n, *ls), np.float32),
            "next_glob": np.zeros((n, *gs), np.float32),
            "action": np.zeros(n, np.int64),
            "reward": np.zeros(n, np.float32),
            "done": np.ones(n, np.float32),
        }
    )
    for steps, want in ((0, 1e-3), (500, 5.5e-4), (1000, 1e-4), (5000, 1e-4)):
        tr.steps = steps
        tr.update()
        assert tr.opt.param_groups[0]["lr"] == pytest.approx(want)


@pytest.mark.parametrize("gamma", [0.95, 1.0])  # 1.0: undiscounted, what the shipped models use
def test_double_dqn_target_uses_online_argmax_and_target_value(tmp_path, gamma):
    tr = Trainer(Args(out=str(tmp_path), gamma=gamma, **TINY))
    ls, gs = tr.obs_spec.shapes(5, 5)
    rng = np.random.default_rng(0)
    n = 64
    exp = {
        "local": rng.random((n, *ls)).astype(np.float32),
        "glob": rng.random((n, *gs)).astype(np.float32),
        "next_local": rng.random((n, *ls)).astype(np.float32),
        "next_glob": rng.random((n, *gs)).astype(np.float32),
        "action": rng.integers(0, 4, n),
        "reward": rng.random(n).astype(np.float32),
        "done": (rng.random(n) < 0.3).astype(np.float32),
    }
    tr.replay.add(exp)
    torch.nn.init.normal_(tr.target.adv.weight)  # make online and target differ
    d = {
        k: torch.from_numpy(v[:n].astype(np.float32))
        for k, v in tr.replay.data.items()
        if k != "action"
    }
    with torch.no_grad():
        a_next = tr.net(d["next_local"], d["next_glob"]).argmax(1)
        expect = (
            d["reward"]
            + tr.args.gamma
            * (1 - d["done"])
            * tr.target(d["next_local"], d["next_glob"])[torch.arange(n), a_next]
        )
        q = tr.net(d["local"], d["glob"])[
            torch.arange(n), torch.from_numpy(tr.replay.data["action"][:n])
        ]
    tr.rng = np.random.default_rng(1)  # update() samples its batch with the trainer's generator
    idx = np.random.default_rng(1).integers(0, n, tr.args.batch_size)
    want = torch.mean((q[idx] - expect[idx]) ** 2)
    assert tr.update() == pytest.approx(float(want), rel=1e-5)


def test_training_logs_evaluations_and_exports_a_model(tmp_path):
    save = tmp_path / "ddqn_tiny.pt"
    summary = train(
        Args(out=str(tmp_path / "run"), total_steps=900, save=str(save), **TINY), progress=False
    )
    lines = [json.loads(x) for x in (tmp_path / "run" / "evals.jsonl").read_text().splitlines()]
    assert len(lines) >= 3 and lines[0]["steps"] == 0 and lines[-1]["steps"] >= 900
    assert all(0 < x["ratio"] for x in lines) and summary["grad_steps"] > 0
    meta = load_metadata(str(save))
    assert meta["worlds"] == ["5x5:2:2"] and meta["training"]["experiences"] == summary["steps"]
    assert meta["command"] and len(meta["training"]["evals"]) == len(lines)
    assert meta["training"]["best_at"]["ratio"] == min(x["ratio"] for x in lines)
    assert load_policy(str(save)).cfg.rows == 5


def test_checkpoint_resumes_exactly(tmp_path):
    common = dict(TINY, guide="optimum", guide_start=0.5, demos=10, pretrain=5, margin=0.5)
    train(Args(out=str(tmp_path / "a"), total_steps=800, **common), progress=False)

    class CtrlCHalfWay(Trainer):  # as if Ctrl-C came in the middle of the run
        def update(self, demo_only=False):
            if self.steps >= 400:
                self._on_sigint()
            return super().update(demo_only)

    assert CtrlCHalfWay(Args(out=str(tmp_path / "b"), total_steps=800, **common)).run(
        progress=False
    )["interrupted"]
    train(Args(out=str(tmp_path / "b"), total_steps=800, resume=True, **common), progress=False)
    a = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)
    b = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)
    assert (
        a["counters"]["steps"] == b["counters"]["steps"]
        and a["counters"]["grad_steps"] == b["counters"]["grad_steps"]
    )
    for k in a["net"]:
        assert torch.equal(a["net"][k], b["net"][k]), k
    assert np.array_equal(a["replay"]["data"]["action"], b["replay"]["data"]["action"])


def test_interrupt_saves_a_checkpoint(tmp_path):
    tr = Trainer(Args(out=str(tmp_path), total_steps=10_000, **TINY))
    tr._stop = True  # what Ctrl-C does: the loop stops at the next move
    summary = tr.run(progress=False)
    assert summary["interrupted"] and (tmp_path / "checkpoint.pt").is_file()


@pytest.mark.parametrize(
    "argv",
    [
        ["train", "policy", "--world", "10x10"],
        ["train", "policy", "--variant", "median"],
        ["train", "policy", "--world", "10x10:5:5", "--world", "12x12:5:5"],
        ["train", "policy", "--demos", "10"],
        ["train", "policy", "--gamma", "1.5"],
        ["train", "policy", "--teacher", "oracle"],
    ],
)
def test_bad_options_exit_2(argv, tmp_path, capsys):
    assert cli_main([*argv, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("swarm-companion: error:") and "Traceback" not in err


def test_resume_on_another_evaluation_set_forgets_the_best_network_and_evaluates_at_once(tmp_path):
    first = train(Args(out=str(tmp_path), total_steps=600, **TINY), progress=False)
    assert first["best"] is not None
    n_first = len((tmp_path / "evals.jsonl").read_text().splitlines())
    moved = dict(TINY, eval_seed=99)
    train(Args(out=str(tmp_path), total_steps=700, resume=True, **moved), progress=False)
    evals = [json.loads(line) for line in (tmp_path / "evals.jsonl").read_text().splitlines()]
    resumed = evals[n_first:]
    assert resumed[0]["steps"] == first["steps"]  # the resumed network, on the new set
    saved = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    assert saved["best"]["eval"] in resumed  # chosen on the new set only


def test_resume_without_checkpoint_is_a_usage_error(tmp_path):
    with pytest.raises(ModelError, match="no checkpoint"):
        train(Args(out=str(tmp_path), resume=True, **TINY), progress=False)


def test_ctrl_c_on_the_command_line_saves_a_checkpoint_and_exits_cleanly(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    out = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "swarm_companion.cli",
        "train",
        "policy",
        "--world",
        "5x5:2:2",
        "--out",
        str(out),
        "--total-steps",
        "100000000",
        "--num-envs",
        "8",
        "--eval-instances",
        "5",
        "--eval-every",
        "200",
        "--hidden",
        "16",
        "--width",
        "4",
        "--global-width",
        "4",
        "--quiet",
    ]
    proc = subprocess.Popen(
        cmd,
        cwd=root,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    try:
        for _ in range(600):  # wait (up to ~2 min) until training is under way
            if (out / "evals.jsonl").is_file() and len(
                (out / "evals.jsonl").read_text().splitlines()
            ) >= 2:
                break
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert json.loads(stdout)["interrupted"] is True
    assert (out / "checkpoint.pt").is_file()

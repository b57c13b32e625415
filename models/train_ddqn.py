"""Double-DQN training of the shared coverage policy (paper IV-B/C), CleanRL style, one file.

* Batched episodes: ``num_envs`` episodes per world stepped together in numpy
  (:class:`~world.core.CoverageBatch`); agents move in turn order and every
  agent's move is decided by the same network from its own observation.
* Per-agent experiences (eq. 2): ``(s_d(t), a_d(t), r, s_d(t+1))``. Agent d's reward r is
  the system reward of one full time step counted from its own move: the moves of agents
  d .. A-1 in step t and 0 .. d-1 in step t+1 (for agent 0 exactly the paper's r(t)).
  It is terminal when every point got visited in that window; a transition cut by the
  step limit (truncation) is dropped rather than bootstrapped on a missing state.
  ``--per-agent-reward`` divides it by the number of agents, so that worlds with
  different swarm sizes (one network for all) share one value scale.
* Uniform experience replay; Double-DQN target (eq. 5): the online network picks
  argmax a', the target network evaluates it; squared loss (eq. 4, ``--loss huber`` as an
  option). The target is cloned every ``target_every`` gradient steps (``tau < 1``: soft
  updates every step instead).
* Exploration: epsilon-greedy (linear schedule) or softmax (linear temperature schedule).
* Heuristic guidance (the paper's future work): ``--guide POLICY`` takes the guide's
  action with probability ``guide_start`` annealed to 0 over ``guide_fraction`` of the
  run; ``--demos N`` prefills a separate demonstration buffer with N guide episodes that
  makes up ``demo_fraction`` of every batch, with an optional DQfD large-margin term
  (``--margin``, 0 = plain Double DQN). Guides: the baselines (``greedy``, ``insertion``,
  ``bottleneck``) and ``optimum`` (follows the exact optimum's routes).
* Teacher labels (DAgger): ``--teacher NAME`` labels every state the learner visits with
  the teacher's optimal actions (``optimum``: every move that keeps the exact optimal
  completion; a baseline: its action; ``best``: optimum where it is exact, bottleneck
  elsewhere). With ``--margin m`` the DQfD large-margin term on every labelled sample
  asks the best labelled action's Q-value to exceed every other action's by m, next to
  the Double-DQN loss. Demonstrations are labelled samples too (their own action).
* Periodic evaluation on a fixed held-out instance set (greedy policy; ratio of mean
  completion to the mean exact optimum, or to the best lower bound when the optimum is
  out of reach), one JSON line per evaluation in ``<out>/evals.jsonl``.
* ``<out>/checkpoint.pt`` holds everything (networks, optimiser, replay, episode state,
  RNG states, counters): ``--resume`` continues exactly where it stopped. Ctrl-C (or
  ``--time-limit``) saves a checkpoint and stops cleanly; the best evaluated network is
  exported to ``--save`` with JSON metadata.
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import math
import signal
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from models.ddqn import DDQNPolicy, NetConfig, QNet, pick_device, save_model
from models.errors import ModelError
from models.train_args import Args, add_arguments, args_from_namespace, parse_world
from world.core import DELTAS, UNREACHABLE, CoverageBatch, WorldSpec, cell_distances, move
from world.observation import ObservationSpec, observe

log = logging.getLogger("models.train_ddqn")

OPTIMUM_MAX_POINTS = 8  # the optimum teacher plays instances up to this many points


def parse_scales(text: str) -> tuple[int, ...]:
    """``3,9`` -> (3, 9)."""
    try:
        return tuple(int(v) for v in text.split(","))
    except ValueError:
        raise ModelError(f"bad --scales {text!r}: expected odd integers, e.g. 3,9") from None


def net_config(args: Args) -> NetConfig:
    worlds = [parse_world(w) for w in args.world]
    first = worlds[0]
    if args.extent is None and len({(w.rows, w.cols) for w in worlds}) > 1:
        raise ModelError("several grid sizes need a fixed --extent")
    cfg = NetConfig(
        first.rows,
        first.cols,
        args.variant,
        args.k,
        args.local_size,
        args.extent,
        args.turn_channel,
        args.width,
        args.global_width,
        args.hidden,
        args.dueling,
        args.glimpse,
        parse_scales(args.scales),
    )
    for w in worlds:
        if not cfg.serves(w.rows, w.cols):
            raise ModelError(f"world {w.rows}x{w.cols} exceeds --extent {args.extent}")
    return cfg


# ------------------------------------------------------------------ references
class OptimalTeacher:
    """Guide that plays the exact optimum from the current state (small instances).

    For agent d's turn it tries the four moves (under the rules, :func:`world.core.move`:
    a move off the grid or onto a no-go cell stays put) and keeps the one after which the
    optimal completion of what is left is smallest, a move that stays put only where every
    move does: the agents still to move in this step get one move of credit. Ties go to the
    move that leaves the least total distance from the unvisited points to their nearest
    agents, then to the lowest action index. Distances go around no-go cells
    (:func:`world.core.cell_distances`).
    """

    name = "optimum"

    def reset(self, batch: CoverageBatch) -> None:
        if batch.spec.n_points > OPTIMUM_MAX_POINTS:
            raise ModelError(f"the optimum guide handles at most {OPTIMUM_MAX_POINTS} points")

    def act(self, batch: CoverageBatch) -> np.ndarray:
        t, stuck, near = self._scores(batch)
        # lexicographic (stays put, completion, distance left); stable: lowest action on ties
        return np.lexsort((near, t, stuck), axis=1)[:, 0].astype(np.int64)

    def moves(self, batch: CoverageBatch) -> np.ndarray:
        """(B, 4) mask of the moves after which the optimal completion is smallest (moves
        that stay put, off the grid or onto a no-go cell, only where no other move is optimal)."""
        t, stuck, _ = self._scores(batch)
        best = t == t.min(1, keepdims=True)
        on = best & ~stuck
        return np.where(on.any(1, keepdims=True), on, best)

    def _scores(self, batch: CoverageBatch) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(optimal completion after each move, stays-put mask, total distance from the
        unvisited points to their nearest agents), each (B, 4)."""
        from world.optimum import optimal_times_from_distances

        s, d = batch.spec, batch.turn
        n, a, p = batch.size, s.n_agents, s.n_points
        here = batch.agents[:, None, d]  # (B, 1, 2)
        cand = move(here, np.arange(len(DELTAS)), s.rows, s.cols, batch.blocked)  # (B, 4, 2)
        stuck = (cand == here).all(-1)
        agents = np.repeat(batch.agents[:, None], 4, axis=1).copy()  # (B, 4, A, 2)
        agents[:, :, d] = cand
        pts = np.repeat(batch.points[:, None], 4, axis=1)
        hit = (pts == cand[:, :, None, :]).all(-1)  # (B, 4, P)
        left = ~(batch.visited[:, None] | hit)  # unvisited after the move
        # a visited point is moved onto the mover: it then costs nothing on its route
        pts = np.where(left[..., None], pts, cand[:, :, None, :]).reshape(n * 4, p, 2)
        dist = cell_distances(
            s.rows, s.cols, agents.reshape(n * 4, a, 2), pts, batch.blocked
        )  # (4B, A, P)
        credit = (np.arange(a) > d)[None, :, None]  # agents still to move this step
        d0 = np.where(dist >= UNREACHABLE, dist, np.maximum(dist - credit, 0))
        dpp = cell_distances(s.rows, s.cols, pts, pts, batch.blocked)
        t = optimal_times_from_distances(d0, dpp).reshape(n, 4)
        near = np.where(left.reshape(n * 4, p), dist.min(1), 0).sum(1).reshape(n, 4)
        return t, stuck, near


def make_guide(name: str, spec: WorldSpec | None = None) -> Any:
    """A guide policy (the shared Policy interface): ``optimum``, a baseline name, or
    ``best`` (the optimum for worlds of ``spec``'s size where it is exact, else bottleneck)."""
    if name == "best":
        name = (
            "optimum" if spec is not None and spec.n_points <= OPTIMUM_MAX_POINTS else "bottleneck"
        )
    if name == "optimum":
        return OptimalTeacher()
    from models.registry import make_policy

    return make_policy(name)


def expert_mask(teacher: Any, batch: CoverageBatch) -> np.ndarray:
    """(B, 4) bool: the teacher's good moves for agent ``batch.turn``: the optimum's optimal
    moves, a baseline's every shortest-path step towards its target."""
    return teacher.moves(batch)


# ---------------------------------------------------------------------- replay
class Replay:
    """Uniform experience replay in numpy (observations stored as float16: the maps hold
    small counts and k x k averages, which float16 keeps exactly)."""

    def __init__(
        self, capacity: int, local_shape: tuple[int, ...], global_shape: tuple[int, ...]
    ) -> None:
        self.capacity, self.pos, self.full = capacity, 0, False
        self.data = {
            "local": np.zeros((capacity, *local_shape), np.float16),
            "glob": np.zeros((capacity, *global_shape), np.float16),
            "next_local": np.zeros((capacity, *local_shape), np.float16),
            "next_glob": np.zeros((capacity, *global_shape), np.float16),
            "action": np.zeros(capacity, np.int64),
            "reward": np.zeros(capacity, np.float32),
            "done": np.zeros(capacity, np.float32),
            "expert": np.zeros((capacity, 4), bool),  # labelled moves (none: unlabelled)
        }

    def __len__(self) -> int:
        return self.capacity if self.full else self.pos

    def add(self, tr: dict[str, np.ndarray]) -> None:
        n = len(tr["action"])
        idx = (self.pos + np.arange(n)) % self.capacity
        for k, v in self.data.items():
            v[idx] = tr[k] if k in tr else 0
        self.full |= self.pos + n >= self.capacity
        self.pos = int((self.pos + n) % self.capacity)

    def sample(self, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        idx = rng.integers(0, len(self), n)
        return {k: v[idx] for k, v in self.data.items()}

    def state_dict(self) -> dict[str, Any]:
        return {"pos": self.pos, "full": self.full, "data": self.data}

    def load_state_dict(self, s: dict[str, Any]) -> None:
        self.pos, self.full, self.data = s["pos"], s["full"], s["data"]
        self.capacity = len(self.data["action"])


# --------------------------------------------------------------------- rollout
class Rollout:
    """``n`` episodes of one world, turned into per-agent experiences as agents move."""

    STATE = (
        "agents",
        "points",
        "visited",
        "t",
        "turn",
        "terminated",
        "truncated",
        "completion",
        "step_reward",
    )

    def __init__(
        self,
        spec: WorldSpec,
        n: int,
        obs_spec: ObservationSpec,
        rng: np.random.Generator,
        reward_scale: float = 1.0,
    ) -> None:
        self.spec, self.obs_spec, self.reward_scale = spec, obs_spec, np.float32(reward_scale)
        self.batch = CoverageBatch.random(spec, n, rng)
        ls, gs = obs_spec.shapes(spec.rows, spec.cols)
        a = spec.n_agents
        self.p_local = np.zeros((a, n, *ls), np.float32)
        self.p_glob = np.zeros((a, n, *gs), np.float32)
        self.p_action = np.zeros((a, n), np.int64)
        self.p_reward = np.zeros((a, n), np.float32)
        self.p_valid = np.zeros((a, n), bool)
        self.p_expert = np.zeros((a, n, 4), bool)
        self.bound = self._maxmin()

    def _maxmin(self, mask: np.ndarray | None = None) -> np.ndarray:
        from world.bounds import maxmin_bound

        b = self.batch
        agents, points = (b.agents, b.points) if mask is None else (b.agents[mask], b.points[mask])
        return maxmin_bound(self.spec.rows, self.spec.cols, agents, points)

    def observe(self) -> tuple[np.ndarray, np.ndarray]:
        return observe(self.batch, self.obs_spec)

    def advance(
        self,
        local: np.ndarray,
        glob: np.ndarray,
        actions: np.ndarray,
        rng: np.random.Generator,
        expert: np.ndarray | None = None,
    ) -> tuple[list[dict[str, np.ndarray]], list[tuple[int, int]]]:
        """Move the current agent; return finished experiences and finished episodes
        as (completion or -1, max-min bound). ``expert`` (B, 4): the teacher's labels of
        this state (stored with the experience that starts here)."""
        b, d = self.batch, self.batch.turn
        active = ~b.done
        out = []
        m = self.p_valid[d] & active  # agent d's previous experience ends at its new state
        if m.any():
            out.append(self._experience(d, m, local[m], glob[m], 0.0))
        reward = b.move(actions).astype(np.float32)
        self.p_reward += reward[None, :]
        self.p_local[d], self.p_glob[d] = local, glob
        self.p_action[d], self.p_reward[d], self.p_valid[d] = actions, reward, active
        self.p_expert[d] = False if expert is None else expert
        ended = active & b.terminated
        if ended.any():
            for e in range(self.spec.n_agents):
                me = self.p_valid[e] & ended
                if me.any():
                    out.append(
                        self._experience(e, me, self.p_local[e][me], self.p_glob[e][me], 1.0)
                    )
            self.p_valid[:, ended] = False
        episodes: list[tuple[int, int]] = []
        if b.turn == 0 and b.done.any():
            done = b.done.copy()
            self.p_valid[:, done] = False  # truncated: dropped
            episodes = list(
                zip(b.completion[done].tolist(), self.bound[done].tolist(), strict=True)
            )
            b.reset(done, rng)
            self.bound[done] = self._maxmin(done)
        return out, episodes

    def _experience(
        self, e: int, m: np.ndarray, nl: np.ndarray, ng: np.ndarray, done: float
    ) -> dict[str, np.ndarray]:
        return {
            "local": self.p_local[e][m],
            "glob": self.p_glob[e][m],
            "next_local": nl,
            "next_glob": ng,
            "action": self.p_action[e][m],
            "reward": self.p_reward[e][m] * self.reward_scale,
            "done": np.full(int(m.sum()), done, np.float32),
            "expert": self.p_expert[e][m],
        }

    def state_dict(self) -> dict[str, Any]:
        s = {k: copy.deepcopy(getattr(self.batch, k)) for k in self.STATE}
        s.update(
            p_local=self.p_local,
            p_glob=self.p_glob,
            p_action=self.p_action,
            p_reward=self.p_reward,
            p_valid=self.p_valid,
            p_expert=self.p_expert,
            bound=self.bound,
        )
        return s

    def load_state_dict(self, s: dict[str, Any]) -> None:
        for k in self.STATE:
            setattr(self.batch, k, s[k])
        for k in ("p_local", "p_glob", "p_action", "p_reward", "p_valid", "p_expert", "bound"):
            setattr(self, k, s[k])


# -------------------------------------------------------------------- evaluate
def evaluate_net(net: QNet, instances: Any, device: torch.device) -> dict[str, Any]:
    """Greedy evaluation on an InstanceSet with the shared evaluator
    (:func:`world.evaluate.evaluate`); ``ratio`` is the mean per-instance ratio
    to the exact optimum, or to the subset-3 bound where the optimum is out of reach."""
    from world.evaluate import evaluate

    was_training = net.training
    summary = evaluate(DDQNPolicy(net, device=device), instances).summary()
    net.train(was_training)
    exact = summary["ratio_optimum"] is not None
    keep = (
        "mean",
        "ratio_optimum",
        "ratio_tight",
        "ratio_maxmin",
        "optimal_fraction",
        "finished_fraction",
        "mean_optimum",
        "mean_tight",
        "mean_maxmin",
    )
    return {
        "ratio": summary["ratio_optimum"] if exact else summary["ratio_tight"],
        "reference": "optimum" if exact else "subset-3 bound",
        **{k: summary[k] for k in keep},
    }


# ----------------------------------------------------------------------- train
def linear(start: float, end: float, fraction: float, progress: float) -> float:
    if fraction <= 0:
        return end
    return start + (end - start) * min(progress / fraction, 1.0)


class Trainer:
    """Owns every piece of a run's state, so a checkpoint is one ``state_dict``."""

    EVAL_SET = (
        "eval_world",
        "eval_instances",
        "eval_seed",
        "eval_max_steps",
    )  # args that fix the held-out set

    def __init__(self, args: Args) -> None:
        if args.variant not in ("avg", "maxpool", "none"):
            raise ModelError(f"unknown variant {args.variant!r}")
        if args.exploration not in ("epsilon", "softmax"):
            raise ModelError(f"unknown exploration {args.exploration!r}: epsilon or softmax")
        if args.loss not in ("mse", "huber"):
            raise ModelError(f"unknown loss {args.loss!r}: mse or huber")
        if (args.demos or args.guide_start > 0) and not args.guide:
            raise ModelError("--demos and --guide-start need a --guide policy")
        from world.policies import BASELINES

        for flag, name in (("--guide", args.guide), ("--teacher", args.teacher)):
            if name is not None and name not in ("optimum", "best", *BASELINES):
                raise ModelError(
                    f"{flag}: unknown policy {name!r} (optimum, best, {', '.join(BASELINES)})"
                )
        self.args = args
        torch.set_num_threads(max(1, args.threads))
        torch.manual_seed(args.seed)
        self.rng = np.random.default_rng(args.seed)
        self.device = pick_device(args.device)
        self.cfg = net_config(args)
        self.obs_spec = self.cfg.obs_spec
        self.worlds = [parse_world(w, args.max_steps) for w in args.world]
        self.net = QNet(self.cfg).to(self.device)
        self.target = copy.deepcopy(self.net)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=args.lr)
        ls, gs = self.obs_spec.shapes(*self.cfg.canvas)
        self.replay = Replay(args.buffer_size, ls, gs)
        self.demo: Replay | None = None  # filled by prefill_demos()
        self.rollouts = [
            Rollout(
                w,
                args.num_envs,
                self.obs_spec,
                self.rng,
                1.0 / w.n_agents if args.per_agent_reward else 1.0,
            )
            for w in self.worlds
        ]
        self.guide = make_guide(args.guide) if args.guide else None
        self.teachers = [make_guide(args.teacher, w) for w in self.worlds] if args.teacher else None
        self.eval_spec = parse_world(args.eval_world or args.world[0], args.eval_max_steps)
        from world.instances import InstanceSet

        self.evalset = InstanceSet.random(self.eval_spec, args.eval_instances, args.eval_seed)
        self.out = Path(args.out)
        self.steps = self.grad_steps = self.episodes = self.moves = 0
        self.wall = 0.0
        self.next_eval = 0
        self.best: dict[str, Any] | None = None
        self.recent: list[float] = []  # completion / max-min of recent training episodes
        self.commands: list[str] = []  # every invocation of this run (the first one, then resumes)
        self._stop = False

    # ---------------------------------------------------------------- acting
    @property
    def progress(self) -> float:
        return self.steps / max(self.args.total_steps, 1)

    def epsilon(self) -> float:
        a = self.args
        if a.exploration == "softmax":
            return linear(a.temp_start, a.temp_end, a.eps_fraction, self.progress)
        return linear(a.eps_start, a.eps_end, a.eps_fraction, self.progress)

    def guide_prob(self) -> float:
        return (
            linear(self.args.guide_start, 0.0, self.args.guide_fraction, self.progress)
            if self.guide
            else 0.0
        )

    def select(
        self, ro: Rollout, local: np.ndarray, glob: np.ndarray, guide_p: float
    ) -> np.ndarray:
        n = len(local)
        with torch.no_grad():
            q = (
                self.net(
                    torch.from_numpy(local).to(self.device), torch.from_numpy(glob).to(self.device)
                )
                .cpu()
                .numpy()
            )
        if self.args.exploration == "softmax":
            z = q / max(self.epsilon(), 1e-6)
            p = np.exp(z - z.max(1, keepdims=True))
            p /= p.sum(1, keepdims=True)
            actions = (p.cumsum(1) > self.rng.random((n, 1))).argmax(1)
        else:
            explore = self.rng.random(n) < self.epsilon()
            actions = np.where(explore, self.rng.integers(0, 4, n), q.argmax(1))
        if guide_p > 0:
            use = self.rng.random(n) < guide_p
            if use.any():
                actions = np.where(use, self.guide.act(ro.batch), actions)
        return actions.astype(np.int64)

    def prefill_demos(self) -> None:
        """Run the guide alone for ``demos`` episodes per world into the demo buffer."""
        assert self.guide is not None
        rng = np.random.default_rng(self.args.seed + 1)
        collected: list[dict[str, np.ndarray]] = []
        for w in self.worlds:
            ro = Rollout(w, min(self.args.num_envs, self.args.demos), self.obs_spec, rng)
            self.guide.reset(ro.batch)
            done = 0
            while done < self.args.demos:
                local, glob = ro.observe()
                actions = np.asarray(self.guide.act(ro.batch), np.int64)
                exps, eps = ro.advance(local, glob, actions, rng, np.eye(4, dtype=bool)[actions])
                collected += exps
                done += len(eps)
                if eps:
                    self.guide.reset(ro.batch)
        ls, gs = self.obs_spec.shapes(*self.cfg.canvas)
        self.demo = Replay(sum(len(e["action"]) for e in collected), ls, gs)
        for e in collected:
            self.demo.add(e)
        log.info(
            "demonstrations",
            extra={
                "guide": self.args.guide,
                "episodes": self.args.demos,
                "experiences": len(self.demo),
            },
        )

    # -------------------------------------------------------------- learning
    def update(self, demo_only: bool = False) -> float:
        """One Double-DQN gradient step (eq. 4-5) on a uniform batch, plus the margin term
        on the labelled samples (demonstrations, teacher labels)."""
        a = self.args
        n_demo = int(round(a.batch_size * a.demo_fraction)) if self.demo is not None else 0
        if demo_only:
            n_demo = a.batch_size
        parts = (
            [self.replay.sample(a.batch_size - n_demo, self.rng)] if n_demo < a.batch_size else []
        )
        if n_demo:
            parts.append(self.demo.sample(n_demo, self.rng))
        b = {
            k: torch.from_numpy(np.concatenate([p[k] for p in parts])).to(self.device)
            for k in parts[-1]
        }
        q_all = self.net(b["local"].float(), b["glob"].float())
        q = q_all.gather(1, b["action"][:, None]).squeeze(1)
        with torch.no_grad():
            nl, ng = b["next_local"].float(), b["next_glob"].float()
            a_next = self.net(nl, ng).argmax(1, keepdim=True)  # online picks (eq. 5)
            q_next = self.target(nl, ng).gather(1, a_next).squeeze(1)  # target evaluates
            y = b["reward"] + a.gamma * (1.0 - b["done"]) * q_next
        loss = F.mse_loss(q, y) if a.loss == "mse" else F.smooth_l1_loss(q, y)
        labelled = b["expert"].any(1)
        if a.margin > 0 and labelled.any():
            expert = b["expert"][labelled]
            ql = q_all[labelled]
            best_expert = ql.masked_fill(~expert, -torch.inf).max(1).values
            jm = (ql + a.margin * (~expert).float()).max(1).values - best_expert
            loss = loss + jm.mean()
        if a.lr_end is not None:
            for group in self.opt.param_groups:
                group["lr"] = linear(a.lr, a.lr_end, 1.0, self.progress)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.net.parameters(), 10.0)
        self.opt.step()
        self.grad_steps += 1
        if a.tau < 1.0:
            with torch.no_grad():
                for pt, po in zip(self.target.parameters(), self.net.parameters(), strict=True):
                    pt.lerp_(po, a.tau)
        elif self.grad_steps % a.target_every == 0:
            self.target.load_state_dict(self.net.state_dict())
        return float(loss.detach())

    # ------------------------------------------------------------ bookkeeping
    def evaluate(self) -> dict[str, Any]:
        figs = evaluate_net(self.net, self.evalset, self.device)
        rec = {
            "steps": self.steps,
            "grad_steps": self.grad_steps,
            "episodes": self.episodes,
            "wall_s": round(self.wall, 2),
            "epsilon": round(self.epsilon(), 4),
            **{k: round(v, 5) if isinstance(v, float) else v for k, v in figs.items()},
        }
        self.out.mkdir(parents=True, exist_ok=True)
        with open(self.out / "evals.jsonl", "a") as f:
            f.write(json.dumps(rec) + "\n")
        if self.best is None or rec["ratio"] < self.best["eval"]["ratio"]:
            self.best = {
                "eval": rec,
                "state": {k: v.detach().cpu().clone() for k, v in self.net.state_dict().items()},
            }
        log.info(
            "evaluation", extra={k: rec[k] for k in ("steps", "episodes", "ratio", "ratio_maxmin")}
        )
        return rec

    def state_dict(self) -> dict[str, Any]:
        return {
            "args": asdict(self.args),
            "net": self.net.state_dict(),
            "target": self.target.state_dict(),
            "opt": self.opt.state_dict(),
            "replay": self.replay.state_dict(),
            "demo": self.demo.state_dict() if self.demo is not None else None,
            "rollouts": [r.state_dict() for r in self.rollouts],
            "rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "guide": _guide_state(self.guide),
            "counters": {
                "steps": self.steps,
                "grad_steps": self.grad_steps,
                "episodes": self.episodes,
                "moves": self.moves,
                "wall": self.wall,
                "next_eval": self.next_eval,
            },
            "best": self.best,
            "recent": self.recent,
            "commands": self.commands,
        }

    def load_state_dict(self, s: dict[str, Any]) -> None:
        self.net.load_state_dict(s["net"])
        self.target.load_state_dict(s["target"])
        self.opt.load_state_dict(s["opt"])
        self.replay.load_state_dict(s["replay"])
        if s["demo"] is not None:
            ls, gs = self.obs_spec.shapes(*self.cfg.canvas)
            self.demo = Replay(1, ls, gs)
            self.demo.load_state_dict(s["demo"])
        for r, rs in zip(self.rollouts, s["rollouts"], strict=True):
            r.load_state_dict(rs)
        self.rng.bit_generator.state = s["rng"]
        torch.set_rng_state(s["torch_rng"])
        if (
            self.guide is not None
            and s.get("guide") is not None
            and hasattr(self.guide, "load_state_dict")
        ):
            self.guide.load_state_dict(s["guide"])
        for k, v in s["counters"].items():
            setattr(self, k, v)
        self.best, self.recent = s["best"], s["recent"]
        self.commands = s.get("commands", [])

    def save_checkpoint(self) -> Path:
        self.out.mkdir(parents=True, exist_ok=True)
        path = self.out / "checkpoint.pt"
        tmp = path.with_suffix(".tmp")
        torch.save(self.state_dict(), tmp)
        tmp.replace(path)
        return path

    def load_checkpoint(self) -> None:
        path = self.out / "checkpoint.pt"
        if not path.is_file():
            raise ModelError(f"--resume: no checkpoint at {path}")
        saved = torch.load(path, map_location="cpu", weights_only=False)
        if (
            saved["args"]["world"] != self.args.world
            or saved["args"]["variant"] != self.args.variant
        ):
            raise ModelError(f"--resume: {path} belongs to another run (world/variant differ)")
        self.load_state_dict(saved)
        if any(saved["args"].get(k) != getattr(self.args, k) for k in self.EVAL_SET):
            log.warning(
                "--resume with another evaluation set: the best network so far is forgotten"
            )
            self.best, self.next_eval = None, self.steps

    # ------------------------------------------------------------------ loop
    def _on_sigint(self, *_: object) -> None:
        self._stop = True

    def run(self, progress: bool = True) -> dict[str, Any]:
        """Train until total_steps / time_limit / Ctrl-C; returns a summary.

        Ctrl-C (SIGINT, in the main thread) only sets a flag: the run stops at the next
        move (or pretraining step), evaluates, and saves a checkpoint.
        """
        old = signal.signal(signal.SIGINT, self._on_sigint) if _main_thread() else None
        try:
            return self._run(progress)
        finally:
            if old is not None:
                signal.signal(signal.SIGINT, old)

    def _run(self, progress: bool) -> dict[str, Any]:
        a = self.args
        if a.resume:
            self.load_checkpoint()
        else:
            self.out.mkdir(parents=True, exist_ok=True)
            (self.out / "evals.jsonl").write_text("")
            self.next_eval = 0 if a.eval_first else a.eval_every
            if a.demos:
                t_demo = time.monotonic()
                self.prefill_demos()
                for _ in tqdm(
                    range(a.pretrain),
                    desc="pretrain",
                    disable=not progress or not a.pretrain,
                    file=sys.stderr,
                    dynamic_ncols=True,
                ):
                    if self._stop:
                        break
                    self.update(demo_only=True)
                self.wall += time.monotonic() - t_demo  # demonstrations and pretraining count too
        self.commands.append(_command_line())
        if self.guide is not None:
            for ro in self.rollouts:
                self.guide.reset(ro.batch)
        for i, ro in enumerate(self.rollouts):
            if self.teachers:
                self.teachers[i].reset(ro.batch)
        bar = tqdm(
            total=a.total_steps,
            initial=self.steps,
            unit="exp",
            disable=not progress,
            file=sys.stderr,
            dynamic_ncols=True,
            desc="ddqn",
        )
        t_start, wall0, steps0, last_eval = time.monotonic(), self.wall, self.steps, None
        interrupted = False
        try:
            while self.steps < a.total_steps and not self._stop:
                if a.time_limit and self.wall >= a.time_limit:
                    break
                if self.steps >= self.next_eval:
                    last_eval = self.evaluate()
                    self.next_eval += a.eval_every
                g = self.guide_prob()
                n_new = 0
                for i, ro in enumerate(self.rollouts):
                    local, glob = ro.observe()
                    actions = self.select(ro, local, glob, g)
                    expert = expert_mask(self.teachers[i], ro.batch) if self.teachers else None
                    exps, eps = ro.advance(local, glob, actions, self.rng, expert)
                    if eps and self.teachers:
                        self.teachers[i].reset(ro.batch)
                    for e in exps:
                        self.replay.add(e)
                        n_new += len(e["action"])
                    if eps and self.guide is not None:
                        self.guide.reset(ro.batch)
                    for comp, bound in eps:
                        self.episodes += 1
                        if comp >= 0 and bound > 0:
                            self.recent.append(comp / bound)
                self.recent = self.recent[-500:]
                self.steps += n_new
                self.moves += 1
                if (
                    self.steps >= a.learning_starts
                    and len(self.replay) >= a.batch_size
                    and self.moves % a.train_every == 0
                ):
                    for _ in range(a.updates):
                        self.update()
                self.wall = wall0 + time.monotonic() - t_start
                bar.update(n_new)
                if self.moves % 20 == 0:
                    bar.set_postfix(
                        ep=self.episodes,
                        sps=f"{(self.steps - steps0) / max(time.monotonic() - t_start, 1e-9):.0f}",
                        vs_maxmin=f"{np.mean(self.recent):.2f}" if self.recent else "-",
                        eval=f"{last_eval['ratio']:.3f}" if last_eval else "-",
                        eps=f"{self.epsilon():.3f}",
                        refresh=False,
                    )
        finally:
            bar.close()
        interrupted = self._stop
        final = self.evaluate()
        self.next_eval = self.steps + a.eval_every
        ckpt = self.save_checkpoint()
        summary = {
            "steps": self.steps,
            "grad_steps": self.grad_steps,
            "episodes": self.episodes,
            "wall_s": round(self.wall, 1),
            "final": final,
            "best": self.best["eval"] if self.best else None,
            "interrupted": interrupted,
            "checkpoint": str(ckpt),
        }
        if a.save:
            self.export(a.save)
            summary["saved"] = a.save
        return summary

    def export(self, path: str) -> Path:
        """Write the best evaluated network with its metadata (.json)."""
        net = QNet(self.cfg)
        net.load_state_dict(self.best["state"] if self.best else self.net.state_dict())
        meta = {
            "worlds": self.args.world,
            "variant": self.cfg.variant,
            "seed": self.args.seed,
            "training": {
                "experiences": self.steps,
                "grad_steps": self.grad_steps,
                "episodes": self.episodes,
                "wall_s": round(self.wall, 1),
                "best_at": self.best["eval"] if self.best else None,
                "evals": _read_evals(self.out / "evals.jsonl"),
                "threads": self.args.threads,
                "device": str(self.device),
            },
            "evaluation_during_training": {
                "world": self.eval_spec.__dict__,
                "instances": self.args.eval_instances,
                "seed": self.args.eval_seed,
            },
            "command": self.commands[0] if self.commands else _command_line(),
            "commands": self.commands,
            "args": asdict(self.args),
        }
        return save_model(net, path, meta)


def _read_evals(path: Path) -> list[dict[str, Any]]:
    return (
        [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
        if path.is_file()
        else []
    )


def _guide_state(guide: Any) -> Any:
    return guide.state_dict() if guide is not None and hasattr(guide, "state_dict") else None


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _command_line() -> str:
    """This process's command line, as the user would type it."""
    import shlex

    argv = list(sys.argv)
    if argv and (argv[0].endswith("train_ddqn.py") or argv[0] == "-m"):
        argv[0] = "python -m models.train_ddqn"
    elif argv and argv[0].endswith(("cli.py", "swarm-companion")):
        argv[0] = "swarm-companion"
    return " ".join([argv[0], *map(shlex.quote, argv[1:])])


def train(args: Args, progress: bool = True) -> dict[str, Any]:
    """Run (or resume) one training; returns its summary."""
    for name in (
        "total_steps",
        "num_envs",
        "buffer_size",
        "batch_size",
        "eval_instances",
        "target_every",
        "train_every",
        "updates",
    ):
        if getattr(args, name) < 1:
            raise ModelError(f"--{name.replace('_', '-')} must be >= 1")
    if not math.isfinite(args.gamma) or not 0 <= args.gamma <= 1:
        raise ModelError("--gamma must be in [0, 1]")
    return Trainer(args).run(progress)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    summary = train(args_from_namespace(parser.parse_args(argv)))
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

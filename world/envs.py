"""The coverage world through the standard RL APIs, for users of other RL libraries.

* :class:`CoverageEnv` - Gymnasium: one action per agent per step (MultiDiscrete), applied
  in turn order; the observation holds every agent's (local, global) maps at the start of
  the step.
* :class:`CoverageAECEnv` - PettingZoo AEC: agents act one after another, each observing
  the moves already made in the step, exactly as the rules define turns.

Both wrap a one-episode :class:`~world.core.CoverageBatch`: the rules live in
one place only.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from pettingzoo import AECEnv

from world.core import ACTIONS, CoverageBatch, WorldSpec
from world.observation import ObservationSpec, observe


def _obs_space(world: WorldSpec, obs: ObservationSpec, n: int | None = None) -> spaces.Dict:
    local, glob = obs.shapes(world.rows, world.cols)
    lead = () if n is None else (n,)
    hi = float(max(world.n_agents, world.n_points))
    return spaces.Dict(
        {
            "local": spaces.Box(0.0, hi, lead + local, np.float32),
            "global": spaces.Box(0.0, hi, lead + glob, np.float32),
        }
    )


def _render_text(batch: CoverageBatch) -> str:
    rows, cols = batch.spec.rows, batch.spec.cols
    board = [["." for _ in range(cols)] for _ in range(rows)]
    if batch.blocked is not None:
        for r, c in zip(*np.nonzero(batch.blocked), strict=True):
            board[r][c] = "#"
    for (r, c), v in zip(batch.points[0], batch.visited[0], strict=True):
        board[r][c] = "o" if v else "X"
    for i, (r, c) in enumerate(batch.agents[0]):
        board[r][c] = str(i % 10)
    return "\n".join("".join(row) for row in board) + f"\nt={batch.t[0]}\n"


class CoverageEnv(gym.Env):
    """Gymnasium environment: the whole swarm as one agent with a MultiDiscrete action."""

    metadata = {"render_modes": ["ansi"]}

    def __init__(
        self, world: WorldSpec, obs: ObservationSpec | None = None, render_mode: str | None = None
    ):
        self.world = world
        self.obs_spec = obs or ObservationSpec()
        self.action_space = spaces.MultiDiscrete([len(ACTIONS)] * world.n_agents)
        self.observation_space = _obs_space(world, self.obs_spec, world.n_agents)
        self.render_mode = render_mode
        self.batch: CoverageBatch | None = None

    def _observation(self) -> dict[str, np.ndarray]:
        assert self.batch is not None
        locals_, globals_ = zip(
            *(observe(self.batch, self.obs_spec, d) for d in range(self.world.n_agents)),
            strict=True,
        )
        return {"local": np.concatenate(locals_), "global": np.concatenate(globals_)}

    def _info(self) -> dict[str, Any]:
        assert self.batch is not None
        return {
            "t": int(self.batch.t[0]),
            "visited": int(self.batch.visited[0].sum()),
            "completion": int(self.batch.completion[0]),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if options and "agents" in options:
            agents = np.asarray(options["agents"], dtype=np.int64)[None]
            points = np.asarray(options["points"], dtype=np.int64)[None]
            self.batch = CoverageBatch(self.world, agents, points, options.get("blocked"))
        else:
            self.batch = CoverageBatch.random(
                self.world, 1, self.np_random, (options or {}).get("blocked")
            )
        return self._observation(), self._info()

    def step(self, action):
        assert self.batch is not None, "call reset() first"
        reward, _ = self.batch.step(np.asarray(action, dtype=np.int64)[None])
        return (
            self._observation(),
            float(reward[0]),
            bool(self.batch.terminated[0]),
            bool(self.batch.truncated[0]),
            self._info(),
        )

    def render(self):
        if self.render_mode == "ansi" and self.batch is not None:
            return _render_text(self.batch)
        return None


class CoverageAECEnv(AECEnv):
    """PettingZoo AEC environment: agents ``drone_0`` ... act in turn.

    Each agent's reward is the reward of its own move (+r_p / -r_n); summing the agents'
    rewards over a step gives the system reward r(t) of the paper.
    """

    metadata = {"render_modes": ["ansi"], "name": "coverage_v0", "is_parallelizable": False}

    def __init__(
        self, world: WorldSpec, obs: ObservationSpec | None = None, render_mode: str | None = None
    ):
        super().__init__()
        self.world = world
        self.obs_spec = obs or ObservationSpec()
        self.possible_agents = [f"drone_{i}" for i in range(world.n_agents)]
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self._obs_space = _obs_space(world, self.obs_spec)
        self._act_space = spaces.Discrete(len(ACTIONS))
        self.render_mode = render_mode
        self.batch: CoverageBatch | None = None

    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Space:
        return self._act_space

    def observe(self, agent: str) -> dict[str, np.ndarray]:
        assert self.batch is not None
        local, glob = observe(self.batch, self.obs_spec, self._index[agent])
        return {"local": local[0], "global": glob[0]}

    def reset(self, seed: int | None = None, options: dict | None = None) -> None:
        rng = np.random.default_rng(seed)
        if options and "agents" in options:
            self.batch = CoverageBatch(
                self.world,
                np.asarray(options["agents"], dtype=np.int64)[None],
                np.asarray(options["points"], dtype=np.int64)[None],
                options.get("blocked"),
            )
        else:
            self.batch = CoverageBatch.random(self.world, 1, rng, (options or {}).get("blocked"))
        self.agents = list(self.possible_agents)
        self.rewards = {a: 0.0 for a in self.agents}
        self._cumulative_rewards = {a: 0.0 for a in self.agents}
        self.terminations = {a: bool(self.batch.terminated[0]) for a in self.agents}
        self.truncations = {a: False for a in self.agents}
        self.infos: dict[str, dict[str, int]] = {a: {} for a in self.agents}
        self.agent_selection = self.agents[0]

    def step(self, action) -> None:
        assert self.batch is not None, "call reset() first"
        agent = self.agent_selection
        if self.terminations[agent] or self.truncations[agent]:
            self._was_dead_step(action)
            return
        self._cumulative_rewards[agent] = 0.0
        reward = float(self.batch.move(np.array([int(action)]))[0])
        self.rewards = {a: 0.0 for a in self.agents}
        self.rewards[agent] = reward
        done_t, done_tr = bool(self.batch.terminated[0]), bool(self.batch.truncated[0])
        for a in self.agents:
            self.terminations[a] = done_t
            self.truncations[a] = done_tr
            self.infos[a] = {"t": int(self.batch.t[0]), "completion": int(self.batch.completion[0])}
        self.agent_selection = self.possible_agents[self.batch.turn]
        self._accumulate_rewards()

    def render(self):
        if self.render_mode == "ansi" and self.batch is not None:
            return _render_text(self.batch)
        return None

    def close(self) -> None:
        """Nothing to release (text rendering only); PettingZoo's API test asks for it."""

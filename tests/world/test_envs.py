"""The batched rules, the Gymnasium env and the PettingZoo AEC env agree step for step."""

import numpy as np
from pettingzoo.test import api_test

from world.core import CoverageBatch, WorldSpec
from world.envs import CoverageAECEnv, CoverageEnv
from world.observation import ObservationSpec, observe

SPEC = WorldSpec(6, 6, 3, 4, max_steps=20)
OBS = ObservationSpec(local_size=3, downsample=2)


def _case(seed):
    rng = np.random.default_rng(seed)
    b = CoverageBatch.random(SPEC, 1, rng)
    actions = rng.integers(0, 4, (SPEC.step_limit, SPEC.n_agents))
    return b.agents[0].copy(), b.points[0].copy(), actions


def test_gymnasium_matches_the_batch():
    for seed in range(5):
        agents, points, actions = _case(seed)
        env = CoverageEnv(SPEC, OBS)
        obs, info = env.reset(options={"agents": agents, "points": points})
        batch = CoverageBatch(SPEC, agents[None], points[None])
        assert env.observation_space.contains(obs)
        for step in actions:
            obs, reward, terminated, truncated, info = env.step(step)
            r, done = batch.step(step[None])
            assert (env.batch.agents == batch.agents).all()
            assert (
                reward == r[0]
                and terminated == batch.terminated[0]
                and truncated == batch.truncated[0]
            )
            expected = [observe(batch, OBS, d) for d in range(SPEC.n_agents)]
            assert (obs["local"] == np.concatenate([e[0] for e in expected])).all()
            assert (obs["global"] == np.concatenate([e[1] for e in expected])).all()
            if terminated or truncated:
                break
        assert info["completion"] == batch.completion[0]


def test_pettingzoo_matches_the_batch():
    for seed in range(5):
        agents, points, actions = _case(seed)
        env = CoverageAECEnv(SPEC, OBS)
        env.reset(options={"agents": agents, "points": points})
        batch = CoverageBatch(SPEC, agents[None], points[None])
        for step in actions:
            for d in range(SPEC.n_agents):
                name = env.agent_selection
                assert name == f"drone_{d}"
                obs = env.observe(name)
                local, glob = observe(batch, OBS, d)
                assert (obs["local"] == local[0]).all() and (obs["global"] == glob[0]).all()
                if env.terminations[name] or env.truncations[name]:
                    break
                env.step(int(step[d]))
                reward = batch.move(step[d : d + 1])
                assert env.rewards[name] == reward[0]
                assert (env.batch.agents == batch.agents).all()
            if batch.done[0]:
                break
        assert env.batch.completion[0] == batch.completion[0]
        assert env.batch.t[0] == batch.t[0]


def test_pettingzoo_api():
    api_test(CoverageAECEnv(WorldSpec(5, 5, 2, 3), OBS), num_cycles=30)


def test_gymnasium_env_checker():
    from gymnasium.utils.env_checker import check_env

    check_env(CoverageEnv(WorldSpec(5, 5, 2, 3), OBS), skip_render_check=True)

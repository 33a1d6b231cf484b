"""Reward credit: Resource Collection's difference rewards, the wrapper that trains on them, and
the config key that selects them. Checked numerically on seeded random states."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
import yaml
from pettingzoo.test import parallel_api_test

import envs
from sb3_hepn import make_vec_env
from sb3_hepn.common.wrappers import REWARD_CREDITS, DifferenceRewardWrapper
from sb3_hepn.run.config import ConfigError, default_config, load_config
from sb3_hepn.run.models import build_model


def _team_reward(agents: np.ndarray, env) -> float:
    """The supplement's R from its definition, in plain numpy (not the env's kernel)."""
    pools, obstacles = env.pool_positions, env.obstacle_positions
    d_pool = np.linalg.norm(agents[:, None] - pools[None], axis=-1)  # (N, P)
    nearest = d_pool.min(axis=1).sum() if len(agents) else 0.0
    d_agents = np.linalg.norm(agents[:, None] - agents[None], axis=-1)
    pairs = np.triu(d_agents < env.collision_radius, k=1).sum()
    hits = (np.linalg.norm(agents[:, None] - obstacles[None], axis=-1) < env.collision_radius).sum()
    counts = (d_pool <= env.pool_radius).sum(axis=0).astype(float)
    imbalance = np.abs(counts - counts.mean()).sum()
    return -nearest - env.collision_penalty * (pairs + hits) - env.balance_penalty * imbalance


def _random_state(rng: np.random.Generator, n_agents: int, n_obstacles: int):
    """A Resource Collection env whose agents sit at random, many of them on a pool or on each other."""
    env = envs.make_parallel_env(
        "resource_collection",
        n_agents=n_agents,
        n_pools=int(rng.integers(1, 5)),
        n_obstacles=n_obstacles,
        collision_penalty=float(rng.uniform(0.0, 3.0)),
        balance_penalty=float(rng.uniform(0.0, 3.0)),
    )
    env.reset(seed=int(rng.integers(1 << 30)))
    near = env.pool_positions[rng.integers(len(env.pool_positions), size=n_agents)]
    agents = np.where(
        rng.random((n_agents, 1)) < 0.6,
        near + rng.normal(0.0, env.pool_radius, (n_agents, 2)),
        rng.normal(0, 2, (n_agents, 2)),
    )
    env.agent_positions = agents
    return env


@pytest.mark.parametrize("seed", range(3))
def test_difference_rewards_are_the_team_reward_minus_the_one_without_the_agent(seed) -> None:
    rng = np.random.default_rng(seed)
    for _ in range(40):
        n = int(rng.integers(1, 9))
        env = _random_state(rng, n, int(rng.integers(0, 3)))
        agents = env.agent_positions
        team = _team_reward(agents, env)
        expected = [team - _team_reward(np.delete(agents, i, axis=0), env) for i in range(n)]
        np.testing.assert_allclose(env.difference_rewards(), expected, rtol=1e-9, atol=1e-9)
        assert env.team_reward() == pytest.approx(team, rel=1e-9, abs=1e-9)


def test_difference_rewards_credit_an_agent_for_what_it_changes() -> None:
    """Hand-built: two pools, an agent alone on an empty pool beside two agents on the other gains
    what balancing them is worth; an agent that adds to the crowded pool pays for it."""
    env = envs.make_parallel_env("resource_collection", n_agents=3, n_pools=2, n_obstacles=0, balance_penalty=1.0)
    env.reset(seed=0, options={"pool_positions": np.array([[-1.0, 0.0], [1.0, 0.0]])})
    env.agent_positions = np.array([[-1.0, 0.05], [-1.0, -0.05], [1.0, 0.0]])  # no collisions (0.1 apart)
    d = env.difference_rewards()
    # without agent 2: counts (2, 0), imbalance 2; with it (2, 1), imbalance 1: it earns +1
    assert d[2] == pytest.approx(1.0)
    # without agent 0: counts (1, 1), imbalance 0; with it 1: it pays 1, plus its distance 0.05
    assert d[0] == pytest.approx(-1.0 - 0.05)


def test_difference_rewards_keep_every_symmetry() -> None:
    """Rotating, reflecting and translating the whole state changes no difference reward;
    permuting the agents permutes them."""
    rng = np.random.default_rng(7)
    for _ in range(30):
        n = int(rng.integers(2, 9))
        env = _random_state(rng, n, 2)
        before = env.difference_rewards()
        angle = rng.uniform(0, 2 * math.pi)
        q = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
        if rng.random() < 0.5:
            q = q @ np.diag([1.0, -1.0])
        t = rng.normal(0, 3, 2)
        perm = rng.permutation(n)
        env.agent_positions = env.agent_positions[perm] @ q.T + t
        env.entity_positions = env.entity_positions @ q.T + t
        np.testing.assert_allclose(env.difference_rewards(), before[perm], rtol=1e-7, atol=1e-7)


def test_the_wrapper_passes_pettingzoo_s_api_test() -> None:
    parallel_api_test(DifferenceRewardWrapper(envs.make_parallel_env("resource_collection", n_agents=4)), num_cycles=60)


def test_the_learner_gets_difference_rewards_and_the_team_return_is_recorded() -> None:
    """The same seeds and actions with either credit: identical observations and team returns;
    the rows' rewards are each agent's difference reward, and the infos carry the team reward."""
    kwargs = dict(n_agents=4, max_cycles=30)
    team = make_vec_env("resource_collection", 2, kwargs, seed=3)
    credited = make_vec_env("resource_collection", 2, kwargs, seed=3, reward_credit="difference")
    team.reset(), credited.reset()
    rng = np.random.default_rng(0)
    episodes: dict[str, list[float]] = {"team": [], "difference": []}
    for _ in range(65):
        actions = rng.uniform(-1, 1, (8, 2))
        obs_t, r_t, _, info_t = team.step(actions)
        obs_d, r_d, _, info_d = credited.step(actions)
        np.testing.assert_array_equal(obs_t, obs_d)
        np.testing.assert_allclose([info["team_reward"] for info in info_d], r_t, rtol=1e-6)
        if not any("episode" in info for info in info_d):  # after a reset the copies hold the next state
            expected = np.concatenate(credited.env_method("difference_rewards", indices=[0, 4]))
            np.testing.assert_allclose(r_d, expected, rtol=1e-5, atol=1e-6)
            assert not np.allclose(r_d, r_t)
        for name, infos in (("team", info_t), ("difference", info_d)):
            episodes[name] += [info["episode"]["r"] for info in infos if "episode" in info]
    assert len(episodes["team"]) == 4
    np.testing.assert_allclose(episodes["difference"], episodes["team"], rtol=1e-6)  # float64 against float32 sums


def test_reward_credit_is_refused_where_it_is_not_defined() -> None:
    for task in ("rendezvous", "pursuit"):
        with pytest.raises(ValueError, match="has no difference_rewards") as info:
            make_vec_env(task, 1, dict(n_agents=3), reward_credit="difference")
        assert "\n" not in str(info.value)
    with pytest.raises(ValueError, match="reward_credit must be one of"):
        make_vec_env("resource_collection", 1, reward_credit="shapley")


def _wrappers(par_env) -> list[type]:
    """The classes of a ParallelEnv's wrapper chain, outermost first."""
    chain = [type(par_env)]
    while hasattr(par_env, "env"):
        par_env = par_env.env
        chain.append(type(par_env))
    return chain


def test_reward_credit_in_a_config_is_accepted_or_refused_in_one_line(tmp_path) -> None:
    """Seeded cases over tasks, methods and values in each task's shipped config: ``difference``
    only where the task defines it, any other value refused naming the key; an accepted one is
    written back with the resolved config and reaches the model's VecEnv."""
    rng = random.Random(3)
    for case in range(16):
        task = rng.choice(["rendezvous", "pursuit", "resource_collection"])
        algo = rng.choice(["hepn", "egnn", "mlp", "sb3-ppo", "hepn-sac"])
        value = rng.choice([*REWARD_CREDITS, "Difference", 1, None, ["team"]])
        doc = yaml.safe_load(default_config(task).read_text())
        doc[envs.env_id(task)][algo] = {**(doc[envs.env_id(task)][algo] or {}), "reward_credit": value}
        path = tmp_path / f"c{case}.yml"
        path.write_text(yaml.safe_dump(doc))
        good = value == "team" or (value == "difference" and task == "resource_collection")
        try:
            config = load_config(path, task, algo)
        except ConfigError as error:
            assert not good, (task, value, str(error))
            assert "\n" not in str(error) and "reward_credit" in str(error) and str(path) in str(error)
            continue
        assert good, (task, value)
        assert config.reward_credit == value
        assert config.to_yaml_dict()[envs.env_id(task)][algo]["reward_credit"] == value
        if algo != "hepn-sac":  # (its replay buffer is large to allocate; the VecEnv is built the same way)
            venv = build_model(config, seed=0).get_env()
            assert (DifferenceRewardWrapper in _wrappers(venv.venv.vec_envs[0].par_env)) is (value == "difference")


@pytest.mark.parametrize("algorithm", ["ppo", "sac"])
def test_both_trainers_store_each_agent_s_difference_reward(algorithm) -> None:
    """HEPNPPO's rollout buffer and HEPNSAC's team replay buffer keep every row's own reward
    (its agent's ``D_i``), not the team's, while the logged episode return is the team's."""
    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_hepn import HEPNPPO, HEPNSAC

    venv = make_vec_env("resource_collection", 2, dict(n_agents=4, max_cycles=10), seed=0, reward_credit="difference")
    seen: dict[str, list] = {"rewards": [], "team": [], "episodes": []}

    class Record(BaseCallback):
        def _on_step(self) -> bool:
            seen["rewards"].append(np.array(self.locals["rewards"], dtype=np.float32))
            seen["team"].append([info["team_reward"] for info in self.locals["infos"]])
            seen["episodes"] += [info["episode"]["r"] for info in self.locals["infos"] if "episode" in info]
            return True

    if algorithm == "ppo":
        model = HEPNPPO("MlpPolicy", venv, n_steps=12, seed=0)
        model.learn(12 * venv.num_envs, callback=Record())
        stored = model.rollout_buffer.rewards  # (steps, rows)
    else:
        model = HEPNSAC("MlpPolicy", venv, learning_starts=1000, batch_size=8, seed=0)
        model.learn(12 * venv.num_envs, callback=Record())
        stored = model.replay_buffer.rewards[: model.replay_buffer.pos].reshape(12, -1)
    keep = np.arange(12) != 9  # PPO adds gamma V(final observation) at the time limit (step 10)
    np.testing.assert_array_equal(stored[keep], np.stack(seen["rewards"])[keep])
    team = np.asarray(seen["team"])
    by_copy = team.reshape(12, 2, 4)
    assert np.all(by_copy == by_copy[..., :1])  # one team reward per copy and step
    assert not np.allclose(stored, team)  # each agent's credit, not the team reward
    assert len(seen["episodes"]) == 2  # one team episode per copy, its return the team's
    per_copy = by_copy[:10, :, 0].sum(axis=0)  # the first episode: 10 steps
    np.testing.assert_allclose(sorted(seen["episodes"]), sorted(per_copy), rtol=1e-6)

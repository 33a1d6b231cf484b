"""CentralisedCriticWrapper and make_vec_env: the SB3 side of the environments."""

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecMonitor

from envs import TASKS, make_parallel_env
from envs.layout import ObservationLayout
from sb3_hepn import CentralisedCriticWrapper, make_vec_env


def _random_actions(venv, rng):
    return rng.uniform(-1, 1, (venv.num_envs, 2)).astype(np.float32)


# ---------------------------------------------------------------------- wrapper
@pytest.mark.parametrize("task", TASKS)
def test_wrapper_rows_hold_local_then_ego_first_global_state(task, rng):
    env = CentralisedCriticWrapper(make_parallel_env(task, n_agents=4, visual_range=0.3))
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step({a: rng.uniform(-1, 1, 2) for a in env.agents})
    base = env.unwrapped
    layout = env.layout
    assert isinstance(layout, ObservationLayout) and layout.size == env.observation_space("agent_0").shape[0]
    for i, agent in enumerate(env.possible_agents):
        row = obs[agent]
        ego, slots = layout.critic.split(row[layout.critic_slice])
        np.testing.assert_allclose(ego, np.r_[base.agent_positions[i], base.agent_velocities[i]], atol=1e-6)
        assert (slots[:, 0] == 1).all()  # the critic sees every node
        others = [j for j in range(4) if j != i]
        f = layout.critic.offsets()
        relative = base.agent_positions[others] - base.agent_positions[i]
        np.testing.assert_allclose(slots[:3, f["rel_pos"]], relative, atol=1e-5)
        _, local_slots = layout.actor.split(row[layout.actor_slice])
        assert local_slots[:, 0].sum() < layout.actor.n_slots  # while the actor sees only its range


@pytest.mark.parametrize("task", TASKS)
def test_wrapper_passes_pettingzoo_api(task):
    parallel_api_test(CentralisedCriticWrapper(make_parallel_env(task, n_agents=3)), num_cycles=100)


def test_wrapper_rejects_non_swarm_env():
    from pettingzoo import ParallelEnv

    class Plain(ParallelEnv):
        possible_agents = ["a"]

    with pytest.raises(ValueError, match="global_layout|observation_layout"):
        CentralisedCriticWrapper(Plain())


def test_wrapper_layout_pickles():
    import pickle

    layout = CentralisedCriticWrapper(make_parallel_env("resource_collection", n_agents=3)).layout
    assert pickle.loads(pickle.dumps(layout)) == layout


# ---------------------------------------------------------------------- vec env
@pytest.mark.parametrize("task", TASKS)
def test_vec_env_checks(task, rng):
    venv = make_vec_env(task, n_envs=3, env_kwargs=dict(n_agents=4, max_cycles=5), seed=0)
    assert venv.num_envs == 12
    obs = venv.reset()
    assert obs.shape == (12, *venv.observation_space.shape) and obs.dtype == np.float32
    for _ in range(7):
        obs, rewards, dones, infos = venv.step(_random_actions(venv, rng))
        assert obs.shape == (12, venv.layout.size) and rewards.shape == (12,) and rewards.dtype == np.float32
        assert dones.dtype == np.bool_ and len(infos) == 12
        assert len({id(info) for info in infos}) == 12  # no shared dicts
        assert np.isfinite(obs).all() and venv.observation_space.contains(obs[0])


def test_truncation_is_bootstrapped_and_team_episode_reported_once(rng):
    venv = make_vec_env("rendezvous", n_envs=2, env_kwargs=dict(n_agents=3, max_cycles=200), seed=1)
    venv.reset()
    agent0_return = np.zeros(2)
    for t in range(1, 201):
        obs, rewards, dones, infos = venv.step(_random_actions(venv, rng))
        agent0_return += rewards.reshape(2, 3)[:, 0]
        assert dones.all() == (t == 200) and dones.any() == (t == 200)
    for row, info in enumerate(infos):
        assert info["TimeLimit.truncated"] is True
        assert info["terminal_observation"].shape == (venv.layout.size,)
        assert not np.array_equal(info["terminal_observation"], obs[row])  # obs is already the reset one
    episodes = [info["episode"] for info in infos if "episode" in info]
    assert [row for row, info in enumerate(infos) if "episode" in info] == [0, 3]
    np.testing.assert_allclose([e["r"] for e in episodes], agent0_return, rtol=1e-5)
    assert all(e["l"] == 200 for e in episodes)


def test_termination_is_not_marked_as_truncation():
    venv = make_vec_env("pursuit", n_envs=1, env_kwargs=dict(n_agents=2, capture_radius=5.0), seed=0)
    venv.reset()
    _, _, dones, infos = venv.step(np.zeros((2, 2), dtype=np.float32))
    assert dones.all() and all(info["TimeLimit.truncated"] is False for info in infos)


def test_seeds_give_distinct_copies_and_reproducible_resets():
    def first_obs(seed):
        venv = make_vec_env("rendezvous", n_envs=4, env_kwargs=dict(n_agents=3))
        venv.seed(seed)
        return venv.reset().reshape(4, 3, -1)

    a, b, c = first_obs(7), first_obs(7), first_obs(8)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    for k in range(4):
        for m in range(k):
            assert not np.allclose(a[k], a[m])  # copies are clones, but each gets its own seed
    unseeded = make_vec_env("rendezvous", n_envs=2, env_kwargs=dict(n_agents=3)).reset().reshape(2, 3, -1)
    assert not np.allclose(unseeded[0], unseeded[1])
    venv = make_vec_env("rendezvous", n_envs=2, env_kwargs=dict(n_agents=3))
    assert venv.seed(5) == [5, 5, 5, 6, 6, 6]


def test_attributes_methods_and_render_mode_under_vecmonitor():
    venv = make_vec_env("pursuit", n_envs=2, env_kwargs=dict(n_agents=3, render_mode="rgb_array"), seed=0)
    monitored = VecMonitor(venv)
    assert monitored.render_mode == "rgb_array"
    monitored.reset()
    assert monitored.get_attr("n_agents") == [3] * 6
    assert monitored.get_attr("max_cycles", indices=[0, 4]) == [200, 200]
    states = monitored.env_method("state", indices=[0, 3])
    assert states[0].shape == (16,) and not np.allclose(states[0], states[1])
    venv.set_attr("prey_speed", 0.0, indices=[3])
    assert venv.get_attr("prey_speed") == [0.9] * 3 + [0.0] * 3
    # it reaches the simulation (the base env), not a shadow on the critic's wrapper
    copy = venv._copies([3])[0]
    assert "prey_speed" not in vars(copy) and copy.unwrapped.prey_speed == 0.0
    prey = [env.unwrapped.prey_position.copy() for env in venv._copies([0, 3])]
    venv.step(np.zeros((venv.num_envs, 2), dtype=np.float32))
    moved = [not np.allclose(env.unwrapped.prey_position, before) for env, before in zip(venv._copies([0, 3]), prey)]
    assert moved == [True, False]
    frame = monitored.render()
    assert frame.shape == (400, 400, 3)
    assert len(venv.get_images()) == 6


def test_sb3_ppo_with_seed_learns_a_few_steps():
    venv = make_vec_env("rendezvous", n_envs=2, env_kwargs=dict(n_agents=3, max_cycles=16))
    model = PPO("MlpPolicy", venv, n_steps=16, batch_size=96, n_epochs=1, seed=0)
    model.learn(96)
    assert len(model.ep_info_buffer) == 2 and all(e["l"] == 16 for e in model.ep_info_buffer)


def test_multiprocess_copies_step(rng):
    venv = make_vec_env("rendezvous", n_envs=2, env_kwargs=dict(n_agents=2, max_cycles=3), seed=0, num_cpus=2)
    try:
        venv.reset()
        for _ in range(3):
            obs, rewards, dones, infos = venv.step(_random_actions(venv, rng))
        assert dones.all() and len({id(i) for i in infos}) == 4
        infos[0]["marker"] = 1
        assert "marker" not in infos[1]
        assert [row for row, info in enumerate(infos) if "episode" in info] == [0, 2]
        with pytest.raises(NotImplementedError, match="num_cpus=0"):
            venv.get_attr("n_agents")
    finally:
        venv.close()


def test_make_vec_env_bad_input():
    with pytest.raises(ValueError, match="task"):
        make_vec_env("soccer")
    with pytest.raises(ValueError, match="n_envs"):
        make_vec_env("rendezvous", n_envs=0)
    with pytest.raises(ValueError, match="n_agents"):
        make_vec_env("rendezvous", env_kwargs=dict(n_agents=0))
    venv = make_vec_env(
        lambda **kw: make_parallel_env("pursuit", **kw), env_kwargs=dict(n_agents=2), centralised_critic=False
    )
    assert venv.layout.critic is None and venv.layout.size == venv.observation_space.shape[0]

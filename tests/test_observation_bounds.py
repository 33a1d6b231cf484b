"""Declared observation and state bounds: finite, never left in long random episodes, tight where
an agent runs straight out from the start bound, and usable by SuperSuit's normalisation."""

from __future__ import annotations

import numpy as np
import pytest
import supersuit as ss

from envs import TASKS, make_parallel_env
from sb3_hepn import CentralisedCriticWrapper

POSITION_KEYS = {"agent_positions", "prey_position", "pool_positions", "obstacle_positions"}


def _random_kwargs(task: str, rng: np.random.Generator) -> dict:
    """Random constructor arguments inside their documented ranges (moderate sizes)."""
    kwargs = dict(
        n_agents=int(rng.integers(1, 7)),
        max_cycles=int(rng.integers(20, 150)),
        dt=float(rng.uniform(0.01, 0.5)),
        v_max=float(rng.uniform(0.1, 3.0)) if rng.random() < 0.5 else tuple(rng.uniform(0.1, 3.0, 2)),
        visual_range=np.inf if rng.random() < 0.2 else float(rng.uniform(0.2, 3.0)),
        spawn=str(rng.choice(["disc", "half_plane"])),
        spawn_radius=float(rng.uniform(0.2, 3.0)),
        spawn_angle=float(rng.uniform(-10, 10)),
    )
    if task == "rendezvous":
        kwargs.update(action_penalty=float(rng.uniform(0, 2)))
    elif task == "pursuit":
        kwargs.update(
            prey_speed=None if rng.random() < 0.3 else float(rng.uniform(0, 3)),
            prey_policy=str(rng.choice(["flee", "random", "static"])),
            prey_sense_range=np.inf if rng.random() < 0.3 else float(rng.uniform(0.1, 3)),
            capture_radius=float(rng.uniform(0.01, 0.3)),
            terminate_on_capture=bool(rng.random() < 0.5),
            prey_visual_range=np.inf if rng.random() < 0.5 else float(rng.uniform(0.2, 3)),
        )
    else:
        kwargs.update(
            n_pools=int(rng.integers(1, 5)),
            n_obstacles=int(rng.integers(0, 4)),
            pool_radius=float(rng.uniform(0.05, 0.5)),
            collision_radius=float(rng.uniform(0.05, 0.5)),
            collision_penalty=float(rng.uniform(0, 5)),
            balance_penalty=float(rng.uniform(0, 5)),
            pool_visual_range=np.inf if rng.random() < 0.5 else float(rng.uniform(0.2, 3)),
        )
    return kwargs


def _near_start_bound(env, rng: np.random.Generator) -> dict:
    """Every position key just inside the start bound R, with velocities far outside their bounds."""
    shapes = {
        "agent_positions": (env.n_agents, 2),
        "prey_position": (2,),
        "pool_positions": (getattr(env, "n_pools", 0), 2),
        "obstacle_positions": (getattr(env, "n_obstacles", 0), 2),
    }
    options = {}
    for key in env.accepted_options:
        if key in POSITION_KEYS:
            direction = rng.normal(size=shapes[key])
            direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
            options[key] = env.start_bound * rng.uniform(0.999, 1 - 1e-12, shapes[key][:-1])[..., None] * direction
        elif key == "agent_velocities":
            options[key] = rng.normal(scale=10.0, size=(env.n_agents, 2))
        elif key == "prey_velocity":
            options[key] = rng.normal(scale=10.0, size=2)
    return options


def _assert_inside(env, obs: dict) -> None:
    base = env.unwrapped
    for agent, row in obs.items():
        assert env.observation_space(agent).contains(row), agent  # [local | global]
        assert base.observation_space(agent).contains(base.observation_rows[base.possible_agents.index(agent)])
    assert base.state_space.contains(base.state())


def _actions(env, rng: np.random.Generator, outward: bool) -> dict:
    """Random commands well outside the box (clipped), or every agent straight away from the origin."""
    base = env.unwrapped
    if outward:
        away = base.agent_positions / np.maximum(np.linalg.norm(base.agent_positions, axis=1, keepdims=True), 1e-12)
        action = 2 * base.v_max * np.sign(away)
    else:
        action = rng.uniform(-2, 2, (base.n_agents, 2)) * base.v_max
    return dict(zip(env.agents, action))


@pytest.mark.parametrize("task", TASKS)
def test_long_random_episodes_stay_inside_the_declared_spaces(task):
    rng = np.random.default_rng(2024 + TASKS.index(task))
    for trial in range(8):
        env = CentralisedCriticWrapper(make_parallel_env(task, **_random_kwargs(task, rng)))
        base = env.unwrapped
        for space in (env.observation_space("agent_0"), base.observation_space("agent_0"), base.state_space):
            assert np.isfinite(space.low).all() and np.isfinite(space.high).all()
            assert (space.low < space.high).all()  # no zero-width field: normalisable
            assert space.dtype == np.float32
        for episode in range(2):
            options = _near_start_bound(base, rng) if episode else None
            obs, _ = env.reset(seed=trial, options=options)
            _assert_inside(env, obs)
            outward = bool(rng.random() < 0.5)
            while env.agents:
                obs, rewards, *_ = env.step(_actions(env, rng, outward))
                _assert_inside(env, obs)
                assert all(np.isfinite(r) and abs(r) <= base.reward_bound() for r in rewards.values())


def test_the_position_bounds_are_reached_running_out_from_the_start_bound():
    # agents on the start bound, moving diagonally at full speed: they end on the position bound
    env = make_parallel_env("rendezvous", n_agents=3, v_max=(1.0, 0.5), max_cycles=40, dt=0.2, spawn_radius=0.5)
    direction = env.v_max / np.linalg.norm(env.v_max)
    start = env.start_bound * (1 - 1e-12) * np.array([direction, direction, direction])
    obs, _ = env.reset(seed=0, options={"agent_positions": start})
    while env.agents:
        obs, *_ = env.step(dict.fromkeys(env.agents, env.v_max))
        assert all(env.observation_space(a).contains(o) for a, o in obs.items())
    assert np.linalg.norm(env.agent_positions, axis=1).min() == pytest.approx(env.position_bound("agent"), rel=1e-9)

    # a fleeing prey that senses its single pursuer at any distance runs straight out at prey_speed
    env = make_parallel_env("pursuit", n_agents=1, prey_sense_range=np.inf, prey_speed=2.0, max_cycles=30)
    obs, _ = env.reset(seed=0, options={"agent_positions": [[0.0, 0.0]], "prey_position": [0.0, env.start_bound]})
    while env.agents:
        obs, *_ = env.step({"agent_0": np.zeros(2)})
        assert env.observation_space("agent_0").contains(obs["agent_0"])
    assert np.linalg.norm(env.prey_position) == pytest.approx(env.position_bound("prey"), rel=1e-9)


@pytest.mark.parametrize("task", TASKS)
def test_bounds_follow_the_constructor_arguments(task):
    env = make_parallel_env(
        task, n_agents=3, visual_range=0.7, v_max=(1.0, 0.25), spawn_radius=2.0, max_cycles=10, dt=0.5
    )
    layout, f = env.observation_layout, env.observation_layout.offsets()
    low, high = (layout.split(b) for b in env.observation_bounds())
    global_low, global_high = (layout.split(b) for b in env.observation_bounds(global_view=True))
    position = 2.0 + 2 * 10 * 0.5 * np.hypot(1.0, 0.25)
    np.testing.assert_allclose(high[0], [position, position, 1.0, 0.25], rtol=1e-6)
    np.testing.assert_array_equal(low[0], -high[0])
    agents = [k for k, t in enumerate(layout.slot_types) if t == "agent"]
    np.testing.assert_allclose(high[1][agents][:, f["rel_pos"]], 0.7, rtol=1e-6)  # the finite visual range
    np.testing.assert_allclose(global_high[1][agents][:, f["dist"]], 2 * position, rtol=1e-6)  # both ends
    np.testing.assert_allclose(high[1][agents][:, f["vel"]], [[1.0, 0.25]] * 2, rtol=1e-6)
    for slots in (low[1], global_low[1]):
        assert (slots[:, f["cos"]] == -1).all() and (slots[:, f["present"]] == 0).all()
    if task == "pursuit":  # observed at any distance: the reach of the agents' and the prey's bounds
        prey = env.start_bound + 10 * 0.5 * env.prey_speed
        np.testing.assert_allclose(high[1][-1, f["dist"]], position + prey, rtol=1e-6)
        np.testing.assert_allclose(high[1][-1, f["vel"]], env.prey_speed, rtol=1e-6)
    if task == "resource_collection":  # static entities: unit velocity interval, positions within R
        entities = [k for k, t in enumerate(layout.slot_types) if t != "agent"]
        np.testing.assert_array_equal(high[1][entities][:, f["vel"]], 1.0)
        assert env.state_space.high[2 * 3] == pytest.approx(env.start_bound, rel=1e-6)


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("centralised", [False, True])
def test_supersuit_normalize_obs_accepts_the_env(task, centralised):
    env = make_parallel_env(task, n_agents=3)
    env = ss.normalize_obs_v0(CentralisedCriticWrapper(env) if centralised else env)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(20):
        rows = np.stack(list(obs.values()))
        assert np.isfinite(rows).all() and rows.min() >= 0 and rows.max() <= 1
        obs, *_ = env.step({a: rng.uniform(-1, 1, 2) for a in env.agents})


def test_wrapper_space_is_the_local_then_the_global_bounds_and_follows_max_cycles():
    base = make_parallel_env("resource_collection", n_agents=3, visual_range=0.5, max_cycles=20)
    env = CentralisedCriticWrapper(base)
    space = env.observation_space("agent_1")
    assert space is env.observation_space("agent_0") and env.observation_spaces["agent_2"] is space
    (low, high), (global_low, global_high) = base.observation_bounds(), base.observation_bounds(global_view=True)
    np.testing.assert_array_equal(space.low, np.r_[low, global_low])
    np.testing.assert_array_equal(space.high, np.r_[high, global_high])
    assert (global_high > high).any()  # the global part has no visual range
    base.max_cycles = 40
    bigger = env.observation_space("agent_0")
    assert bigger is not space and bigger.high[0] > space.high[0]
    np.testing.assert_array_equal(bigger.high, np.r_[base.observation_bounds()[1], base.observation_bounds(True)[1]])

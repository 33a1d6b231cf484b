"""The three swarm tasks: PettingZoo API, rewards, observations, symmetry and bad input."""

import importlib
import warnings

import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test, state_test

from envs import NODE_TYPES, TASKS, make_parallel_env
from tests.helpers import random_orthogonal_np

CONFIGS = [
    ("rendezvous", dict(n_agents=4)),
    ("rendezvous", dict(n_agents=1)),
    ("rendezvous", dict(n_agents=6, visual_range=0.5, spawn="half_plane", spawn_angle=1.0, v_max=(1.0, 0.5))),
    ("pursuit", dict(n_agents=3)),
    ("pursuit", dict(n_agents=5, prey_policy="random", visual_range=0.7, prey_visual_range=1.0)),
    ("pursuit", dict(n_agents=2, prey_policy="static", terminate_on_capture=False)),
    ("resource_collection", dict(n_agents=4)),
    ("resource_collection", dict(n_agents=3, n_pools=3, n_obstacles=0, visual_range=0.6, pool_visual_range=1.0)),
    ("rendezvous", dict(n_agents=7, max_neighbours=3, visual_range=0.8)),
    ("pursuit", dict(n_agents=6, max_neighbours=2)),
    ("resource_collection", dict(n_agents=5, max_neighbours=10)),
]


@pytest.mark.parametrize("task,kwargs", CONFIGS)
def test_parallel_api(task, kwargs, recwarn):
    parallel_api_test(make_parallel_env(task, **kwargs), num_cycles=250)
    _assert_only_the_options_warning(recwarn)


@pytest.mark.parametrize("task,kwargs", CONFIGS[::2])
def test_parallel_seed(task, kwargs):
    parallel_seed_test(lambda: make_parallel_env(task, **kwargs), num_cycles=100)


@pytest.mark.parametrize("task", TASKS)
def test_aec_api(task, recwarn):
    api_test(importlib.import_module(f"envs.{task}_v0").env(n_agents=3, max_cycles=30), num_cycles=40)
    _assert_only_the_options_warning(recwarn)


@pytest.mark.parametrize("task", TASKS)
def test_state_api(task, recwarn):
    module = importlib.import_module(f"envs.{task}_v0")
    state_test(module.env(n_agents=3, max_cycles=30), module.parallel_env(n_agents=3, max_cycles=30), num_cycles=40)
    assert not [str(w.message) for w in recwarn]  # e.g. no infinite or zero-width state bounds


def _assert_only_the_options_warning(recwarn) -> None:
    """PettingZoo's tests warned about nothing (no infinite or degenerate bounds) except our one
    warning about their ``options={"options": 1}`` probe."""
    messages = [str(w.message) for w in recwarn]
    assert len(messages) == 1 and "ignoring unknown keys ['options']" in messages[0], messages


def test_unknown_option_keys_warn_once_and_are_ignored():
    env = make_parallel_env("pursuit", n_agents=2)
    start = {"agent_positions": [[0.0, 0.0], [1.0, 0.0]], "prey_position": [0.5, 0.5]}
    with pytest.warns(UserWarning) as record:
        first, _ = env.reset(seed=0, options={**start, "teleport": 1, "colour": "red"})
    assert len(record) == 1
    message = str(record[0].message)
    assert "['teleport', 'colour']" in message and str(list(env.accepted_options)) in message
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the same env never warns again, whatever the keys
        again, _ = env.reset(seed=0, options={**start, "teleport": 2, "other": None})
    np.testing.assert_array_equal(np.stack(list(first.values())), np.stack(list(again.values())))
    with pytest.warns(UserWarning, match="'teleport'"):  # a new env warns again
        make_parallel_env("pursuit", n_agents=2).reset(options={"teleport": 1})
    with pytest.raises(ValueError, match="prey_position"):  # known keys still check their values
        env.reset(options={"teleport": 1, "prey_position": [np.nan, 0.0]})


# ---------------------------------------------------------------------- reference formulas
def _random_start(env, rng, spread=1.5):
    n = env.n_agents
    options = {
        "agent_positions": rng.uniform(-spread, spread, (n, 2)),
        "agent_velocities": rng.uniform(-1, 1, (n, 2)),
    }
    if "prey_position" in env.option_keys:
        options["prey_position"] = rng.uniform(-spread, spread, 2)
        options["prey_velocity"] = rng.uniform(-1, 1, 2)
    if "pool_positions" in env.option_keys:
        options["pool_positions"] = rng.uniform(-spread, spread, (env.n_pools, 2))
        options["obstacle_positions"] = rng.uniform(-spread, spread, (env.n_obstacles, 2))
    return options


def _reference_reward(env, action):
    x = env.agent_positions
    n = len(x)
    if env.metadata["name"] == "rendezvous_v0":
        pair = sum(np.linalg.norm(x[i] - x[j]) for i in range(n) for j in range(i + 1, n))
        return -pair - env.action_penalty * sum(np.linalg.norm(a) for a in action)
    if env.metadata["name"] == "pursuit_v0":
        return -min(np.linalg.norm(xi - env.prey_position) for xi in x)
    pools, obstacles = env.pool_positions, env.obstacle_positions
    nearest = sum(min(np.linalg.norm(xi - p) for p in pools) for xi in x)
    collisions = sum(np.linalg.norm(x[i] - x[j]) < env.collision_radius for i in range(n) for j in range(i + 1, n))
    collisions += sum(np.linalg.norm(xi - o) < env.collision_radius for xi in x for o in obstacles)
    counts = np.array([sum(np.linalg.norm(xi - p) <= env.pool_radius for xi in x) for p in pools], dtype=float)
    balance = np.abs(counts - counts.mean()).sum()
    return -nearest - env.collision_penalty * collisions - env.balance_penalty * balance


@pytest.mark.parametrize("task", TASKS)
def test_reward_formula_on_random_configurations(task, rng):
    rc = dict(n_pools=3, n_obstacles=3, pool_radius=0.6, collision_radius=0.5)
    kwargs = {"resource_collection": rc}.get(task, {})
    env = make_parallel_env(task, n_agents=5, **kwargs)
    seen = set()
    for trial in range(30):
        env.reset(seed=trial, options=_random_start(env, rng, spread=1.0 if task != "rendezvous" else 2.0))
        action = rng.uniform(-1.5, 1.5, (5, 2))  # partly outside the box: the clipped action counts
        _, rewards, *_ = env.step(dict(zip(env.agents, action)))
        expected = _reference_reward(env, np.clip(action, -env.v_max, env.v_max))
        assert all(np.isclose(r, expected, rtol=1e-10, atol=1e-10) for r in rewards.values())
        if task == "resource_collection":
            _, collisions, counts = env.reward_terms()
            seen.add((collisions > 0, counts.std() > 0))
    if task == "resource_collection":  # the random configurations exercised every term
        assert (True, True) in seen


def test_dynamics_clip_and_heading(rng):
    env = make_parallel_env("rendezvous", n_agents=3, dt=0.2, v_max=(1.0, 0.5))
    env.reset(seed=0, options={"agent_velocities": [[0.0, 1.0], [1.0, 0.0], [0.0, -1.0]]})
    x0, h0 = env.agent_positions.copy(), env.agent_headings.copy()
    action = np.array([[3.0, -3.0], [0.0, 0.0], [0.2, 0.1]])
    env.step(dict(zip(env.agents, action)))
    applied = np.array([[1.0, -0.5], [0.0, 0.0], [0.2, 0.1]])
    np.testing.assert_allclose(env.agent_positions, x0 + 0.2 * applied)
    np.testing.assert_allclose(env.agent_velocities, applied)
    np.testing.assert_allclose(env.agent_headings[0], applied[0] / np.linalg.norm(applied[0]))
    np.testing.assert_allclose(env.agent_headings[1], h0[1])  # stopped: keeps the last heading


def test_prey_flees_from_near_pursuers(rng):
    env = make_parallel_env("pursuit", n_agents=3, prey_sense_range=1.0, prey_speed=0.5, dt=0.1)
    for trial in range(10):
        env.reset(
            seed=trial, options={"agent_positions": rng.uniform(-1, 1, (3, 2)), "prey_position": rng.uniform(-1, 1, 2)}
        )
        prey0 = env.prey_position.copy()
        env.step(dict.fromkeys(env.agents, np.zeros(2)))
        away = prey0 - env.agent_positions
        d2 = (away**2).sum(1)
        push = (away[d2 < 1.0] / d2[d2 < 1.0, None]).sum(0)
        expected = 0.5 * push / np.linalg.norm(push) if np.linalg.norm(push) > 0 else np.zeros(2)
        np.testing.assert_allclose(env.prey_velocity, expected, atol=1e-12)
        np.testing.assert_allclose(env.prey_position, prey0 + 0.1 * expected, atol=1e-12)


def test_capture_terminates_and_ends_episode():
    env = make_parallel_env("pursuit", n_agents=2, capture_radius=0.2, prey_policy="static")
    env.reset(seed=0, options={"agent_positions": [[0.0, 0.0], [3.0, 3.0]], "prey_position": [0.25, 0.0]})
    _, rewards, terms, truncs, _ = env.step({"agent_0": np.array([1.0, 0.0]), "agent_1": np.zeros(2)})
    assert all(terms.values()) and not any(truncs.values())
    assert rewards["agent_0"] == pytest.approx(-0.15)
    assert env.agents == []


def test_truncation_at_max_cycles():
    env = make_parallel_env("rendezvous", n_agents=2)
    env.reset(seed=0)
    for t in range(1, 201):
        _, _, terms, truncs, _ = env.step(dict.fromkeys(env.agents, np.zeros(2)))
        assert not any(terms.values())
        assert all(truncs.values()) == (t == 200)
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({"agent_0": np.zeros(2), "agent_1": np.zeros(2)})


# ---------------------------------------------------------------------- observations
def _reference_slots(env, i, global_view=False):
    """Agent ``i``'s slots recomputed one by one from the exposed state."""
    layout = env.global_layout if global_view else env.observation_layout
    f = layout.offsets()
    others = [j for j in range(env.n_agents) if j != i]
    if env.max_neighbours is not None and not global_view:  # the nearest k within range, nearest first
        d = np.linalg.norm(env.agent_positions - env.agent_positions[i], axis=1)
        others = sorted((j for j in others if d[j] <= env.visual_range), key=lambda j: d[j])[: env.max_neighbours]
    nodes = [("agent", env.agent_positions[j], env.agent_velocities[j]) for j in others]
    nodes += [("empty", None, None)] * (layout.slot_types.count("agent") - len(nodes))
    nodes += list(zip(env.entity_types, env.entity_positions, env.entity_velocities))
    ranges = {
        "agent": env.visual_range,
        "obstacle": env.visual_range,
        "prey": getattr(env, "prey_visual_range", None),
        "pool": getattr(env, "pool_visual_range", None),
    }
    h = env.agent_headings[i]
    x = env.agent_positions[i]
    pool_d = [np.linalg.norm(p - x) for t, p, _ in nodes if t == "pool"]
    slots = np.zeros((layout.n_slots, layout.slot_dim))
    for k, (node_type, p, v) in enumerate(nodes):
        if node_type == "empty":
            continue
        rel = p - x
        d = np.linalg.norm(rel)
        if not global_view and d > ranges[node_type]:
            continue
        theta = np.arctan2(rel[1], rel[0]) - np.arctan2(h[1], h[0])
        slots[k, f["present"]] = 1
        slots[k, f["type"].start + NODE_TYPES.index(node_type)] = 1
        slots[k, f["rel_pos"]], slots[k, f["vel"]] = rel, v
        slots[k, f["dist"]], slots[k, f["cos"]], slots[k, f["sin"]] = d, np.cos(theta), np.sin(theta)
        if node_type == "pool":
            slots[k, f["extra"]] = float(np.isclose(d, min(pool_d)))
    return slots


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("global_view", [False, True])
@pytest.mark.parametrize("max_neighbours", [None, 2])
def test_observation_matches_reference(task, global_view, max_neighbours, rng):
    extra = {"pool_visual_range": 1.5} if task == "resource_collection" else {}
    env = make_parallel_env(task, n_agents=5, visual_range=1.2, max_neighbours=max_neighbours, **extra)
    env.reset(seed=1, options=_random_start(env, rng))
    env.step(dict(zip(env.agents, rng.uniform(-1, 1, (5, 2)))))
    if global_view:
        rows = env.global_observations()
    else:
        rows = np.stack(list(env.step(dict(zip(env.agents, rng.uniform(-1, 1, (5, 2)))))[0].values()))
    n_present = 0
    layout = env.global_layout if global_view else env.observation_layout
    for i in range(5):
        ego, slots = layout.split(rows[i])
        np.testing.assert_allclose(ego, np.r_[env.agent_positions[i], env.agent_velocities[i]], atol=1e-6)
        expected = _reference_slots(env, i, global_view)
        np.testing.assert_allclose(slots, expected, atol=1e-5)
        n_present += expected[:, 0].sum()
    total = 5 * layout.n_slots
    assert (n_present == total) if global_view else (0 < n_present < total)


def test_agent_outside_visual_range_does_not_change_observation(rng):
    env = make_parallel_env("rendezvous", n_agents=4, visual_range=1.0)
    start = {
        "agent_positions": np.array([[0.0, 0.0], [0.5, 0.0], [5.0, 5.0], [0.0, -0.4]]),
        "agent_headings": np.array([[1.0, 0.0]] * 4),
    }
    obs, _ = env.reset(seed=0, options=start)
    moved = dict(start, agent_positions=start["agent_positions"] + np.array([[0, 0], [0, 0], [-1.5, 2.0], [0, 0]]))
    obs_moved, _ = env.reset(seed=0, options=moved)
    np.testing.assert_array_equal(obs["agent_0"][2:], obs_moved["agent_0"][2:])
    assert not np.array_equal(obs["agent_2"], obs_moved["agent_2"])


# ---------------------------------------------------------------------- symmetry
@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("reflect", [False, True])
@pytest.mark.parametrize("max_neighbours", [None, 2])
def test_rotating_a_configuration_rotates_the_next_step(task, reflect, max_neighbours, rng):
    kwargs = {"resource_collection": dict(pool_radius=0.5, collision_radius=0.4)}.get(task, {})
    env = make_parallel_env(task, n_agents=5, v_max=(1.0, 0.8), max_neighbours=max_neighbours, **kwargs)
    entity_keys = [k for k in env.option_keys]
    f = env.observation_layout.offsets()
    for trial in range(5):
        q, t = random_orthogonal_np(rng, reflect), rng.normal(size=2)
        start = _random_start(env, rng)
        start["agent_headings"] = rng.normal(size=(5, 2))
        # actions inside the disc of radius min(v_max), where clipping is O(2)-symmetric
        action = rng.normal(size=(5, 2))
        action *= 0.79 * rng.random((5, 1)) / np.linalg.norm(action, axis=1, keepdims=True)
        moved = {k: (np.asarray(v) @ q.T + (t if "position" in k else 0.0)) for k, v in start.items()}
        results = []
        for options, act in ((start, action), (moved, action @ q.T)):
            keys = ["agent_positions", "agent_velocities", "agent_headings", *entity_keys]
            env.reset(seed=trial, options={k: options[k] for k in keys})
            obs, rewards, *_ = env.step(dict(zip(env.agents, act)))
            results.append(
                (
                    env.agent_positions.copy(),
                    env.entity_positions.copy(),
                    rewards["agent_0"],
                    np.stack(list(obs.values())),
                )
            )
        (x0, e0, r0, o0), (x1, e1, r1, o1) = results
        np.testing.assert_allclose(x1, x0 @ q.T + t, atol=1e-9)
        np.testing.assert_allclose(e1, e0 @ q.T + t, atol=1e-9)
        assert r1 == pytest.approx(r0, rel=1e-9, abs=1e-9)
        _, s0 = env.observation_layout.split(o0)
        _, s1 = env.observation_layout.split(o1)
        for name, sign in (("present", 1), ("dist", 1), ("cos", 1), ("sin", -1 if reflect else 1), ("extra", 1)):
            np.testing.assert_allclose(s1[..., f[name]], sign * s0[..., f[name]], atol=1e-5)
        np.testing.assert_allclose(s1[..., f["rel_pos"]], s0[..., f["rel_pos"]] @ q.T, atol=1e-5)


@pytest.mark.parametrize("task", TASKS)
def test_nearest_neighbour_rows_permute_with_the_agents(task, rng):
    """With ``max_neighbours`` the slots are ordered by distance, not by agent index: relabelling
    the agents permutes the observation rows and changes nothing else, bit for bit."""
    env = make_parallel_env(task, n_agents=9, visual_range=0.9, max_neighbours=3)
    counts = []
    for trial in range(10):
        start = _random_start(env, rng, spread=1.0)
        start["agent_headings"] = rng.normal(size=(9, 2))
        perm = rng.permutation(9)
        relabelled = {k: (np.asarray(v)[perm] if k.startswith("agent") else v) for k, v in start.items()}
        rows = [np.stack(list(env.reset(seed=trial, options=options)[0].values())) for options in (start, relabelled)]
        np.testing.assert_array_equal(rows[1], rows[0][perm])
        counts.append(rows[0][:, 4 :: env.observation_layout.slot_dim][:, :3].sum(1))  # present agent slots per row
    assert np.min(counts) < 3 <= np.max(counts)  # both full and partly empty rows were tested


# ---------------------------------------------------------------------- rendering
@pytest.mark.parametrize("task", TASKS)
def test_rgb_array_frame_shows_the_bodies(task):
    env = make_parallel_env(task, n_agents=3, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (400, 400, 3) and frame.dtype == np.uint8
    agent_pixels = np.all(frame == (40, 90, 200), axis=-1).sum()
    assert agent_pixels > 3 * 40  # three discs of radius 5
    if task == "pursuit":
        assert np.all(frame == (215, 40, 40), axis=-1).any()
    if task == "resource_collection":
        assert np.all(frame == (120, 200, 120), axis=-1).any()
    assert make_parallel_env(task, n_agents=3).render() is None


def test_human_render_runs_headless():
    env = make_parallel_env("rendezvous", n_agents=2, render_mode="human")
    env.reset(seed=0)
    env.step(dict.fromkeys(env.agents, np.ones(2)))
    assert env.render() is None
    env.close()


# ---------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "task,kwargs,name",
    [
        ("rendezvous", dict(n_agents=0), "n_agents"),
        ("rendezvous", dict(n_agents=2.5), "n_agents"),
        ("rendezvous", dict(dt=-0.1), "dt"),
        ("rendezvous", dict(dt=0), "dt"),
        ("rendezvous", dict(max_cycles=0), "max_cycles"),
        ("rendezvous", dict(v_max=(1.0, -1.0)), "v_max"),
        ("rendezvous", dict(v_max=(1.0, 1.0, 1.0)), "v_max"),
        ("rendezvous", dict(visual_range=0), "visual_range"),
        ("rendezvous", dict(spawn="ring"), "spawn"),
        ("rendezvous", dict(render_mode="ascii"), "render_mode"),
        ("rendezvous", dict(action_penalty=-1), "action_penalty"),
        ("pursuit", dict(prey_policy="teleport"), "prey_policy"),
        ("pursuit", dict(prey_speed=-1.0), "prey_speed"),
        ("pursuit", dict(capture_radius=0), "capture_radius"),
        ("resource_collection", dict(n_pools=0), "n_pools"),
        ("resource_collection", dict(n_obstacles=-1), "n_obstacles"),
        ("resource_collection", dict(pool_radius=-0.2), "pool_radius"),
        ("resource_collection", dict(balance_penalty=float("nan")), "balance_penalty"),
        # values that used to be converted silently
        ("rendezvous", dict(visual_range="1.0"), "visual_range"),
        ("rendezvous", dict(n_agents=True), "n_agents"),
        ("rendezvous", dict(dt=0.1 + 0j), "dt"),
        ("rendezvous", dict(spawn_angle=float("nan")), "spawn_angle"),
        ("rendezvous", dict(spawn_angle=np.inf), "spawn_angle"),
        ("pursuit", dict(terminate_on_capture="no"), "terminate_on_capture"),
        ("pursuit", dict(prey_speed=np.nan), "prey_speed"),
        # derived limits: the message starts with the arguments involved
        ("rendezvous", dict(max_cycles=10**6, dt=1.0), "spawn_radius, max_cycles, dt, v_max"),
        ("pursuit", dict(prey_speed=1e5, max_cycles=100), "prey_speed, spawn_radius"),
        ("rendezvous", dict(n_agents=1024, action_penalty=1e6, v_max=1e3, max_cycles=1), "n_agents, action_penalty"),
        ("resource_collection", dict(n_agents=1000, collision_penalty=1e4), "n_agents, n_pools"),
    ],
)
def test_bad_constructor_arguments_name_the_argument(task, kwargs, name):
    with pytest.raises(ValueError, match="^" + name):
        make_parallel_env(task, **kwargs)


def test_setting_max_cycles_checks_it_and_follows_in_the_spaces():
    env = make_parallel_env("pursuit", n_agents=2, max_cycles=10, dt=1.0)
    high = env.observation_space("agent_0").high.copy()
    env.max_cycles = 20
    assert env.max_cycles == 20 and env.start_bound == pytest.approx(1 + 20 * np.sqrt(2))
    assert env.observation_space("agent_0").high[0] > high[0]
    for bad in (0, 2.5, True, 10**7, "20"):
        with pytest.raises(ValueError, match="^max_cycles"):
            env.max_cycles = bad
        assert env.max_cycles == 20
    with pytest.raises(ValueError, match="^spawn_radius, max_cycles"):
        env.max_cycles = 10**6
    assert env.max_cycles == 20


@pytest.mark.parametrize(
    "options,name",
    [
        ({"agent_positions": np.zeros((2, 2))}, "agent_positions"),
        ({"agent_velocities": np.zeros(3)}, "agent_velocities"),
        ({"agent_positions": np.full((3, 2), np.nan)}, "agent_positions"),
        ({"agent_headings": np.zeros((3, 2))}, "agent_headings"),
        ({"agent_positions": np.zeros((3, 2)) + 1j}, "agent_positions"),
        ({"agent_positions": [[0, 0], [1, 1], [2]]}, "agent_positions"),
        ({"agent_positions": np.full((3, 2), 1e3)}, "agent_positions"),
    ],
)
def test_bad_reset_options(options, name):
    with pytest.raises(ValueError, match=rf"^options\['{name}'\]"):
        make_parallel_env("rendezvous", n_agents=3).reset(seed=0, options=options)


def test_start_velocities_are_clipped_like_commands():
    env = make_parallel_env("pursuit", n_agents=2, v_max=(1.0, 0.5), prey_speed=0.3)
    obs, _ = env.reset(seed=0, options={"agent_velocities": [[3.0, 3.0], [0.2, -0.1]], "prey_velocity": [-1.0, 0.1]})
    np.testing.assert_array_equal(env.agent_velocities, [[1.0, 0.5], [0.2, -0.1]])
    np.testing.assert_allclose(env.agent_headings[0], [1.0, 0.5] / np.hypot(1.0, 0.5))  # along the clipped velocity
    np.testing.assert_array_equal(env.prey_velocity, [-0.3, 0.1])
    assert all(env.observation_space(a).contains(o) for a, o in obs.items())


@pytest.mark.parametrize("task", TASKS)
def test_start_positions_may_lie_anywhere_within_the_start_bound(task, rng):
    env = make_parallel_env(task, n_agents=3, max_cycles=50)
    bound = env.start_bound
    assert bound == pytest.approx(env.spawn_radius + 50 * env.dt * np.linalg.norm(env.v_max))
    keys = [k for k in env.accepted_options if k.endswith(("position", "positions"))]
    shapes = {"agent_positions": (3, 2), "prey_position": (2,), "pool_positions": (2, 2), "obstacle_positions": (2, 2)}
    for key in keys:
        # robots far outside the spawn disc, on the bound itself, are a legal start ...
        far = rng.normal(size=shapes[key])
        far = bound * (1 - 1e-12) * far / np.linalg.norm(far, axis=-1, keepdims=True)
        obs, _ = env.reset(seed=0, options={key: far})
        assert all(env.observation_space(a).contains(o) for a, o in obs.items())
        before = (env.agent_positions.copy(), env.entity_positions.copy())
        # ... just beyond it is not, and the failed reset leaves the state as it was
        with pytest.raises(ValueError, match=rf"^options\['{key}'\].*start bound"):
            env.reset(seed=1, options={key: far * (1 + 1e-6)})
        np.testing.assert_array_equal(env.agent_positions, before[0])
        np.testing.assert_array_equal(env.entity_positions, before[1])


AGENT_KEYS = ("agent_positions", "agent_velocities", "agent_headings")


@pytest.mark.parametrize(
    "task,kwargs,task_keys,required",
    [
        ("rendezvous", {}, (), ()),
        ("pursuit", {}, ("prey_position", "prey_velocity"), ("prey_position",)),
        ("resource_collection", {}, ("pool_positions", "obstacle_positions"), ("pool_positions", "obstacle_positions")),
        ("resource_collection", {"n_obstacles": 0}, ("pool_positions", "obstacle_positions"), ("pool_positions",)),
    ],
)
def test_accepted_options_and_required_state(task, kwargs, task_keys, required, rng):
    env = make_parallel_env(task, n_agents=3, visual_range=10.0, **kwargs)
    assert env.accepted_options == AGENT_KEYS + task_keys
    assert env.required_state == required
    with pytest.raises(AttributeError):
        env.accepted_options = ()
    with pytest.warns(UserWarning, match=r"unknown keys \['teleport'\]; accepted: ") as record:
        env.reset(seed=0, options={"teleport": 1})
    assert str(list(AGENT_KEYS + task_keys)) in str(record[0].message)
    env.reset(seed=0, options=_random_start(env, rng))  # every accepted key at once

    # agents plus the required entities fix the observations (velocities default to zero) ...
    state = {**_random_start(env, rng), "agent_headings": rng.normal(size=(3, 2))}
    state = {k: v for k, v in state.items() if k in ("agent_positions", "agent_headings", *required)}
    first, _ = env.reset(seed=0, options=state)
    again, _ = env.reset(seed=1, options=state)
    np.testing.assert_array_equal(np.stack(list(first.values())), np.stack(list(again.values())))
    # ... and without any one of them they are left to the random spawn
    for key in required:
        partial = {k: v for k, v in state.items() if k != key}
        first, _ = env.reset(seed=0, options=partial)
        again, _ = env.reset(seed=1, options=partial)
        assert not np.array_equal(np.stack(list(first.values())), np.stack(list(again.values()))), key


def test_bad_task_options():
    env = make_parallel_env("resource_collection", n_agents=2, n_pools=2, n_obstacles=1)
    with pytest.raises(ValueError, match="pool_positions"):
        env.reset(options={"pool_positions": np.zeros((3, 2))})
    with pytest.raises(ValueError, match="prey_position"):
        make_parallel_env("pursuit", n_agents=2).reset(options={"prey_position": [1.0, 2.0, 3.0]})


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_actions_are_rejected(bad):
    env = make_parallel_env("rendezvous", n_agents=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="agent_1"):
        env.step({"agent_0": np.zeros(2), "agent_1": np.array([0.0, bad])})


def test_malformed_actions_are_rejected():
    env = make_parallel_env("rendezvous", n_agents=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="missing an action for \\['agent_1'\\]"):
        env.step({"agent_0": np.zeros(2)})
    with pytest.raises(ValueError, match="shape"):
        env.step({"agent_0": np.zeros(3), "agent_1": np.zeros(3)})
    ok = {"agent_0": np.zeros(2), "agent_1": np.zeros(2)}
    with pytest.raises(ValueError, match=r"\['agent_7'\] not in env.agents"):
        env.step({**ok, "agent_7": np.zeros(2)})
    with pytest.raises(ValueError, match=r"^actions\['agent_1'\] must hold real numbers"):
        env.step({**ok, "agent_1": np.array([0.5 + 1j, 0.0])})
    with pytest.raises(ValueError, match=r"^actions\['agent_0'\] must hold real numbers"):
        env.step({**ok, "agent_0": ["left", "up"]})
    assert env.timestep == 0  # nothing moved


def test_start_distributions(rng):
    env = make_parallel_env("rendezvous", n_agents=200, spawn="half_plane", spawn_angle=np.pi / 2, spawn_radius=2.0)
    env.reset(seed=0)
    assert (env.agent_positions[:, 1] >= 0).all() and (np.linalg.norm(env.agent_positions, axis=1) <= 2.0).all()
    env = make_parallel_env("rendezvous", n_agents=200)
    env.reset(seed=0)
    assert (env.agent_positions[:, 1] < 0).any() and (env.agent_positions[:, 1] > 0).any()

"""Each task's episode metrics on hand-built episodes, and evaluate() built on them."""

from collections.abc import Callable

import numpy as np
import pytest

from envs import make_parallel_env
from envs.layout import EGO_DIM
from envs.scoring import yardstick
from sb3_hepn.common.evaluation import _stack, evaluate

DT = 0.1
Policy = Callable[[int, np.ndarray], np.ndarray]

#: the keys every evaluation summary holds, besides the task's own metrics
EVALUATION_KEYS = ("task", "episodes", "deterministic", "team_return_mean", "team_return_std", "episode_length_mean")


def _play(env, act: Policy, seed: int = 0, options: dict | None = None):
    """Play one episode with ``act(step, observation_rows) -> (N, 2)`` actions.

    :return: the stacked ``step_metrics`` trace, ``episode_metrics``, the team return and the length
    """
    obs, _ = env.reset(seed=seed, options=options)
    records, total, done = [], 0.0, False
    while not done:
        agents = list(obs)
        obs, rewards, terms, truncs, _ = env.step(dict(zip(agents, act(len(records), env.observation_rows))))
        total += rewards[agents[0]]
        records.append(env.step_metrics())
        done = all(terms.values()) or all(truncs.values())
    trace = _stack(records)
    return trace, env.episode_metrics(trace), total, len(records)


def _constant(actions) -> Policy:
    return lambda t, rows: np.asarray(actions, dtype=float)


def _trajectory(start: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """``(T, N, 2)`` positions after each step of in-box ``(T, N, 2)`` velocity commands."""
    return start + DT * np.cumsum(actions, axis=0)


def _pairwise(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``(..., N, M)`` distances between the points of ``x (..., N, 2)`` and ``y (..., M, 2)``."""
    return np.linalg.norm(x[..., :, None, :] - y[..., None, :, :], axis=-1)


# ---------------------------------------------------------------------- pursuit
def _static_pursuit(**kwargs):
    return make_parallel_env("pursuit", n_agents=2, prey_policy="static", dt=DT, capture_radius=0.1, **kwargs)


def test_pursuit_capture_at_a_known_step():
    # agent 0 runs through the prey at (1.05, 0); agent 1 waits 0.3 away from it
    start = {"agent_positions": [[0.0, 0.0], [1.05, 0.3]], "prey_position": [1.05, 0.0]}
    act = _constant([[1.0, 0.0], [0.0, 0.0]])
    env = _static_pursuit(max_cycles=15, terminate_on_capture=False)
    trace, metrics, _, steps = _play(env, act, options=start)
    t = np.arange(1, 16)
    np.testing.assert_allclose(trace["prey_distance"], np.minimum(np.abs(1.05 - 0.1 * t), 0.3), atol=1e-12)
    assert steps == 15
    assert metrics["min_prey_distance"] == pytest.approx(0.05, abs=1e-12)  # steps 10 and 11
    assert metrics["final_prey_distance"] == pytest.approx(0.3, abs=1e-12)  # agent 1 is the nearest at the end
    assert metrics["captured"] == 1.0

    trace, metrics, _, steps = _play(_static_pursuit(max_cycles=15), act, options=start)
    assert steps == 10  # the capture ends the episode
    assert metrics["final_prey_distance"] == pytest.approx(0.05, abs=1e-12)
    assert metrics["min_prey_distance"] == pytest.approx(0.05, abs=1e-12)
    assert metrics["captured"] == 1.0


def test_pursuit_without_capture_reports_zero():
    # agent 0 comes within 1.0 of the prey at step 10, then backs off to 1.5
    start = {"agent_positions": [[0.0, 0.0], [0.0, 5.0]], "prey_position": [2.0, 0.0]}
    env = _static_pursuit(max_cycles=15, spawn_radius=5.0)  # a start bound that holds (0, 5)
    _, metrics, _, steps = _play(
        env, lambda t, rows: np.array([[1.0 if t < 10 else -1.0, 0.0], [0.0, 0.0]]), options=start
    )
    assert steps == 15
    assert metrics["min_prey_distance"] == pytest.approx(1.0, abs=1e-12)
    assert metrics["final_prey_distance"] == pytest.approx(1.5, abs=1e-12)
    assert metrics["captured"] == 0.0

    # a pursuer exactly at the capture radius has not captured (the test is strict)
    env = make_parallel_env("pursuit", n_agents=2, prey_policy="static", capture_radius=0.25, max_cycles=3)
    _, metrics, _, steps = _play(
        env,
        _constant(np.zeros((2, 2))),
        options={"agent_positions": [[0.25, 0.0], [0.0, 1.0]], "prey_position": [0.0, 0.0]},
    )
    assert (steps, metrics["min_prey_distance"], metrics["captured"]) == (3, 0.25, 0.0)


def test_pursuit_metrics_on_random_episodes():
    rng = np.random.default_rng(3)
    captures = 0
    for trial in range(12):
        n, steps, radius = int(rng.integers(1, 5)), int(rng.integers(1, 12)), rng.uniform(0.05, 0.6)
        start, prey = rng.uniform(-1, 1, (n, 2)), rng.uniform(-1, 1, 2)
        actions = rng.uniform(-1, 1, (steps, n, 2))
        env = make_parallel_env(
            "pursuit",
            n_agents=n,
            prey_policy="static",
            terminate_on_capture=False,
            dt=DT,
            capture_radius=radius,
            max_cycles=steps,
            spawn_radius=1.5,
        )
        trace, metrics, total, length = _play(
            env,
            lambda t, rows, actions=actions: actions[t],
            seed=trial,
            options={"agent_positions": start, "prey_position": prey},
        )
        expected = np.linalg.norm(_trajectory(start, actions) - prey, axis=-1).min(axis=-1)
        assert length == steps
        np.testing.assert_allclose(trace["prey_distance"], expected, atol=1e-12)
        assert metrics["final_prey_distance"] == pytest.approx(expected[-1], abs=1e-12)
        assert metrics["min_prey_distance"] == pytest.approx(expected.min(), abs=1e-12)
        assert metrics["captured"] == float(expected.min() < radius)
        assert total == pytest.approx(-expected.sum(), abs=1e-9)
        captures += metrics["captured"]
    assert 0 < captures < 12  # both outcomes occur


# ---------------------------------------------------------------------- resource collection
def test_resource_collection_known_collisions_balance_and_pool_distance():
    # agents 0 and 1 cross (too close at step 2); agent 2 walks through the obstacle (steps 2 and 3);
    # agent 0 reaches pool 0 at step 4
    start = np.array([[0.0, 0.0], [0.35, 0.0], [5.0, 0.0]])
    velocity = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]])
    pools = np.array([[0.55, 0.0], [-3.0, 0.0]])
    env = make_parallel_env(
        "resource_collection",
        n_agents=3,
        n_pools=2,
        n_obstacles=1,
        pool_radius=0.2,
        collision_radius=0.1,
        dt=DT,
        max_cycles=5,
        spawn_radius=5.1,
    )
    trace, metrics, _, steps = _play(
        env,
        _constant(velocity),
        options={"agent_positions": start, "pool_positions": pools, "obstacle_positions": [[5.0, 0.25]]},
    )
    assert steps == 5
    np.testing.assert_array_equal(trace["collisions"], [0, 2, 1, 0, 0])
    assert metrics["collisions"] == 3.0
    np.testing.assert_array_equal(trace["balance"], [0, 0, 0, 1, 1])  # counts (0, 0), then (1, 0)
    assert metrics["final_balance"] == 1.0
    # at the end: agent 0 at (0.5, 0), agent 1 at (-0.15, 0), agent 2 at (5, 0.5)
    assert metrics["final_mean_pool_distance"] == pytest.approx((0.05 + 0.7 + np.hypot(4.45, 0.5)) / 3, abs=1e-12)


def test_resource_collection_metrics_on_random_episodes():
    rng = np.random.default_rng(4)
    total_collisions = 0.0
    for trial in range(10):
        n, n_pools, n_obstacles = int(rng.integers(2, 6)), int(rng.integers(1, 4)), int(rng.integers(0, 3))
        steps, collision_radius, pool_radius = int(rng.integers(1, 10)), rng.uniform(0.1, 0.4), rng.uniform(0.1, 0.5)
        start = rng.uniform(-0.6, 0.6, (n, 2))
        pools, obstacles = rng.uniform(-0.6, 0.6, (n_pools, 2)), rng.uniform(-0.6, 0.6, (n_obstacles, 2))
        actions = rng.uniform(-1, 1, (steps, n, 2))
        env = make_parallel_env(
            "resource_collection",
            n_agents=n,
            n_pools=n_pools,
            n_obstacles=n_obstacles,
            pool_radius=pool_radius,
            collision_radius=collision_radius,
            dt=DT,
            max_cycles=steps,
        )
        trace, metrics, _, _ = _play(
            env,
            lambda t, rows, actions=actions: actions[t],
            seed=trial,
            options={"agent_positions": start, "pool_positions": pools, "obstacle_positions": obstacles},
        )

        x = _trajectory(start, actions)  # (T, N, 2)
        i, j = np.triu_indices(n, k=1)
        pair_hits = (np.linalg.norm(x[:, i] - x[:, j], axis=-1) < collision_radius).sum(axis=1)
        obstacle_hits = (_pairwise(x, obstacles) < collision_radius).sum(axis=(1, 2))
        to_pools = _pairwise(x, pools)  # (T, N, R)
        counts = (to_pools <= pool_radius).sum(axis=1)
        balance = np.abs(counts - counts.mean(axis=1, keepdims=True)).sum(axis=1)
        np.testing.assert_array_equal(trace["collisions"], pair_hits + obstacle_hits)
        np.testing.assert_allclose(trace["balance"], balance, atol=1e-12)
        np.testing.assert_allclose(trace["pool_distance"], to_pools.min(axis=2).mean(axis=1), atol=1e-12)
        assert metrics["collisions"] == float((pair_hits + obstacle_hits).sum())
        assert metrics["final_balance"] == pytest.approx(balance[-1], abs=1e-12)
        assert metrics["final_mean_pool_distance"] == pytest.approx(to_pools[-1].min(axis=1).mean(), abs=1e-12)
        total_collisions += metrics["collisions"]
    assert total_collisions > 0


# ---------------------------------------------------------------------- rendezvous
def test_rendezvous_final_distance_of_a_3_4_5_triangle():
    env = make_parallel_env("rendezvous", n_agents=3, dt=DT, max_cycles=1, spawn_radius=4.0)
    # one step moves the agents onto (0, 0), (3, 0), (0, 4): sides 3, 4 and 5
    start = {"agent_positions": [[-0.1, 0.0], [3.0, 0.1], [0.0, 4.0]]}
    trace, metrics, _, _ = _play(env, _constant([[1.0, 0.0], [0.0, -1.0], [0.0, 0.0]]), options=start)
    assert trace == {}
    assert metrics == {"final_mean_pairwise_distance": pytest.approx(4.0, abs=1e-12)}

    _, metrics, _, _ = _play(make_parallel_env("rendezvous", n_agents=1, max_cycles=2), _constant([[0.3, 0.2]]))
    assert metrics == {"final_mean_pairwise_distance": 0.0}


def test_rendezvous_final_distance_on_random_episodes():
    rng = np.random.default_rng(5)
    for trial in range(10):
        n, steps = int(rng.integers(2, 7)), int(rng.integers(1, 8))
        start, actions = rng.uniform(-2, 2, (n, 2)), rng.uniform(-1, 1, (steps, n, 2))
        env = make_parallel_env("rendezvous", n_agents=n, dt=DT, max_cycles=steps, spawn_radius=3.0)
        _, metrics, _, _ = _play(
            env, lambda t, rows, actions=actions: actions[t], seed=trial, options={"agent_positions": start}
        )
        final = _trajectory(start, actions)[-1]
        i, j = np.triu_indices(n, k=1)
        expected = np.linalg.norm(final[i] - final[j], axis=-1).mean()
        assert metrics["final_mean_pairwise_distance"] == pytest.approx(expected, abs=1e-12)


# ---------------------------------------------------------------------- evaluate()
class ScriptedModel:
    """A stand-in for an SB3 model: ``predict`` maps the observation rows to fixed actions."""

    def __init__(self, act: Callable[[np.ndarray], np.ndarray]) -> None:
        self.act = act

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> tuple[np.ndarray, None]:
        return self.act(obs).astype(np.float32), None


def _chase_prey(env) -> Callable[[np.ndarray], np.ndarray]:
    """Every agent at speed 1 towards the prey, read from the prey slot (the last) of its local row."""
    layout = env.observation_layout
    start = EGO_DIM + (layout.n_slots - 1) * layout.slot_dim
    rel = slice(start + layout.offsets()["rel_pos"].start, start + layout.offsets()["rel_pos"].stop)

    def act(rows: np.ndarray) -> np.ndarray:
        to_prey = rows[:, rel].astype(np.float64)
        return to_prey / np.linalg.norm(to_prey, axis=1, keepdims=True)

    return act


def test_evaluate_chasing_a_static_prey_matches_hand_computed_captures():
    kwargs = dict(n_agents=3, prey_policy="static", capture_radius=0.1, dt=DT, max_cycles=60)
    env = make_parallel_env("pursuit", **kwargs)
    summary = evaluate(ScriptedModel(_chase_prey(env)), "pursuit", kwargs, episodes=4, seed=50, normalise=False)

    # all agents close in at 0.1 per step: the nearest one captures at the first step t with d0 - 0.1 t < r
    finals, lengths, returns = [], [], []
    for k in range(4):
        env.reset(seed=50 + k)
        d0 = np.linalg.norm(env.agent_positions - env.prey_position, axis=1).min()
        t_capture = int(np.floor((d0 - 0.1) / 0.1)) + 1
        distances = d0 - 0.1 * np.arange(1, t_capture + 1)
        finals.append(distances[-1])
        lengths.append(t_capture)
        returns.append(-distances.sum())
    assert set(summary) == {
        *EVALUATION_KEYS,
        "capture_rate",
        "final_prey_distance_mean",
        "min_prey_distance_mean",
    }
    assert (summary["task"], summary["episodes"], summary["deterministic"]) == ("pursuit", 4, True)
    assert summary["capture_rate"] == 1.0
    assert summary["episode_length_mean"] == np.mean(lengths)
    assert summary["final_prey_distance_mean"] == pytest.approx(np.mean(finals), abs=1e-5)
    assert summary["min_prey_distance_mean"] == pytest.approx(np.mean(finals), abs=1e-5)
    assert summary["team_return_mean"] == pytest.approx(np.mean(returns), abs=1e-4)
    assert summary["team_return_std"] == pytest.approx(np.std(returns), abs=1e-4)


SUMMARY_NAMES = {
    "rendezvous": {"final_mean_pairwise_distance": "final_mean_pairwise_distance_mean"},
    "pursuit": {
        "final_prey_distance": "final_prey_distance_mean",
        "min_prey_distance": "min_prey_distance_mean",
        "captured": "capture_rate",
    },
    "resource_collection": {
        "final_balance": "final_balance_mean",
        "collisions": "collisions_mean",
        "final_mean_pool_distance": "final_mean_pool_distance_mean",
    },
}
EVAL_KWARGS = {
    "rendezvous": dict(n_agents=4, max_cycles=12),
    "pursuit": dict(n_agents=3, max_cycles=15, capture_radius=0.5),
    "resource_collection": dict(n_agents=4, max_cycles=10, collision_radius=0.5),
}


@pytest.mark.parametrize("task", list(SUMMARY_NAMES))
def test_evaluate_summarises_the_task_hooks(task):
    # each agent heads for the origin at half its distance per second, with a per-agent drift
    drift = np.linspace(-0.6, 0.6, 2 * EVAL_KWARGS[task]["n_agents"]).reshape(-1, 2)

    def act(rows: np.ndarray) -> np.ndarray:
        return -0.5 * rows[:, :2] + drift

    summary = evaluate(ScriptedModel(act), task, EVAL_KWARGS[task], episodes=5, seed=7)
    env = make_parallel_env(task, **EVAL_KWARGS[task])
    episodes = [_play(env, lambda t, rows: act(rows).astype(np.float32), seed=7 + k) for k in range(5)]
    metrics = [m for _, m, _, _ in episodes]
    returns = [r for _, _, r, _ in episodes]
    assert set(summary) == {
        *EVALUATION_KEYS,
        *SUMMARY_NAMES[task].values(),
        "reference_return_mean",
        "random_return_mean",
        "normalised_score",
    }
    reference, random = yardstick(task, EVAL_KWARGS[task], [7 + k for k in range(5)])
    assert (summary["reference_return_mean"], summary["random_return_mean"]) == (reference, random)
    assert summary["normalised_score"] == pytest.approx((np.mean(returns) - random) / (reference - random))
    for key, name in SUMMARY_NAMES[task].items():
        assert summary[name] == pytest.approx(np.mean([m[key] for m in metrics]), abs=1e-12), name
    assert summary["team_return_mean"] == pytest.approx(np.mean(returns), abs=1e-9)
    assert summary["team_return_std"] == pytest.approx(np.std(returns), abs=1e-9)
    assert summary["episode_length_mean"] == np.mean([steps for *_, steps in episodes])
    if task == "pursuit":  # some episodes capture and some do not: the rate is a real mean
        assert 0 < summary["capture_rate"] < 1
    if task == "resource_collection":
        assert summary["collisions_mean"] > 0

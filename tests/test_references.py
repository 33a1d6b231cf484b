"""The scripted policies (envs.scripted), the solver (envs.assignment) and scoring (envs.scoring): the
assignment is optimal, commands are sane, the registry is consistent, and the references beat random."""

from __future__ import annotations

import itertools
import subprocess
import sys

import numpy as np
import pytest

from envs import REGISTRY, TASKS, make_parallel_env
from envs.assignment import balanced_assignment, hungarian
from envs.scoring import normalised_score, run_episode, yardstick
from envs.scripted import (
    EXPERTS,
    REFERENCES,
    SCRIPTED,
    TEACHERS,
    AssignAndGo,
    Centroid,
    Chase,
    LocalAssignAndGo,
    LocalCentroid,
    NearestPool,
    ReactiveAssignAndGo,
    UniformRandom,
)


def test_hungarian_matches_brute_force(rng) -> None:
    for n in range(1, 7):
        for _ in range(25):
            cost = rng.random((n, n)) * rng.choice([1.0, 100.0])
            rows, cols = hungarian(cost)
            best = min(cost[np.arange(n), list(p)].sum() for p in itertools.permutations(range(n)))
            assert sorted(cols) == list(range(n)) and cost[rows, cols].sum() == pytest.approx(best)


def test_balanced_assignment_is_the_best_balanced_one(rng) -> None:
    for _ in range(40):
        n, p = int(rng.integers(1, 7)), int(rng.integers(1, 4))
        cost = rng.random((n, p))
        pool = balanced_assignment(cost)
        loads = np.bincount(pool, minlength=p)
        assert loads.max() - loads.min() <= 1
        balanced = [a for a in itertools.product(range(p), repeat=n) if np.ptp(np.bincount(a, minlength=p)) <= 1]
        assert cost[np.arange(n), pool].sum() == pytest.approx(min(cost[np.arange(n), list(a)].sum() for a in balanced))


def _state(env, rng, spread=2.0):
    env.reset(seed=int(rng.integers(1 << 30)))
    options = {"agent_positions": rng.uniform(-spread, spread, (env.n_agents, 2))}
    env.reset(seed=0, options={**options, **{k: getattr(env, k) for k in env.required_state}})


def test_commands_stay_in_the_box_and_point_at_their_targets(rng) -> None:
    for _ in range(20):
        env = make_parallel_env("rendezvous", n_agents=5, v_max=(1.0, 0.4))
        _state(env, rng)
        command = Centroid().act(env)
        assert np.all(np.abs(command) <= env.v_max + 1e-12)
        to_centroid = env.agent_positions.mean(0) - env.agent_positions
        cos = (command * to_centroid).sum(1) / np.linalg.norm(command, axis=1) / np.linalg.norm(to_centroid, axis=1)
        np.testing.assert_allclose(cos, 1.0, atol=1e-9)  # scaled into the box, not clipped per axis
        env = make_parallel_env("pursuit", n_agents=3)
        _state(env, rng)
        command = Chase().act(env)
        to_prey = env.prey_position - env.agent_positions
        assert np.all((command * to_prey).sum(1) > 0) and np.all(np.abs(command) <= env.v_max + 1e-12)


def test_local_centroid_uses_only_what_each_agent_sees(rng) -> None:
    env = make_parallel_env("rendezvous", n_agents=4, visual_range=1.0)
    positions = np.array([[0.0, 0.0], [0.5, 0.0], [5.0, 5.0], [5.3, 5.0]])
    env.reset(seed=0, options={"agent_positions": positions})
    before = LocalCentroid().act(env)
    moved = positions.copy()
    moved[3] = [5.0, 5.4]  # moves, but agents 0 and 1 cannot see it
    env.reset(seed=0, options={"agent_positions": moved})
    after = LocalCentroid().act(env)
    np.testing.assert_array_equal(before[:2], after[:2])
    assert not np.allclose(before[2], after[2])


def test_assign_and_go_spots_are_balanced_apart_and_inside_the_pools(rng) -> None:
    for n in (2, 4, 7, 16):
        env = make_parallel_env("resource_collection", n_agents=n, n_pools=2, n_obstacles=2)
        env.reset(seed=int(rng.integers(1000)))
        policy = AssignAndGo()
        policy.reset(env)
        nearest = np.linalg.norm(policy.spots[:, None] - env.pool_positions[None], axis=-1)
        assert np.all(nearest.min(1) <= env.pool_radius)
        counts = np.bincount(nearest.argmin(1), minlength=2)
        assert counts.max() - counts.min() <= 1
        gaps = np.linalg.norm(policy.spots[:, None] - policy.spots[None], axis=-1)[np.triu_indices(n, 1)]
        assert np.all(gaps >= env.collision_radius)


def test_local_assign_and_go_plans_from_what_each_agent_sees(rng) -> None:
    """Agents that see the whole team plan exactly the reference's spots; a group that sees no
    one else plans exactly what the reference plans for that group alone."""
    for _ in range(10):
        n = int(rng.integers(2, 9))
        env = make_parallel_env("resource_collection", n_agents=n, visual_range=10.0)
        env.reset(seed=int(rng.integers(10_000)))
        local, central = LocalAssignAndGo(), AssignAndGo()
        local.reset(env)
        central.reset(env)
        np.testing.assert_array_equal(local.spots, central.spots)
    for _ in range(10):  # two groups out of each other's sight plan alone, as if the other did not exist
        positions = np.concatenate([rng.uniform(-0.3, 0.3, (3, 2)), [2.0, 0.0] + rng.uniform(-0.2, 0.2, (2, 2))])
        env = make_parallel_env("resource_collection", n_agents=5, visual_range=1.0)
        env.reset(seed=int(rng.integers(10_000)), options={"agent_positions": positions})
        local = LocalAssignAndGo()
        local.reset(env)
        entities = {"pool_positions": env.pool_positions, "obstacle_positions": env.obstacle_positions}
        for group in (slice(0, 3), slice(3, 5)):
            alone = make_parallel_env("resource_collection", n_agents=len(positions[group]), visual_range=1.0)
            alone.reset(seed=0, options={"agent_positions": positions[group], **entities})
            central = AssignAndGo()
            central.reset(alone)
            np.testing.assert_array_equal(local.spots[group], central.spots)


def _resource_state(rng, n: int, **kwargs):
    """A Resource Collection env (visual range 1.0 unless given) with its agents at random positions."""
    env = make_parallel_env("resource_collection", n_agents=n, **{"visual_range": 1.0, **kwargs})
    env.reset(seed=int(rng.integers(10_000)))
    env.reset(
        seed=0,
        options={
            "agent_positions": rng.uniform(-1.5, 1.5, (n, 2)),
            "pool_positions": env.pool_positions,
            "obstacle_positions": env.obstacle_positions,
        },
    )
    return env


def _unseen(rng, centre: np.ndarray, radius: float) -> np.ndarray:
    """A random point farther than ``radius`` from ``centre``."""
    angle = rng.uniform(-np.pi, np.pi)
    return centre + rng.uniform(1.05, 2.0) * radius * np.array([np.cos(angle), np.sin(angle)])


def test_reactive_assign_and_go_acts_on_what_each_agent_sees(rng) -> None:
    """An agent's command is unchanged when agents and obstacles it does not see move elsewhere out
    of its sight, on random states (and changes when one it sees moves, so the check can fail)."""
    changed = 0
    for _ in range(60):
        n = int(rng.integers(3, 9))
        env = _resource_state(rng, n, n_obstacles=3)
        me = int(rng.integers(n))
        before = ReactiveAssignAndGo().act(env)[me]
        positions, obstacles = env.agent_positions.copy(), env.obstacle_positions.copy()
        away = np.linalg.norm(positions - positions[me], axis=1) > env.visual_range
        for j in np.flatnonzero(away):
            positions[j] = _unseen(rng, positions[me], env.visual_range)
        for o in np.flatnonzero(np.linalg.norm(obstacles - positions[me], axis=1) > env.visual_range):
            obstacles[o] = _unseen(rng, positions[me], env.visual_range)
        options = {"pool_positions": env.pool_positions, "obstacle_positions": obstacles}
        env.reset(seed=0, options={**options, "agent_positions": positions})
        np.testing.assert_array_equal(ReactiveAssignAndGo().act(env)[me], before)
        seen = np.flatnonzero(~away & (np.arange(n) != me))
        if len(seen):  # one it sees moves to a pool: its plan (so its command) may change
            positions[seen[0]] = env.pool_positions[0]
            env.reset(seed=0, options={**options, "agent_positions": positions})
            changed += not np.array_equal(ReactiveAssignAndGo().act(env)[me], before)
    assert changed > 10


def test_reactive_assign_and_go_plans_the_same_from_observations(rng) -> None:
    """From each agent's observation row alone (no state) the commands are the state-based ones, on
    random states with random team sizes, pools, obstacles and visual ranges (float32 rows: equal to
    1e-4, and a command that differs more would have to sit on a tie of the matching)."""
    differ = 0
    for _ in range(60):
        n = int(rng.integers(2, 9))
        env = _resource_state(
            rng,
            n,
            n_pools=int(rng.integers(1, 4)),
            n_obstacles=int(rng.integers(0, 4)),
            visual_range=float(rng.uniform(0.3, 3.0)),
        )
        rows = env.observation_rows.copy()
        from_rows = ReactiveAssignAndGo().act_on_observations(env, rows, env.observation_layout, n)
        from_state = ReactiveAssignAndGo().act(env)
        differ += int((np.abs(from_rows - from_state) > 1e-4).any())
        assert np.abs(from_rows - from_state).max() < 1e-4 or differ <= 1
    assert differ <= 1
    env = _resource_state(rng, 4, pool_visual_range=0.5)  # a pool out of sight: no plan
    with pytest.raises(ValueError, match="every pool"):
        ReactiveAssignAndGo().act_on_observations(env, env.observation_rows, env.observation_layout, 4)


def test_a_gain_approaches_the_place_smoothly_and_none_reaches_it_in_one_step(rng) -> None:
    """A lone agent heads for its pool's centre: with a ``gain`` the offset never grows or turns, and
    once the command fits the box it shrinks by exactly ``1 - gain * dt`` per step; without one, the
    agent lands on the place in the first step the box allows, from random starts and gains."""
    for _ in range(20):
        gain = float(rng.uniform(1.0, 8.0))
        for policy in (ReactiveAssignAndGo(gain=gain), ReactiveAssignAndGo()):
            env = make_parallel_env("resource_collection", n_agents=1, n_pools=1, n_obstacles=0)
            env.reset(
                seed=0,
                options={
                    "agent_positions": rng.uniform(-1.5, 1.5, (1, 2)),
                    "pool_positions": rng.uniform(-0.5, 0.5, (1, 2)),
                },
            )
            offsets = []
            for _ in range(40):
                offsets.append(env.pool_positions[0] - env.agent_positions[0])
                env.step({env.agents[0]: policy.act(env)[0]})
            offsets = np.array(offsets)
            norms = np.linalg.norm(offsets, axis=1)
            fits = (np.abs(offsets) * (gain if policy.gain else 1 / env.dt) <= env.v_max).all(axis=1)[:-1]
            assert fits.any() and (np.diff(norms) <= 1e-12).all()
            if policy.gain:
                assert ((offsets[1:] * offsets[:-1]).sum(1) >= 0).all()  # no overshoot
                np.testing.assert_allclose(offsets[1:][fits], (1 - gain * env.dt) * offsets[:-1][fits], atol=1e-9)
            else:
                first = int(np.argmax(fits))
                assert norms[first + 1] < 1e-9


def test_reactive_assign_and_go_fills_each_pool_to_its_places(rng) -> None:
    """With the whole team in sight, every agent's plan is the same matching: distinct places, at most
    ``ceil(N / pools)`` per pool, of minimum total distance among the places' assignments."""
    for _ in range(30):
        n, pools = int(rng.integers(2, 8)), int(rng.integers(1, 4))
        env = _resource_state(rng, n, n_pools=pools, visual_range=10.0)
        positions, expert = env.agent_positions, ReactiveAssignAndGo()
        spots = np.stack(
            [
                expert.place(
                    env, positions[i], np.delete(positions, i, 0), env.pool_positions, env.obstacle_positions, n
                )
                for i in range(n)
            ]
        )
        assert len(np.unique(spots.round(12), axis=0)) == n
        pool = np.linalg.norm(spots[:, None] - env.pool_positions[None], axis=-1).argmin(1)
        assert np.bincount(pool, minlength=pools).max() <= -(-n // pools)
        cost = np.linalg.norm(env.agent_positions - spots, axis=1).sum()
        for _ in range(20):  # no swap of two agents' places is cheaper
            i, j = rng.choice(n, 2, replace=False)
            swapped = spots.copy()
            swapped[[i, j]] = swapped[[j, i]]
            assert np.linalg.norm(env.agent_positions - swapped, axis=1).sum() >= cost - 1e-9


def test_reactive_assign_and_go_agrees_without_seeing_everyone_at_the_start() -> None:
    """At the default visual range 1.0 the plans made at the start disagree (``LocalAssignAndGo``
    is far below the reference), but replanning as the agents gather recovers the reference's return,
    with the one-step approach and with the smooth one (``gain`` 3, the ``smooth_assign_and_go`` expert)."""
    seeds = range(700, 710)
    for n in (4, 8):
        env = make_parallel_env("resource_collection", n_agents=n)
        reference, random = yardstick("resource_collection", dict(n_agents=n), list(seeds))
        scores = {
            cls: normalised_score(np.mean([run_episode(env, cls(), s) for s in seeds]), reference, random)
            for cls in (LocalAssignAndGo, ReactiveAssignAndGo)
        }
        smooth = normalised_score(
            np.mean([run_episode(env, ReactiveAssignAndGo(gain=3.0), s) for s in seeds]), reference, random
        )
        assert scores[LocalAssignAndGo] < 0.8 and scores[ReactiveAssignAndGo] > 0.95 and smooth > 0.95


def test_nearest_pool_ignores_the_others_and_pays_for_it_in_balance(rng) -> None:
    """Each agent takes its own nearest pool (so the loads may differ by more than one), and on
    the default task the balance term makes that far worse than the reference's agreement, while
    without the balance term the two are alike."""
    env = make_parallel_env("resource_collection", n_agents=7, n_pools=3)
    env.reset(seed=int(rng.integers(1000)))
    policy = NearestPool()
    policy.reset(env)
    distances = np.linalg.norm(env.agent_positions[:, None] - env.pool_positions[None], axis=-1)
    spot_pool = np.linalg.norm(policy.spots[:, None] - env.pool_positions[None], axis=-1).argmin(1)
    np.testing.assert_array_equal(spot_pool, distances.argmin(1))
    seeds = range(300, 310)
    returns = {}
    for beta in (1.0, 0.0):
        env = make_parallel_env("resource_collection", n_agents=4, balance_penalty=beta)
        returns[beta] = [np.mean([run_episode(env, cls(), s) for s in seeds]) for cls in (AssignAndGo, NearestPool)]
    assert returns[1.0][1] < 2 * returns[1.0][0]  # returns are negative: at least twice the cost
    assert returns[0.0][1] == pytest.approx(returns[0.0][0], rel=0.3)


@pytest.mark.parametrize("task", TASKS)
def test_references_beat_random_by_far(task) -> None:
    env = make_parallel_env(task, n_agents=4)
    seeds = list(range(500, 506))
    reference, random = yardstick(task, dict(n_agents=4), seeds)
    assert reference == pytest.approx(np.mean([run_episode(env, REFERENCES[task](), s) for s in seeds]))
    assert random == pytest.approx(np.mean([run_episode(env, UniformRandom(s), s) for s in seeds]))
    assert reference - random > 0.5 * abs(random)
    assert normalised_score(reference, reference, random) == 1.0 and normalised_score(random, reference, random) == 0


def test_every_registered_policy_plays_its_task_and_the_tables_are_registry_entries(rng) -> None:
    """Each entry builds its class with its arguments and commands every agent of its task inside the
    box; the references and teachers are entries of their own task, the experts those that plan from
    observation rows."""
    for name, entry in SCRIPTED.items():
        policy = entry()
        assert type(policy) is entry.policy and all(getattr(policy, k) == v for k, v in entry.arguments.items())
        env = make_parallel_env(entry.task, n_agents=4)
        env.reset(seed=int(rng.integers(10_000)))
        policy.reset(env)
        command = policy.act(env)
        assert command.shape == (4, 2) and np.all(np.abs(command) <= env.v_max + 1e-12), name
    registered = list(SCRIPTED.values())
    assert set(REFERENCES) == set(REGISTRY) and set(TEACHERS) <= set(TASKS)
    assert all(
        entry in registered and entry.task == task for table in (REFERENCES, TEACHERS) for task, entry in table.items()
    )
    assert set(EXPERTS) == {n for n, e in SCRIPTED.items() if hasattr(e.policy, "act_on_observations")} != set()


def test_envs_stay_numpy_only_and_the_old_path_gives_the_same_objects() -> None:
    """Importing the scripted policies, the solver, the scoring and their old path (envs.references)
    loads neither torch nor SB3, and the old path holds the new modules' very objects."""
    script = (
        "import sys, envs.assignment as a, envs.references as r, envs.scoring as s, envs.scripted as p\n"
        "assert not [m for m in sys.modules if m.split('.')[0] in ('torch', 'stable_baselines3', 'sb3_hepn')]\n"
        "assert all(getattr(r, n) is getattr(a, n, getattr(s, n, getattr(p, n, None))) for n in r.__all__)\n"
    )
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr

"""Fuzzing the envs' inputs with seeded generators: hundreds of constructor configs, reset options
and action dicts per task.

Every case ends either in a ``ValueError``/``TypeError`` whose message names the offending
argument, option key or agent, or in an env whose short episode has finite observations inside
the declared spaces and finite rewards within the documented reward bound. Whether a case is
valid is known before the env sees it: each generated value is drawn from a pool labelled valid
or invalid by the documented range of its argument, and the derived limits (position and reward
bounds) are recomputed here from their documented formulas.
"""

from __future__ import annotations

import inspect
import re
import warnings
from collections.abc import Callable

import numpy as np
import pytest

from envs import TASKS, make_parallel_env

# ---------------------------------------------------------------------- the documented ranges
LIMIT, TINY, REWARD_LIMIT = 1e6, 1e-6, 1e9
N_CASES = 300

# argument -> kind (the generators below know each kind's documented range)
# ("int", low, high, largest value drawn as valid): large agent counts cost O(N^2) memory, so the
# valid draws of n_agents stop at 32 and its upper end is tested once, below
ENGINE = {
    "n_agents": ("int", 1, 1024, 32),
    "max_cycles": ("int", 1, 10**6, 10**6),
    "dt": ("positive",),
    "v_max": ("speed",),
    "visual_range": ("range",),
    "max_neighbours": ("optional_int", 1, 1024, 40),
    "spawn": ("choice", ("disc", "half_plane")),
    "spawn_radius": ("positive",),
    "spawn_angle": ("signed",),
    "render_mode": ("render",),
}
SPECS = {
    "rendezvous": {**ENGINE, "action_penalty": ("non_negative",)},
    "pursuit": {
        **ENGINE,
        "prey_speed": ("prey_speed",),
        "prey_policy": ("choice", ("flee", "random", "static")),
        "prey_sense_range": ("range",),
        "capture_radius": ("positive",),
        "terminate_on_capture": ("bool",),
        "prey_visual_range": ("range",),
    },
    "resource_collection": {
        **ENGINE,
        "n_pools": ("int", 1, 1024, 1024),
        "n_obstacles": ("int", 0, 1024, 1024),
        "pool_radius": ("positive",),
        "collision_radius": ("positive",),
        "collision_penalty": ("non_negative",),
        "balance_penalty": ("non_negative",),
        "pool_visual_range": ("range",),
    },
}
POSITION_ARGS = {"spawn_radius", "max_cycles", "dt", "v_max"}


def _defaults(task: str) -> dict:
    env_class = type(make_parallel_env(task, n_agents=1))
    params = {
        **inspect.signature(env_class.__mro__[1].__init__).parameters,
        **inspect.signature(env_class.__init__).parameters,
    }
    return {name: p.default for name, p in params.items() if name in SPECS[task]}


DEFAULTS = {task: _defaults(task) for task in TASKS}

# ---------------------------------------------------------------------- labelled value pools
WRONG_TYPES = [
    "1.0",
    "",
    None,
    True,
    False,
    np.bool_(True),
    1 + 0j,
    np.complex128(2.0),
    [1.0],
    (1.0,),
    {"a": 1},
    b"1",
    object(),
]


def _positive(rng: np.random.Generator) -> object:
    pick = rng.integers(6)
    if pick == 0:
        return float(rng.uniform(0.05, 3.0))
    if pick == 1:
        return float(10 ** rng.uniform(-6, 6))  # log-uniform over the whole range
    if pick == 2:
        return [TINY, LIMIT, 1, 2][rng.integers(4)]  # the ends, and ints
    if pick == 3:
        return np.float32(rng.uniform(0.05, 3.0))
    if pick == 4:
        return np.int64(rng.integers(1, 5))
    return np.float64(rng.uniform(0.5, 2.0))


def _not_positive(rng: np.random.Generator) -> object:
    pick = rng.integers(4)
    if pick == 0:
        return [0, 0.0, -1e-300, -1.0, TINY / 2, LIMIT * 1.5, 1e300, 10**400, -np.inf][rng.integers(9)]
    if pick == 1:
        return [np.nan, np.float32(np.nan), np.float64(-2.0)][rng.integers(3)]
    return WRONG_TYPES[rng.integers(len(WRONG_TYPES))]


def _non_negative(rng: np.random.Generator) -> object:
    return [0, 0.0, 1e-300, LIMIT, float(rng.uniform(0, 5)), float(10 ** rng.uniform(-6, 6))][rng.integers(6)]


def _not_non_negative(rng: np.random.Generator) -> object:
    pick = rng.integers(3)
    if pick == 0:
        return [-1e-300, -1.0, LIMIT * 1.01, np.inf, -np.inf, np.nan, 10**400][rng.integers(7)]
    return WRONG_TYPES[rng.integers(len(WRONG_TYPES))]


def _int_pool(low: int, high: int, largest: int) -> tuple[Callable, Callable]:
    def valid(rng):
        pick = rng.integers(6)
        if pick < 2:
            return [low, largest][pick]
        value = int(rng.integers(low, min(low + 5, largest) + 1))
        return np.int64(value) if pick == 2 else (np.int32(value) if pick == 3 else value)

    def invalid(rng):
        return [
            low - 1,
            high + 1,
            float(low + 1),
            2.5,
            str(low),
            True,
            None,
            10**400,
            3 + 0j,
            np.float64(low + 1),
            np.bool_(False),
            [low],
        ][rng.integers(12)]

    return valid, invalid


def _speed(rng: np.random.Generator) -> object:
    pick = rng.integers(4)
    if pick == 0:
        return _positive(rng)
    pair = [_positive(rng), _positive(rng)]
    return tuple(pair) if pick == 1 else (pair if pick == 2 else np.array(pair, dtype=float))


def _not_speed(rng: np.random.Generator) -> object:
    pick = rng.integers(5)
    if pick == 0:
        return _not_positive(rng)
    if pick == 1:
        return (_positive(rng), _not_positive(rng))[:: 1 if rng.random() < 0.5 else -1]
    if pick == 2:
        return [(1.0, 1.0, 1.0), (1.0,), (), np.ones((2, 2)), np.ones(3)][rng.integers(5)]
    if pick == 3:
        return [(1 + 1j, 1.0), (True, True), ("1", "1"), "ab", np.array(["1", "2"])][rng.integers(5)]
    return [None, {"x": 1.0}, [[1.0, 1.0]]][rng.integers(3)]


def _range(rng: np.random.Generator) -> object:
    return np.inf if rng.random() < 0.3 else _positive(rng)


def _signed(rng: np.random.Generator) -> object:
    return [0, -LIMIT, LIMIT, float(rng.uniform(-10, 10)), float(rng.uniform(-LIMIT, LIMIT)), np.float32(1.5)][
        rng.integers(6)
    ]


def _not_signed(rng: np.random.Generator) -> object:
    pick = rng.integers(2)
    if pick == 0:
        return [np.nan, np.inf, -np.inf, LIMIT * 1.1, -1e300, 10**400][rng.integers(6)]
    return WRONG_TYPES[rng.integers(len(WRONG_TYPES))]


def _choice_pool(choices: tuple[str, ...], none_ok: bool) -> tuple[Callable, Callable]:
    def valid(rng):
        value = choices[rng.integers(len(choices))]
        return None if none_ok and rng.random() < 0.4 else (np.str_(value) if rng.random() < 0.2 else value)

    def invalid(rng):
        bad = [choices[0].upper(), "", " " + choices[0], 1, True, [choices[0]], b"x", np.array([choices[0]])]
        return (bad if none_ok else [*bad, None])[rng.integers(len(bad) + (0 if none_ok else 1))]

    return valid, invalid


def _bool(rng: np.random.Generator) -> object:
    return [True, False, np.bool_(True), np.bool_(False)][rng.integers(4)]


def _not_bool(rng: np.random.Generator) -> object:
    return [0, 1, 1.0, "no", "True", None, "", [True]][rng.integers(8)]


def _pools(kind: tuple) -> tuple[Callable, Callable]:
    """The (valid, invalid) generators of an argument kind."""
    name = kind[0]
    if name == "int":
        return _int_pool(*kind[1:])
    if name == "optional_int":  # None is its documented default
        valid, invalid = _int_pool(*kind[1:])

        def not_optional_int(rng):
            value = invalid(rng)
            return "None" if value is None else value

        return (lambda rng: None if rng.random() < 0.3 else valid(rng)), not_optional_int
    if name == "choice":
        return _choice_pool(kind[1], none_ok=False)
    if name == "render":  # "human" opens a figure every step: left to the rendering tests
        return _choice_pool(("rgb_array",), none_ok=True)
    if name == "prey_speed":  # None is its documented default

        def not_prey_speed(rng):
            value = _not_non_negative(rng)
            return "None" if value is None else value

        return (lambda rng: None if rng.random() < 0.3 else _non_negative(rng)), not_prey_speed
    return {
        "positive": (_positive, _not_positive),
        "non_negative": (_non_negative, _not_non_negative),
        "speed": (_speed, _not_speed),
        "range": (_range, _not_positive),
        "signed": (_signed, _not_signed),
        "bool": (_bool, _not_bool),
    }[name]


# ---------------------------------------------------------------------- the derived limits
def _bounds(task: str, kwargs: dict) -> dict[str, float]:
    """The documented derived quantities of a config whose arguments are each valid."""
    arg = {**DEFAULTS[task], **kwargs}
    v = np.broadcast_to(np.asarray(arg["v_max"], dtype=float), (2,))
    speed, t, dt, n = float(np.hypot(*v)), int(arg["max_cycles"]), float(arg["dt"]), int(arg["n_agents"])
    start = float(arg["spawn_radius"]) + t * dt * speed
    out = {"agent": start + t * dt * speed, "start": start}
    if task == "rendezvous":
        out["reward"] = n * (n - 1) * out["agent"] + float(arg["action_penalty"]) * n * speed
    elif task == "pursuit":
        prey_speed = 0.9 * v.min() if arg["prey_speed"] is None else float(arg["prey_speed"])
        out["prey"] = start + t * dt * prey_speed
        out["reward"] = out["agent"] + out["prey"]
    else:
        collisions = n * (n - 1) / 2 + n * int(arg["n_obstacles"])
        out["reward"] = (
            n * (out["agent"] + start)
            + float(arg["collision_penalty"]) * collisions
            + float(arg["balance_penalty"]) * int(arg["n_pools"]) * n
        )
    return out


def _exceeded(task: str, kwargs: dict) -> list[set[str]]:
    """The argument sets of the derived limits this config exceeds (empty: a valid config)."""
    bounds, out = _bounds(task, kwargs), []
    if bounds["agent"] > LIMIT:
        out.append(POSITION_ARGS)
    if task == "pursuit" and bounds["prey"] > LIMIT:
        out.append(POSITION_ARGS | {"prey_speed"})
    if bounds["reward"] > REWARD_LIMIT:
        out.append(
            POSITION_ARGS | {"n_agents", "action_penalty"}
            if task == "rendezvous"
            else POSITION_ARGS | {"n_agents", "n_pools", "n_obstacles", "collision_penalty", "balance_penalty"}
        )
    return out


def _named_arguments(message: str) -> set[str]:
    """The argument names a message starts with: ``"name must ..."`` or ``"a, b, c: ..."``."""
    match = re.match(r"^([a-z_]+(?:, [a-z_]+)*)(?::| must)", message)
    return set(match.group(1).split(", ")) if match else set()


# ---------------------------------------------------------------------- episodes
def _run_short_episode(env, rng: np.random.Generator, bound: float, steps: int = 3) -> None:
    """A few random steps: finite observations inside the declared spaces, finite bounded rewards."""
    space = env.observation_space(env.possible_agents[0])
    assert np.isfinite(space.low).all() and np.isfinite(space.high).all()
    if not env.agents:
        env.reset(seed=int(rng.integers(1000)))
    obs = dict(zip(env.agents, env.observation_rows))
    for _ in range(steps):
        for agent, row in obs.items():
            assert np.isfinite(row).all() and env.observation_space(agent).contains(row), agent
        assert env.state_space.contains(env.state())
        if not env.agents:
            return
        action = rng.uniform(-3, 3, (len(env.agents), 2)) * env.v_max  # partly outside the box
        obs, rewards, *_ = env.step(dict(zip(env.agents, action)))
        assert all(np.isfinite(r) and abs(r) <= bound * (1 + 1e-9) for r in rewards.values()), rewards


# ---------------------------------------------------------------------- constructor configs
def _config(task: str, rng: np.random.Generator) -> tuple[dict, set[str]]:
    """Random arguments (each present with probability 1/2, then invalid with probability 1/8)."""
    kwargs, bad = {}, set()
    for name, kind in SPECS[task].items():
        if rng.random() < 0.5:
            continue
        valid, invalid = _pools(kind)
        if rng.random() < 0.125:
            kwargs[name] = invalid(rng)
            bad.add(name)
        else:
            kwargs[name] = valid(rng)
    return kwargs, bad


@pytest.mark.parametrize("task", TASKS)
def test_constructor_configs(task):
    rng = np.random.default_rng(100 + TASKS.index(task))
    outcomes = {"bad argument": 0, "derived limit": 0, "valid": 0}
    for case in range(4 * N_CASES // 3):
        kwargs, bad = _config(task, rng)
        expected = [{name} for name in bad] or _exceeded(task, kwargs)
        try:
            env = make_parallel_env(task, **kwargs)
        except (ValueError, TypeError) as exc:
            assert expected, f"case {case}: a valid config was rejected: {kwargs!r}: {exc}"
            assert _named_arguments(str(exc)) in expected, f"case {case}: {kwargs!r} (bad: {expected}): {exc}"
            outcomes["bad argument" if bad else "derived limit"] += 1
            continue
        assert not expected, f"case {case}: accepted {kwargs!r}, expected an error naming one of {expected}"
        env.reset(seed=case)
        _run_short_episode(env, rng, _bounds(task, kwargs)["reward"])
        outcomes["valid"] += 1
    assert min(outcomes.values()) >= 15, outcomes  # every outcome is well exercised


def test_size_limits_at_their_boundaries():
    make_parallel_env("rendezvous", n_agents=1024, max_cycles=1)
    for task, name, value in (
        ("rendezvous", "n_agents", 1025),
        ("rendezvous", "max_cycles", 10**6 + 1),
        ("resource_collection", "n_pools", 1025),
        ("resource_collection", "n_obstacles", 1025),
    ):
        with pytest.raises(ValueError, match=f"^{name} must be an integer in"):
            make_parallel_env(task, **{"n_agents": 2, name: value})
    make_parallel_env("resource_collection", n_agents=2, n_pools=1024, n_obstacles=1024).reset(seed=0)


# ---------------------------------------------------------------------- reset options
def _small_env(task: str, rng: np.random.Generator):
    kwargs = dict(
        n_agents=int(rng.integers(1, 5)),
        max_cycles=int(rng.integers(1, 60)),
        v_max=tuple(rng.uniform(0.2, 2.0, 2)),
        spawn_radius=float(rng.uniform(0.1, 3.0)),
    )
    if task == "resource_collection":
        kwargs.update(n_pools=int(rng.integers(1, 4)), n_obstacles=int(rng.integers(0, 3)))
    if task == "pursuit":
        kwargs.update(prey_speed=float(rng.uniform(0, 2)))
    return make_parallel_env(task, **kwargs), kwargs


def _option_shape(env, key: str) -> tuple[int, ...]:
    rows = {"prey": None, "pool": getattr(env, "n_pools", 0), "obstacle": getattr(env, "n_obstacles", 0)}
    count = rows.get(key.split("_")[0], env.n_agents)
    return (2,) if count is None else (count, 2)


def _valid_option(env, key: str, rng: np.random.Generator) -> object:
    shape = _option_shape(env, key)
    if key.endswith(("position", "positions")):  # anywhere within the start bound, some just inside it
        direction = rng.normal(size=shape)
        direction /= np.maximum(np.linalg.norm(direction, axis=-1, keepdims=True), 1e-300)
        edge = rng.random() < 0.3
        radius = env.start_bound * (rng.uniform(1 - 1e-9, 1 - 1e-12) if edge else rng.uniform(0, 0.99, shape[:-1]))
        value = direction * np.asarray(radius)[..., None]
        pick = rng.integers(4)
        if pick == 0 and not edge:
            return value.astype(np.float32)
        if pick == 1 and value.size:  # nested lists (an empty list would have lost the shape)
            return value.tolist()
        return np.zeros(shape, dtype=int) if pick == 2 else value
    if key.endswith(("velocity", "velocities")):  # any finite value: clipped to the bound
        scale = [1.0, 1e3, 1e300, 1e308][rng.integers(4)]
        value = rng.uniform(-1, 1, shape) * scale
        return (value * 3).astype(np.int64) if scale == 1.0 and rng.random() < 0.3 else value
    return rng.normal(size=shape) * [1.0, 1e300, 1e-300][rng.integers(3)]  # headings: any non-zero direction


def _invalid_option(env, key: str, rng: np.random.Generator) -> object:
    shape = _option_shape(env, key)
    good = np.asarray(_valid_option(env, key, rng), dtype=float)
    pick = rng.integers(10) if good.size else [0, 2, 3, 4, 5, 6][rng.integers(6)]  # no entries to spoil
    if pick == 0:  # wrong shapes
        return np.zeros([(shape[0] + 1, 2), (*shape[:-1], 3), shape[:-1] or (1,), (), (1, *shape)][rng.integers(5)])
    if pick == 1:  # NaN or inf somewhere
        bad = good.copy()
        bad.flat[rng.integers(bad.size)] = [np.nan, np.inf, -np.inf][rng.integers(3)]
        return bad
    if pick == 2:
        return good + 1j
    if pick == 3:
        return good.astype(str)
    if pick == 4:
        return np.ones(shape, dtype=bool)
    if pick == 5:
        return [None, "abc", 1.5, {"x": 1}][rng.integers(4)]
    if pick == 6:  # ragged
        return [[0.0, 0.0]] * (shape[0] - 1) + [[0.0]] if len(shape) == 2 and shape[0] > 1 else [[0.0], [0.0, 1.0]]
    if pick == 7:
        return np.full(shape, np.nan, dtype=np.float32)
    if key.endswith(("position", "positions")):  # beyond the start bound
        direction = rng.normal(size=shape)
        direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
        far = direction * env.start_bound * (1 + [1e-6, 1.0, 1e300][rng.integers(3)])
        return far if far.ndim == 1 else np.concatenate([good[:-1], far[-1:]])
    if key == "agent_headings":  # one zero heading
        bad = good.copy()
        bad[rng.integers(len(bad))] = 0.0
        return bad
    return np.array([np.nan] * int(np.prod(shape))).reshape(shape)


@pytest.mark.parametrize("task", TASKS)
def test_reset_options(task):
    rng = np.random.default_rng(200 + TASKS.index(task))
    outcomes = {"rejected": 0, "valid": 0, "warned": 0}
    for case in range(N_CASES):
        env, kwargs = _small_env(task, rng)
        if rng.random() < 0.03:
            options, bad, unknown = [None, [1, 2], "agent_positions", 5][rng.integers(4)], {"options"}, []
        else:
            options, bad = {}, set()
            for key in env.accepted_options:
                if rng.random() < 0.5:
                    continue
                if rng.random() < 0.3:
                    options[key], bad = _invalid_option(env, key, rng), bad | {key}
                else:
                    options[key] = _valid_option(env, key, rng)
            unknown = [
                k
                for k in ("options", "teleport", 7, "prey_position", "pool_positions")
                if k not in env.accepted_options and rng.random() < 0.15
            ]
            options.update(dict.fromkeys(unknown, 1))
        if options is None:  # None is the documented "no options"
            bad = set()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                obs, _ = env.reset(seed=case, options=options)
            except (ValueError, TypeError) as exc:
                assert bad, f"case {case}: valid options rejected: {options!r}: {exc}"
                match = re.match(r"^options\['([a-z_]+)'\]|^(options) must", str(exc))
                assert match and (match.group(1) or match.group(2)) in bad, f"case {case}: {exc} (bad: {bad})"
                outcomes["rejected"] += 1
                continue
        assert not bad, f"case {case}: accepted bad options {sorted(bad)}: {options!r}"
        messages = [str(w.message) for w in caught]
        assert len(messages) == (1 if unknown else 0), messages  # one warning, naming the unknown keys
        if unknown:
            assert all(repr(k) in messages[0] for k in unknown) and "accepted" in messages[0]
            outcomes["warned"] += 1
        if options and "agent_positions" in options:
            np.testing.assert_array_equal(env.agent_positions, np.asarray(options["agent_positions"], dtype=float))
        assert all(env.observation_space(a).contains(o) for a, o in obs.items())
        _run_short_episode(env, rng, _bounds(task, kwargs)["reward"])
        outcomes["valid"] += 1
    assert min(outcomes.values()) >= 20, outcomes


# ---------------------------------------------------------------------- action dicts
def _valid_action(env, rng: np.random.Generator) -> object:
    value = rng.uniform(-2, 2, 2) * env.v_max * [1.0, 1.0, 1e300, 1e307][rng.integers(4)]
    pick = rng.integers(5)
    if pick == 0:
        return value.tolist()
    if pick == 1:
        return np.clip(value, -10, 10).astype(np.float32)
    if pick == 2:
        return np.clip(value, -10, 10).astype(np.int64)
    return tuple(value) if pick == 3 else value


def _invalid_action(rng: np.random.Generator) -> object:
    return [
        np.zeros(3),
        np.zeros((1, 2)),
        np.zeros(()),
        np.zeros((2, 1)),
        np.array([0.5 + 1j, 0.0]),
        np.array([np.nan, 0.0]),
        np.array([0.0, -np.inf]),
        ["left", "up"],
        None,
        [0.0, [1.0]],
        np.array([True, False]),
        "00",
        {"x": 0.0},
        np.array([1.0, np.nan], dtype=np.float32),
    ][rng.integers(14)]


@pytest.mark.parametrize("task", TASKS)
def test_action_dicts(task):
    rng = np.random.default_rng(300 + TASKS.index(task))
    outcomes = {"rejected": 0, "valid": 0}
    env = None
    for case in range(N_CASES):
        if case % 50 == 0 or not env.agents:
            env, _ = _small_env(task, rng)
            env.reset(seed=case)
        agents = list(env.agents)
        actions = {agent: _valid_action(env, rng) for agent in agents}
        offending: set = set()
        if rng.random() < 0.2:  # drop some agents
            for agent in rng.choice(agents, size=int(rng.integers(1, len(agents) + 1)), replace=False):
                del actions[str(agent)]
                offending.add(str(agent))
        if rng.random() < 0.2:  # add agents that are not there
            for pick in rng.choice(4, size=int(rng.integers(1, 3)), replace=False):
                extra = [f"agent_{env.n_agents + int(rng.integers(3))}", "agent", 3, None][pick]
                actions[extra] = np.zeros(2)
                offending.add(extra)
        for agent in agents:
            if agent in actions and rng.random() < 0.1:
                actions[agent] = _invalid_action(rng)
                offending.add(agent)
        if rng.random() < 0.03:
            actions, offending = [list(actions.values()), None, np.zeros((len(agents), 2))][rng.integers(3)], {"*"}
        timestep, positions = env.timestep, env.agent_positions.copy()
        try:
            env.step(actions)
        except (ValueError, TypeError) as exc:
            message = str(exc)
            assert offending, f"case {case}: valid actions rejected: {actions!r}: {message}"
            named = (
                message.startswith("actions must be a dict")
                if "*" in offending
                else any(repr(x) in message for x in offending)
            )
            assert named, f"case {case}: {message} does not name one of {offending}"
            assert env.timestep == timestep and np.array_equal(env.agent_positions, positions)  # nothing moved
            outcomes["rejected"] += 1
            continue
        assert not offending, f"case {case}: accepted actions with {offending}: {actions!r}"
        assert np.isfinite(env.observation_rows).all() and np.isfinite(env.agent_positions).all()
        assert all(env.observation_space(a).contains(o) for a, o in zip(agents, env.observation_rows))
        outcomes["valid"] += 1
    assert min(outcomes.values()) >= 50, outcomes

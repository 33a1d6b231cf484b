"""The Controller never sends a bad command: seeded generators of a few hundred ``act`` calls per kind
of input, each ending in a ValueError that names the bad argument or in finite (N, 2) float32
commands inside the action box."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import torch as th

from envs import make_parallel_env
from sb3_hepn.deploy.controller import Controller
from sb3_hepn.deploy.onnx_export import export_actor_onnx
from sb3_hepn.run.models import build_model
from sb3_hepn.run.run_files import write_config
from tests.deploy_helpers import ENV_KWARGS, _model
from tests.test_run_directory import _run_config

CASES = 200
AGENT_KEYS = ("agent_positions", "agent_velocities", "agent_headings")
ENTITY_SHAPES = {"pool_positions": "n_pools", "obstacle_positions": "n_obstacles"}


def _torch_controller(task: str) -> Controller:
    return Controller(_model("HEPNPolicy", task), make_parallel_env(task, **ENV_KWARGS[task]), seed=0)


@pytest.fixture(scope="module")
def controllers(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Controller]:
    """Torch controllers of both tasks and the ONNX controller of Rendezvous."""
    onnx = export_actor_onnx(_model("HEPNPolicy", "rendezvous"), tmp_path_factory.mktemp("onnx") / "actor.onnx")
    return {task: _torch_controller(task) for task in ("rendezvous", "resource_collection")} | {
        "onnx": Controller.from_onnx(onnx, "rendezvous", ENV_KWARGS["rendezvous"], seed=0)
    }


def _task(ctrl: Controller) -> str:
    return "resource_collection" if "pool_positions" in ctrl.env.accepted_options else "rendezvous"


def _good_state(ctrl: Controller, rng: np.random.Generator) -> dict[str, Any]:
    """A state a robot swarm can be in: positions within a few units, speeds up to twice the box."""
    n, kwargs = ctrl.n_agents, ENV_KWARGS[_task(ctrl)]
    state: dict[str, Any] = {
        "agent_positions": rng.uniform(-2, 2, (n, 2)),
        "agent_velocities": rng.uniform(-2, 2, (n, 2)) * ctrl.high * (rng.random((n, 1)) < 0.8),
    }
    if rng.random() < 0.5:
        state["agent_headings"] = rng.normal(size=(n, 2)) + 1e-3
    for key, count in ENTITY_SHAPES.items():
        if key in ctrl.env.accepted_options:
            state[key] = rng.uniform(-2, 2, (kwargs[count], 2))
    if rng.random() < 0.3:  # lists and integers are arrays of real numbers too
        key = str(rng.choice([k for k in state if k != "agent_headings"]))
        state[key] = np.round(state[key]).astype(int).tolist()
    return state


def _array_keys(state: dict[str, Any]) -> list[str]:
    return [key for key, value in state.items() if value is not None]


def _shape_of(ctrl: Controller, key: str) -> tuple[int, ...]:
    return (ctrl.n_agents, 2) if key in AGENT_KEYS else (ENV_KWARGS[_task(ctrl)][ENTITY_SHAPES[key]], 2)


NON_NUMERIC = [
    lambda v: "1.0",
    lambda v: np.array(v, dtype=object),
    lambda v: {"x": v},
    lambda v: [[1.0, 2.0], [3.0]],
    lambda v: np.asarray(v) > 0,
    lambda v: np.asarray(v).astype(str),
    lambda v: b"\x00\x01",
    lambda v: np.full(np.shape(v), np.datetime64("2024-01-01")),
    lambda v: [None] * len(v),
    lambda v: np.array([10**30] * len(v)),
]


def _mutated(kind: str, ctrl: Controller, rng: np.random.Generator) -> tuple[dict[str, Any], str | None, bool]:
    """``(act's keyword arguments, the name an error must carry or None, whether commands may come back)``."""
    state = _good_state(ctrl, rng)
    key = str(rng.choice(_array_keys(state)))
    value = np.asarray(state[key], dtype=np.float64)
    if kind == "good":
        return state, None, True
    if kind == "none":
        key = str(rng.choice(["agent_positions", "agent_velocities"]))
        state[key] = None
        return state, key, False
    if kind == "shape":
        want = _shape_of(ctrl, key)
        shape = want
        while shape == want:
            shape = tuple(int(d) for d in rng.integers(0, 7, rng.integers(0, 4)))
        state[key] = rng.normal(size=shape)
        return state, key, False
    if kind == "complex":
        state[key] = value + 1j * rng.normal(size=value.shape) * (rng.random() < 0.7)
        return state, key, False
    if kind == "non-numeric":
        state[key] = NON_NUMERIC[rng.integers(len(NON_NUMERIC))](value)
        return state, key, False
    if kind == "non-finite":
        flat = value.reshape(-1)
        flat[rng.integers(0, flat.size, rng.integers(1, 4))] = rng.choice([np.nan, np.inf, -np.inf])
        state[key] = flat.reshape(value.shape)
        return state, key, False
    if kind == "huge":  # up to 1e300: commands exactly within the limits (positions: max_position), else refused
        scale = 10.0 ** (rng.uniform(0, 6.5) if rng.random() < 0.5 else rng.uniform(6, 300))
        state[key] = value * scale + np.sign(rng.normal(size=value.shape)) * scale
        big = np.abs(state[key])
        if key.endswith("_positions"):
            inside = big.max() <= ctrl.max_position and np.linalg.norm(state[key], axis=-1).max() <= ctrl.max_position
        else:
            inside = big.max() <= ctrl.max_abs_state
        return state, key, bool(inside)
    if kind == "entity":
        if _task(ctrl) == "rendezvous":
            key = str(rng.choice(["prey_position", "prey_velocity", "pool_positions", "obstacle_positions"]))
            state[key] = rng.normal(size=(2,) if key.startswith("prey") else (2, 2))
        elif rng.random() < 0.5:
            key = "pool_positions"
            state.pop(key)
        else:
            key = str(rng.choice(["prey_position", "prey_velocity"]))
            state[key] = rng.normal(size=2)
        return state, key, False
    raise AssertionError(kind)


def _check_commands(ctrl: Controller, commands: np.ndarray) -> None:
    assert commands.shape == (ctrl.n_agents, 2) and commands.dtype == np.float32
    assert np.isfinite(commands).all() and (commands >= ctrl.low).all() and (commands <= ctrl.high).all()


def _act(
    ctrl: Controller, kwargs: dict[str, Any], name: str | None, may_succeed: bool, deterministic: bool = True
) -> bool:
    """One call: a ValueError naming ``name``, or valid commands where they may come; True if commands came."""
    try:
        commands = ctrl.act(**kwargs, deterministic=deterministic)
    except ValueError as exc:
        assert name is not None and name in str(exc), (name, str(exc))
        return False
    assert may_succeed, f"{name}: accepted"
    _check_commands(ctrl, commands)
    return True


KINDS = ("good", "none", "shape", "complex", "non-numeric", "non-finite", "huge", "entity")


@pytest.mark.parametrize("kind", KINDS)
def test_every_state_gives_an_error_naming_the_argument_or_commands_in_the_box(controllers, kind):
    rng = np.random.default_rng(KINDS.index(kind))
    answered = 0
    for case in range(CASES):
        ctrl = list(controllers.values())[case % len(controllers)]
        kwargs, name, may_succeed = _mutated(kind, ctrl, rng)
        came = _act(ctrl, kwargs, name, may_succeed, deterministic=bool(case % 3))
        if kind == "huge":  # within the stated limits, always commands
            assert came == may_succeed, (name, np.abs(np.asarray(kwargs[name], dtype=float)).max())
        answered += came
    if kind == "good":
        assert answered == CASES
    if kind == "huge":
        assert 0 < answered < CASES


def _policy(rng: np.random.Generator) -> tuple[Callable[[np.ndarray], Any], bool]:
    """An actor function with broken output, and whether it still gives commands (clipped)."""
    bad = float(rng.choice([np.nan, np.inf, -np.inf]))
    big = float(rng.choice([-1, 1]) * 10.0 ** rng.uniform(1, 300))
    change = {
        "nan": (lambda out: np.where(rng.random(out.shape) < 0.3, bad, out), False),
        "huge": (lambda out: out * big, True),
        "float32 max": (lambda out: np.sign(out + 1e-9) * np.finfo(np.float32).max, True),
        "shape": (lambda out: out[:, : int(rng.integers(0, 2))] if rng.random() < 0.5 else out[1:], False),
        "complex": (lambda out: out + 1j, False),
        "object": (lambda out: out.astype(object), False),
    }
    key = list(change)[rng.integers(len(change))]
    transform, ok = change[key]

    def actor(rows: np.ndarray) -> Any:
        out = transform(rng.normal(size=(len(rows), 2)))
        if key == "nan" and np.isfinite(out).all():
            out[0, 0] = bad
        return out

    return actor, ok


def test_a_broken_actor_never_gives_a_bad_command(controllers):
    rng = np.random.default_rng(100)
    env = make_parallel_env("rendezvous", **ENV_KWARGS["rendezvous"])
    for case in range(CASES * 2):
        actor, ok = _policy(rng)
        ctrl = Controller(actor, env, log_std=rng.uniform(-5, 5, 2), seed=case)
        kwargs = _good_state(ctrl, rng)
        assert _act(ctrl, kwargs, "policy", ok, deterministic=bool(case % 2)) == ok


def test_log_std_must_be_finite_and_a_huge_one_still_gives_commands_in_the_box(controllers):
    rng = np.random.default_rng(200)
    env = make_parallel_env("rendezvous", **ENV_KWARGS["rendezvous"])
    mean = lambda rows: np.zeros((len(rows), 2))  # noqa: E731
    for _ in range(CASES):
        log_std = rng.uniform(-20, 800, rng.choice([1, 2]))
        if rng.random() < 0.5:
            log_std[rng.integers(log_std.size)] = rng.choice([np.nan, np.inf, -np.inf])
            with pytest.raises(ValueError, match="log_std"):
                Controller(mean, env, log_std=log_std)
            continue
        ctrl = Controller(mean, env, log_std=log_std, seed=int(rng.integers(1000)))
        _check_commands(ctrl, ctrl.act(**_good_state(ctrl, rng), deterministic=False))
    for bad in ([0.0, 0.0, 0.0], [[0.0, 0.0]], "wide", [1 + 1j, 0.0]):
        with pytest.raises(ValueError, match="log_std"):
            Controller(mean, env, log_std=bad)

    # a torch model whose std is NaN is refused, whatever its mean
    model = _model("HEPNPolicy", "rendezvous")
    saved = model.policy.log_std.detach().clone()
    try:
        with th.no_grad():
            model.policy.log_std.fill_(float("nan"))
        with pytest.raises(ValueError, match="log_std"):
            Controller(model, env)
    finally:
        with th.no_grad():
            model.policy.log_std.copy_(saved)


def test_a_nan_weight_in_a_torch_actor_raises_naming_the_policy():
    ctrl = _torch_controller("rendezvous")
    rng = np.random.default_rng(300)
    weight = next(ctrl.policy.actor.parameters())
    saved = weight.detach().clone()
    try:
        with th.no_grad():
            weight.view(-1)[0] = float("nan")
        for case in range(20):
            assert not _act(ctrl, _good_state(ctrl, rng), "policy", False, deterministic=bool(case % 2))
    finally:
        with th.no_grad():
            weight.copy_(saved)
    _check_commands(ctrl, ctrl.act(**_good_state(ctrl, rng)))


def test_headings_and_initial_heading_are_checked():
    ctrl = _torch_controller("rendezvous")
    n = ctrl.n_agents
    for bad in (np.full((n, 2), np.nan), np.zeros((n, 2)), np.ones((n, 2)) * 1j, np.ones((n, 3)), "north", [[1e9, 0]]):
        with pytest.raises(ValueError, match="headings"):
            ctrl.reset_headings(bad)
    for bad in ((np.inf, 0.0), (np.nan, 1.0), (0.0, 0.0), (1j, 0.0), "x"):
        with pytest.raises(ValueError, match="initial_heading"):
            Controller(
                _model("HEPNPolicy", "rendezvous"),
                make_parallel_env("rendezvous", **ENV_KWARGS["rendezvous"]),
                initial_heading=bad,
            )
    assert np.isfinite(ctrl.headings).all()


def test_from_model_safe_gives_the_commands_of_the_plain_load(tmp_path):
    config = _run_config(env_kwargs={"n_agents": 4, "max_cycles": 32, "visual_range": 0.8})
    model = build_model(config, seed=0)
    with th.no_grad():
        for param in model.policy.actor.parameters():
            param.add_(0.3 * th.randn_like(param))
    run = tmp_path / "run"
    run.mkdir()
    model.save(run / "model.zip")
    write_config(run, config, 0)
    plain, safe = Controller.from_model(run / "model.zip"), Controller.from_model(run / "model.zip", safe=True)
    assert plain.policy is not safe.policy and safe.n_agents == 4
    rng = np.random.default_rng(400)
    largest = 0.0
    for _ in range(30):
        state = _good_state(plain, rng)
        commands = safe.act(**state)
        np.testing.assert_array_equal(commands, plain.act(**state))
        _check_commands(safe, commands)
        largest = max(largest, float(np.abs(commands).max()))  # a robot that sees nobody stands still
    assert largest > 0.1

"""Outside envs through a declared layout (envs.declared): validation, conversion, symmetry, MPE2.

The conversion is checked in closed loop: a world and its rotated (reflected, translated) copy,
stepped with commands ``v`` and ``Q v``, give rows that are the transformed rows of each other;
then HEPN and EGNN are checked on the rows of ``simple_spread_v4`` as on this project's tasks.
"""

from __future__ import annotations

import importlib.util
import pickle
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test

from envs import make_parallel_env
from envs.declared import DeclaredEnv, MPEAction, VelocityAction
from envs.layout import NODE_TYPES, DeclaredLayout, Slot
from sb3_hepn import HEPNPPO, make_vec_env
from sb3_hepn.common.symmetry import transform_observation
from tests.helpers import random_orthogonal_np, scramble_coord_weights

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "your_own_env.py"


def _example():
    spec = importlib.util.spec_from_file_location("your_own_env", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its env is copied with cloudpickle, which imports it by name
    spec.loader.exec_module(module)
    return module


example = _example()


# ---------------------------------------------------------------------- the declaration
def _random_layout(rng: np.random.Generator) -> dict:
    """The arguments of a random valid DeclaredLayout (columns drawn without replacement)."""
    n_slots = int(rng.integers(1, 5))
    obs_dim = int(rng.integers(4 + 7 * n_slots, 4 + 7 * n_slots + 6))
    free = list(rng.permutation(obs_dim))
    take = lambda k: tuple(int(free.pop()) for _ in range(k))  # noqa: E731
    slots = []
    for _ in range(n_slots):
        slots.append(
            Slot(
                str(rng.choice(NODE_TYPES)),
                take(2),
                rel_vel=take(2) if rng.random() < 0.5 else None,
                present=take(1)[0] if rng.random() < 0.5 else None,
                scalars=tuple((f"s{j}", take(1)[0]) for j in range(int(rng.integers(0, 2)))),
            )
        )
    return dict(obs_dim=obs_dim, slots=tuple(slots), position=take(2), velocity=take(2))


def _break(rng: np.random.Generator, args: dict) -> tuple[dict, str]:
    """One bad variant of valid layout arguments ``args`` and the field its error must name."""
    args = dict(args, slots=list(args["slots"]))
    k = int(rng.integers(len(args["slots"])))
    slot = args["slots"][k]
    case = int(rng.integers(8))
    if case == 0:  # a column outside the row
        args["slots"][k] = Slot(slot.node_type, (slot.rel_pos[0], args["obs_dim"] + int(rng.integers(0, 5))))
        return args, f"slots[{k}].rel_pos"
    if case == 1:  # a vector given as a scalar
        args["slots"][k] = Slot(slot.node_type, int(slot.rel_pos[0]))
        return args, f"slots[{k}].rel_pos"
    if case == 2:  # overlapping columns
        args["velocity"] = (args["position"][0], args["velocity"][1])
        return args, "velocity"
    if case == 3:
        args["slots"][k] = Slot("landmark", slot.rel_pos)
        return args, f"slots[{k}].node_type"
    if case == 4:
        args["obs_dim"] = [0, -3, 2.5, True][int(rng.integers(4))]
        return args, "obs_dim"
    if case == 5:  # a negative column
        args["slots"][k] = Slot(slot.node_type, slot.rel_pos, present=-1)
        return args, f"slots[{k}].present"
    if case == 6:
        args["slots"][k] = Slot(slot.node_type, slot.rel_pos, scalars=(("a", slot.rel_pos[0]),))
        return args, f"slots[{k}].scalars[0]"
    args["absent_when"] = "sometimes"
    return args, "absent_when"


def test_valid_layouts_pickle_and_compare_by_value() -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        layout = DeclaredLayout(**_random_layout(rng))
        assert pickle.loads(pickle.dumps(layout)) == layout
        assert layout.graph_layout().n_slots == len(layout.slots)


def test_bad_layouts_fail_with_one_line_naming_the_field() -> None:
    rng = np.random.default_rng(1)
    fields = set()
    for _ in range(400):
        args, field = _break(rng, _random_layout(rng))
        with pytest.raises(ValueError) as error:
            DeclaredLayout(**args)
        message = str(error.value)
        assert "\n" not in message and message.startswith(field), (field, message)
        fields.add(field.split("[")[0])
    assert fields >= {"slots", "velocity", "obs_dim", "absent_when"}


def test_a_layout_that_does_not_fit_the_env_is_refused() -> None:
    env = example.Beacons(n_agents=3)
    layout = example.beacons_layout(4)
    with pytest.raises(ValueError, match=r"^layout.obs_dim: 24, but the env's observations have shape \(18,\)"):
        DeclaredEnv(env, layout)
    with pytest.raises(ValueError, match="^action: expected one of"):
        DeclaredEnv(env, example.beacons_layout(3), action="joystick")
    with pytest.raises(ValueError, match="^MPEAction: the env's actions must be"):
        DeclaredEnv(env, example.beacons_layout(3), action=MPEAction())
    with pytest.raises(ValueError, match="no position columns"):
        args = example.beacons_layout(3)
        make_vec_env(example.Beacons, 1, dict(n_agents=3), layout=DeclaredLayout(args.obs_dim, args.slots))
    venv = make_vec_env(example.Beacons, 1, dict(n_agents=3), layout=DeclaredLayout(args.obs_dim, args.slots),
                        centralised_critic=False)  # fmt: skip
    assert venv.layout.critic is None and venv.observation_space.shape == (venv.layout.actor.size,)


ENVS = {
    "beacons": lambda: DeclaredEnv(example.Beacons(3), example.beacons_layout(3)),
    "mpe": lambda: make_parallel_env("mpe2_simple_spread", n_agents=3),
    "mpe_partial": lambda: make_parallel_env("mpe2_simple_spread", n_agents=4, visual_range=0.7),
}


@pytest.mark.parametrize("name", ENVS)
def test_pettingzoo_api(name: str) -> None:
    parallel_api_test(ENVS[name](), num_cycles=60)


# ---------------------------------------------------------------------- closed-loop symmetry
def _set_beacons(env, pos, vel, beacons) -> None:
    base = env.unwrapped
    base.pos, base.vel, base.beacons = pos.copy(), vel.copy(), beacons.copy()


def _set_mpe(env, pos, vel, landmarks) -> None:
    world = env.world
    for agent, p, v in zip(world.agents, pos, vel):
        agent.state.p_pos, agent.state.p_vel = p.copy(), v.copy()
    for landmark, p in zip(world.landmarks, landmarks):
        landmark.state.p_pos = p.copy()


def _state(env):
    if isinstance(env.unwrapped, example.Beacons):
        base = env.unwrapped
        return base.pos, base.vel, base.beacons
    return env.agent_positions, env.agent_velocities, env.landmark_positions


@pytest.mark.parametrize("task", ["beacons", "mpe", "mpe_partial"])
def test_rows_of_a_transformed_world_are_the_transformed_rows(task: str) -> None:
    """Two worlds, one the image of the other under ``x -> Q x + t``, stepped with commands ``v``
    and ``Q v`` (inside the unit disc, where no adapter clips): every row of one is the transformed
    row of the other, in float64 up to float32 rounding."""
    rng = np.random.default_rng(2)
    n = 4
    if task == "beacons":
        make = lambda: DeclaredEnv(example.Beacons(n), example.beacons_layout(n))  # noqa: E731
        setter = _set_beacons
    else:
        partial = dict(visual_range=1.2) if task == "mpe_partial" else {}
        make = lambda: make_parallel_env("mpe2_simple_spread", n_agents=n, **partial)  # noqa: E731
        setter = _set_mpe
    from sb3_hepn.common.wrappers import CentralisedCriticWrapper

    for trial in range(6):
        a, b = CentralisedCriticWrapper(make()), CentralisedCriticWrapper(make())
        obs_a, _ = a.reset(seed=trial)
        b.reset(seed=trial)
        q, t = random_orthogonal_np(rng, reflect=trial % 2 == 1), rng.normal(0, 2, 2)
        pos, vel, entities = _state(a)
        setter(b, pos @ q.T + t, vel @ q.T, entities @ q.T + t)
        layout = a.layout
        for _ in range(5):
            v = rng.normal(0, 0.5, (n, 2))
            v = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 0.99)
            obs_a, *_ = a.step(dict(zip(a.agents, v)))
            obs_b, *_ = b.step(dict(zip(b.agents, v @ q.T)))
            rows_a = torch.as_tensor(np.stack(list(obs_a.values())), dtype=torch.float64)
            rows_b = torch.as_tensor(np.stack(list(obs_b.values())), dtype=torch.float64)
            expected = transform_observation(rows_a, layout, torch.as_tensor(q), torch.as_tensor(t))
            torch.testing.assert_close(rows_b, expected, rtol=0, atol=2e-5 * (1 + expected.abs().max().item()))


def test_mpe_action_adapter_is_exact_inside_the_box_and_inverts() -> None:
    rng = np.random.default_rng(3)
    adapter = MPEAction()
    v = rng.uniform(-1, 1, (500, 2)).astype(np.float32)
    action = adapter.to_env(v)
    assert action.shape == (500, 5) and np.all(action >= 0) and np.all(action <= 1) and np.all(action[:, 0] == 0)
    np.testing.assert_array_equal(adapter.from_env(action), v)
    identity = VelocityAction()
    np.testing.assert_array_equal(identity.from_env(identity.to_env(v)), v)


# ---------------------------------------------------------------------- policies on simple_spread
def _rows(n_agents: int, **env_kwargs) -> tuple:
    venv = make_vec_env("mpe2_simple_spread", 2, dict(n_agents=n_agents, **env_kwargs), seed=0)
    rng = np.random.default_rng(0)
    obs = venv.reset()
    for _ in range(3):
        obs, *_ = venv.step(rng.uniform(-0.7, 0.7, (venv.num_envs, 2)).astype(np.float32))
    return venv, torch.as_tensor(obs)


@pytest.mark.parametrize("policy", ["HEPNPolicy", "EGNNPolicy"])
@pytest.mark.parametrize("reflect", [False, True])
def test_graph_policies_are_equivariant_on_simple_spread(policy: str, reflect: bool) -> None:
    venv, obs = _rows(4)
    model = HEPNPPO(policy, venv, n_steps=8, seed=0, policy_kwargs=dict(hidden_dim=16, message_dim=8))
    p = model.policy.double()
    scramble_coord_weights(p)
    obs = obs.double()
    rng = np.random.default_rng(4)
    q = torch.as_tensor(random_orthogonal_np(rng, reflect))
    t = torch.as_tensor(rng.normal(0, 3, 2))
    layout = venv.layout
    with torch.no_grad():
        mean = p.actor(obs[:, layout.actor_slice])
        value = p.critic(obs[:, layout.critic_slice])
        moved = transform_observation(obs, layout, q, t)
        torch.testing.assert_close(p.actor(moved[:, layout.actor_slice]), mean @ q.T, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(p.critic(moved[:, layout.critic_slice]), value, rtol=1e-9, atol=1e-9)
        # permuting the other agents' slots (and, separately, the landmark slots) of the actor part
        f, actor = layout.actor.slot_dim, layout.actor
        slots = obs[:, 4 : actor.size].reshape(len(obs), actor.n_slots, f)
        perm = torch.cat([torch.randperm(3), 3 + torch.randperm(4)])
        permuted = torch.cat([obs[:, :4], slots[:, perm].reshape(len(obs), -1), obs[:, actor.size :]], 1)
        torch.testing.assert_close(p.actor(permuted[:, layout.actor_slice]), mean, rtol=1e-9, atol=1e-9)
    assert mean.abs().max() > 1e-3


def test_a_body_outside_the_visual_range_has_no_influence() -> None:
    """With ``visual_range``, MPE zeroes a far body's slot, the layout reads it as absent, and the
    ego's command does not change, bit for bit, wherever that body is beyond the range."""
    env = make_parallel_env("mpe2_simple_spread", n_agents=4, visual_range=0.6)
    venv = make_vec_env("mpe2_simple_spread", 1, dict(n_agents=4, visual_range=0.6), seed=0)
    model = HEPNPPO("HEPNPolicy", venv, n_steps=8, seed=0, policy_kwargs=dict(hidden_dim=16, message_dim=8))
    rng = np.random.default_rng(5)
    checked = 0
    for trial in range(20):
        env.reset(seed=trial)
        pos, vel, landmarks = env.agent_positions, env.agent_velocities, env.landmark_positions
        far = np.linalg.norm(landmarks - pos[0], axis=1) > 0.6
        if not far.any():
            continue
        k = int(np.flatnonzero(far)[0])
        commands = []
        for _ in range(2):  # the far landmark somewhere else beyond the range
            direction = rng.normal(size=2)
            moved = landmarks.copy()
            moved[k] = pos[0] + direction / np.linalg.norm(direction) * rng.uniform(0.61, 3.0)
            _set_mpe(env, pos, vel, moved)
            raw = {a: env.unwrapped.observe(a) for a in env.possible_agents}
            rows = env._observe(raw)["agent_0"][None]
            commands.append(model.policy.actor(torch.as_tensor(rows)).detach())
        assert torch.equal(commands[0], commands[1])
        checked += 1
    assert checked >= 5


# ---------------------------------------------------------------------- the example
def test_the_example_trains_saves_loads_and_evaluates(tmp_path: Path) -> None:
    result = example.main(["--steps", "1500", "--out", str(tmp_path)])
    assert (tmp_path / "model.zip").is_file()
    assert np.isfinite(result["trained"]) and np.isfinite(result["random"])
    loaded = HEPNPPO.load(tmp_path / "model.zip")
    assert loaded.policy.layout.declared == example.beacons_layout(3)


def test_without_mpe2_the_task_says_which_extra_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "mpe2", None)  # import mpe2 now raises ImportError
    with pytest.raises(ImportError, match=r"^the task mpe2_simple_spread needs mpe2: pip install '\.\[mpe\]'$"):
        make_parallel_env("mpe2_simple_spread")
    assert make_parallel_env("rendezvous", n_agents=3).n_agents == 3

"""Baseline policies (EGNN, GNN, ESP): symmetry, decentralisation, ESP's loss, training, save/load."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.utils import ConstantSchedule

from envs.layout import GraphLayout, ObservationLayout
from sb3_hepn import make_vec_env, symmetry
from sb3_hepn.common.symmetry import transform_observation
from sb3_hepn.nn.egn import mask_graph
from sb3_hepn.nn.graph import observation_to_graph
from sb3_hepn.policies import EGNNPolicy, GNNPolicy
from sb3_hepn.policies.base import MAPPOPolicy
from sb3_hepn.policies.esp import ESPPolicy
from sb3_hepn.ppo import HEPNPPO
from sb3_hepn.run.algos import ALGOS
from tests.helpers import random_orthogonal, rotate, scramble_coord_weights


# ---------------------------------------------------------------- helpers
def make_venv():
    return make_vec_env("pursuit", 2, dict(n_agents=4), seed=0)


@pytest.fixture(scope="module")
def venv_obs():
    """A pursuit VecEnv (2 copies x 4 agents) and float64 rows after a few random steps."""
    venv = make_venv()
    obs = venv.reset()
    rng = np.random.default_rng(0)
    for _ in range(4):
        obs, *_ = venv.step(rng.uniform(-1, 1, size=(venv.num_envs, 2)).astype(np.float32))
    return venv, th.as_tensor(obs, dtype=th.float64)


def make_policy(cls: type[MAPPOPolicy], venv, seed: int = 0, **kwargs) -> MAPPOPolicy:
    th.manual_seed(seed)
    return cls(venv.observation_space, venv.action_space, ConstantSchedule(3e-4), layout=venv.layout, **kwargs)


def orthogonal(reflect: bool, seed: int) -> th.Tensor:
    return random_orthogonal(2, reflect, generator=th.Generator().manual_seed(seed))


def permute_part(part: th.Tensor, layout: GraphLayout, perm: th.Tensor) -> th.Tensor:
    ego, slots = layout.split(part)
    return th.cat([ego, slots[:, perm].flatten(-2)], -1)


def permute_slots(obs: th.Tensor, venv, seed: int) -> th.Tensor:
    """Permute the non-ego slots of the actor part and (independently) of the critic part."""
    g = th.Generator().manual_seed(seed)
    lay = venv.layout
    actor = permute_part(obs[:, lay.actor_slice], lay.actor, th.randperm(lay.actor.n_slots, generator=g))
    critic = permute_part(obs[:, lay.critic_slice], lay.critic, th.randperm(lay.critic.n_slots, generator=g))
    return th.cat([actor, critic], -1)


def actor_and_value(policy: MAPPOPolicy, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    # the networks directly: SB3's preprocessing would cast float64 rows to float32
    with th.no_grad():
        return policy.actor(obs[:, policy.layout.actor_slice]), policy.critic(obs[:, policy.layout.critic_slice])


def egnn_policy(venv) -> EGNNPolicy:
    policy = make_policy(EGNNPolicy, venv).double()
    scramble_coord_weights(policy)
    return policy  # type: ignore[return-value]


# ---------------------------------------------------------------- EGNN
@pytest.mark.parametrize("reflect", [False, True])
def test_egnn_actor_equivariant_and_critic_invariant(venv_obs, reflect: bool) -> None:
    venv, obs = venv_obs
    policy = egnn_policy(venv)
    q = orthogonal(reflect, seed=1 + reflect)
    t = th.tensor([2.5, -1.5], dtype=th.float64)
    a, v = actor_and_value(policy, obs)
    assert a.norm(dim=-1).min() > 1e-3  # far above the 1e-9 tolerance
    # the ego's coordinate update is far from ~0 (its term in the readout is really tested)
    head = policy.actor
    X0, H, A, mask = mask_graph(observation_to_graph(obs[:, policy.layout.actor_slice], head.layout))
    XL, _ = head.egn(X0, head.embed(head.norm(H)), A, mask)
    assert (XL[:, 0] - X0[:, 0]).abs().max() > 1e-2
    a_t, v_t = actor_and_value(policy, transform_observation(obs, venv.layout, q, t))
    th.testing.assert_close(a_t, rotate(a, q), rtol=1e-9, atol=1e-9)
    th.testing.assert_close(v_t, v, rtol=1e-9, atol=1e-9)
    # the log-std is state-independent and isotropic
    d, d_t = policy._distribution(a), policy._distribution(a_t)
    th.testing.assert_close(d.distribution.stddev, d_t.distribution.stddev)
    assert th.unique(d.distribution.stddev).numel() == 1


def test_egnn_permutation_invariant(venv_obs) -> None:
    venv, obs = venv_obs
    policy = egnn_policy(venv)
    a, v = actor_and_value(policy, obs)
    a_p, v_p = actor_and_value(policy, permute_slots(obs, venv, seed=3))
    th.testing.assert_close(a_p, a, rtol=1e-9, atol=1e-9)
    th.testing.assert_close(v_p, v, rtol=1e-9, atol=1e-9)


def test_egnn_with_sin_is_not_reflection_equivariant(venv_obs) -> None:
    venv, obs = venv_obs
    policy = make_policy(EGNNPolicy, venv, use_sin=True).double()
    scramble_coord_weights(policy)
    a, _ = actor_and_value(policy, obs)
    a_rot, _ = actor_and_value(policy, transform_observation(obs, venv.layout, orthogonal(False, 5)))
    th.testing.assert_close(a_rot, rotate(a, orthogonal(False, 5)), rtol=1e-9, atol=1e-9)  # SO(2) still
    q = orthogonal(True, 6)
    a_ref, _ = actor_and_value(policy, transform_observation(obs, venv.layout, q))
    assert (a_ref - rotate(a, q)).abs().max() > 1e-4


# ---------------------------------------------------------------- decentralisation (graph policies)
@pytest.mark.parametrize("cls", [EGNNPolicy, GNNPolicy])
def test_absent_slot_has_no_influence(venv_obs, cls: type[MAPPOPolicy]) -> None:
    venv, obs = venv_obs
    policy = make_policy(cls, venv).double()
    scramble_coord_weights(policy)
    lay = venv.layout.actor
    f = lay.offsets()
    part = obs[:, venv.layout.actor_slice].clone()
    ego, slots = lay.split(part)
    slots = slots.clone()
    slots[:, 1] = 0.0  # slot 1 out of range: present = 0 and zeros, as the env writes it
    base = th.cat([ego, slots.flatten(-2)], -1)
    garbage = slots.clone()
    garbage[:, 1] = 1e3 * th.randn_like(garbage[:, 1])
    garbage[:, 1, f["present"]] = 0.0
    moved = th.cat([ego, garbage.flatten(-2)], -1)
    with th.no_grad():
        assert th.equal(policy.actor(base), policy.actor(moved))
        # an absent slot contributes exactly nothing: the same as a layout without that slot
        small = copy.deepcopy(policy.actor)
        small.layout = GraphLayout(slot_types=lay.slot_types[:1] + lay.slot_types[2:], extra_names=lay.extra_names)
        without = th.cat([ego, th.cat([slots[:, :1], slots[:, 2:]], 1).flatten(-2)], -1)
        th.testing.assert_close(small(without), policy.actor(base), rtol=1e-12, atol=1e-12)
        # a *present* neighbour moving does change the action (the test can fail)
        near = slots.clone()
        near[:, 0, f["rel_pos"]] += 0.3
        assert (policy.actor(th.cat([ego, near.flatten(-2)], -1)) - policy.actor(base)).abs().max() > 1e-6
        # an ego alone (every slot absent) gets a finite action
        alone = th.cat([ego, th.zeros_like(slots).flatten(-2)], -1)
        assert th.isfinite(policy.actor(alone)).all()


# ---------------------------------------------------------------- GNN
def test_gnn_not_equivariant_but_permutation_invariant(venv_obs) -> None:
    venv, obs = venv_obs
    policy = make_policy(GNNPolicy, venv).double()
    a, v = actor_and_value(policy, obs)
    q = orthogonal(False, seed=7)
    a_t, v_t = actor_and_value(policy, transform_observation(obs, venv.layout, q))
    rel = (a_t - rotate(a, q)).norm(dim=-1).max() / a.norm(dim=-1).max()
    assert rel > 1e-2
    assert (v_t - v).abs().max() > 1e-4
    a_p, v_p = actor_and_value(policy, permute_slots(obs, venv, seed=8))
    th.testing.assert_close(a_p, a, rtol=1e-9, atol=1e-9)
    th.testing.assert_close(v_p, v, rtol=1e-9, atol=1e-9)


# ---------------------------------------------------------------- ESP
def _esp_loss(policy: ESPPolicy, obs: th.Tensor, seed: int = 123) -> th.Tensor:
    """The weighted sum of ESP's consistency losses, as the trainer adds it."""
    th.manual_seed(seed)
    losses = policy.evaluate_actions_normalized(obs, th.zeros(obs.shape[0], 2)).auxiliary_losses
    weights = policy.auxiliary_loss_weights()
    assert set(losses) == set(weights) == {"consistency_loss", "value_consistency_loss"}
    loss = sum(weights[name] * value for name, value in losses.items())
    assert loss.shape == ()
    return loss


def test_esp_loss_formula_and_no_cost_without_grad(venv_obs) -> None:
    venv, obs = venv_obs
    obs = obs.float()
    policy = make_policy(ESPPolicy, venv, consistency_coef=2.0, value_consistency_coef=0.5, translation_std=0.7)
    part = obs[:, venv.layout.actor_slice]
    th.manual_seed(5)
    mean, losses = policy.actor.forward_with_losses(part)
    loss = policy.auxiliary_loss_weights()["consistency_loss"] * losses["consistency_loss"]
    assert loss.item() > 0
    # the same random transformation, drawn again: the loss is 2 * mean ||mu(Ts) - Q mu(s)||^2
    th.manual_seed(5)
    q = symmetry.random_orthogonal(part.shape[0])
    t = 0.7 * th.randn(part.shape[0], 2)
    assert (th.linalg.det(q) < 0).any() and (th.linalg.det(q) > 0).any()  # rotations and reflections
    part_t = transform_observation(part, ObservationLayout(actor=venv.layout.actor), q, t)
    expected = 2.0 * (policy.actor.net(part_t) - th.einsum("bij,bj->bi", q, mean)).pow(2).sum(-1).mean()
    th.testing.assert_close(loss, expected)
    # both the actor and the critic contribute, the critic's weighted by value_consistency_coef
    losses = policy.evaluate_actions_normalized(obs, th.zeros(obs.shape[0], 2)).auxiliary_losses
    assert losses["consistency_loss"].item() > 0 and losses["value_consistency_loss"].item() > 0
    assert policy.auxiliary_loss_weights() == {"consistency_loss": 2.0, "value_consistency_loss": 0.5}
    # rollouts: no augmented forward, no loss
    calls = []
    handle = policy.actor.net.register_forward_hook(lambda *_: calls.append(1))
    with th.no_grad():
        policy(obs)
        losses = policy.evaluate_actions_normalized(obs, th.zeros(obs.shape[0], 2)).auxiliary_losses
    handle.remove()
    assert len(calls) == 2 and losses == {}


def test_esp_consistency_loss_decreases_when_trained(venv_obs) -> None:
    venv, obs = venv_obs
    obs = obs.float()
    policy = make_policy(ESPPolicy, venv, net_arch=[32, 32])
    before = _esp_loss(policy, obs).item()
    assert before > 0
    opt = th.optim.Adam(policy.parameters(), lr=3e-3)
    for step in range(40):
        opt.zero_grad()
        _esp_loss(policy, obs, seed=1000 + step).backward()
        opt.step()
    after = _esp_loss(policy, obs).item()  # the same transformations as `before`
    assert after < 0.5 * before


# ---------------------------------------------------------------- training and save/load
BASELINES = ("EGNNPolicy", "GNNPolicy", "ESPPolicy")


@pytest.mark.parametrize("name", BASELINES)
def test_trains_and_round_trips(name: str, tmp_path) -> None:
    cls = HEPNPPO.policy_aliases[name]
    venv = make_venv()
    kwargs = dict(net_arch=[32, 32]) if cls is ESPPolicy else dict(hidden_dim=16, message_dim=8)
    model = HEPNPPO(cls, venv, n_steps=8, n_epochs=2, seed=0, policy_kwargs=dict(layout=venv.layout, **kwargs))
    start = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(total_timesteps=2 * 8 * venv.num_envs)
    assert model._n_updates == 4
    assert any(not th.equal(p, q) for p, q in zip(start, model.policy.parameters()))
    assert all(th.isfinite(p).all() for p in model.policy.parameters())
    obs = venv.reset()
    actions, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "model.zip")
    loaded = HEPNPPO.load(tmp_path / "model.zip", device="cpu")
    assert type(loaded.policy) is cls
    for key, value in kwargs.items():
        assert getattr(loaded.policy, key) == value
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], actions)


def test_registry_and_bad_arguments(venv_obs) -> None:
    venv, _ = venv_obs
    assert {name: HEPNPPO.policy_aliases[name] for name in BASELINES} == {
        "EGNNPolicy": EGNNPolicy,
        "GNNPolicy": GNNPolicy,
        "ESPPolicy": ESPPolicy,
    }
    with pytest.raises(ValueError):
        make_policy(EGNNPolicy, venv, n_layers=0)
    with pytest.raises(ValueError):
        make_policy(ESPPolicy, venv, consistency_coef=-1.0)


# ---------------------------------------------------------------- max_neighbours
@pytest.mark.parametrize("algo", list(ALGOS))
def test_every_method_takes_nearest_neighbour_observations(algo: str) -> None:
    """With ``max_neighbours`` the observation's size does not grow with N, and every method
    trains on it, except GCS, which says why it cannot."""
    sizes = {n: make_vec_env("pursuit", 2, dict(n_agents=n, max_neighbours=2)).layout.actor.size for n in (4, 7)}
    assert sizes[4] == sizes[7]
    venv = make_vec_env("pursuit", 2, dict(n_agents=7, max_neighbours=2), seed=0)
    assert venv.layout.actor.slot_types == ("agent", "agent", "prey") and venv.layout.critic.n_slots == 7
    spec = ALGOS[algo]
    if algo == "gcs":
        with pytest.raises(ValueError, match="max_neighbours"):
            HEPNPPO(spec.policy, venv, n_steps=4, seed=0)
        return
    policy_kwargs = dict(layout=venv.layout, **spec.policy_fixed)
    if spec.off_policy:  # HEPNSAC: whole teams of 7 from the replay buffer, 2 updates
        model = spec.algorithm(
            spec.policy, venv, buffer_size=64, learning_starts=0, batch_size=2, train_freq=2, seed=0,
            policy_kwargs=policy_kwargs, **spec.fixed,
        )  # fmt: skip
        assert type(model.policy) is spec.policy_class and model.replay_buffer.team_size == 7
        assert all(getattr(model.policy, key) == value for key, value in spec.policy_fixed.items())
        model.learn(2 * 2 * venv.num_envs)
        assert model._n_updates == 2 and all(th.isfinite(p).all() for p in model.policy.parameters())
        return
    model = HEPNPPO(spec.policy, venv, n_steps=4, n_epochs=1, seed=0, policy_kwargs=policy_kwargs, **spec.fixed)
    assert all(getattr(model.policy, key) == value for key, value in spec.policy_fixed.items())
    model.learn(2 * 4 * venv.num_envs)
    assert model._n_updates == 2 and all(th.isfinite(p).all() for p in model.policy.parameters())

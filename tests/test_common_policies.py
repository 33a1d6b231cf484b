"""MAPPOPolicy (sb3_hepn.policies.base): the contract every policy of HEPNPPO keeps."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.utils import LinearSchedule

from envs.layout import ObservationLayout
from sb3_hepn.policies.mlp import MAPPOMlpPolicy
from sb3_hepn.ppo import HEPNPPO
from tests.mappo_helpers import LAYOUT, AuxPolicy, SharedPolicy, make_env

SPACES = (spaces.Box(-np.inf, np.inf, (LAYOUT.size,), np.float32), spaces.Box(-1.0, 1.0, (2,), np.float32))


def _policy(layout: ObservationLayout = LAYOUT, **kwargs) -> MAPPOMlpPolicy:
    obs_space = spaces.Box(-np.inf, np.inf, (layout.size,), np.float32)
    act_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
    return MAPPOMlpPolicy(obs_space, act_space, LinearSchedule(5e-4, 0.0, 1.0), layout=layout, net_arch=[32], **kwargs)


def test_layout_is_required_and_checked() -> None:
    obs_space = spaces.Box(-np.inf, np.inf, (LAYOUT.size,), np.float32)
    act_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
    with pytest.raises(ValueError, match="layout"):
        MAPPOMlpPolicy(obs_space, act_space, LinearSchedule(5e-4, 0.0, 1.0))
    with pytest.raises(ValueError, match="length"):
        MAPPOMlpPolicy(spaces.Box(-1, 1, (LAYOUT.size + 1,)), act_space, LinearSchedule(5e-4, 0.0, 1.0), layout=LAYOUT)
    with pytest.raises(ValueError, match="layout"):
        HEPNPPO("MlpPolicy", make_env())


def test_isotropic_state_independent_std() -> None:
    policy = _policy(log_std_init=-0.5)
    assert policy.log_std.shape == (1,)
    assert policy.log_std.item() == pytest.approx(-0.5)
    obs = th.randn(5, LAYOUT.size)
    with th.no_grad():
        policy.log_std.fill_(0.3)
    std = policy.get_distribution(obs).distribution.stddev
    assert std.shape == (5, 2)
    assert th.equal(std[:, 0], std[:, 1])
    th.testing.assert_close(std, th.full((5, 2), float(np.exp(0.3))))
    # entropy of an isotropic 2-D Gaussian: 2 * (0.5 + 0.5 log(2 pi) + log_std)
    _, _, entropy = policy.evaluate_actions(obs, th.zeros(5, 2))
    th.testing.assert_close(entropy, th.full((5,), 2 * (0.5 + 0.5 * np.log(2 * np.pi) + 0.3)))


@pytest.mark.parametrize("layout", [LAYOUT, ObservationLayout(actor=LAYOUT.actor)], ids=["centralised", "local-only"])
def test_actor_and_critic_read_only_their_part(layout: ObservationLayout) -> None:
    policy = _policy(layout)
    obs = th.randn(6, layout.size)
    actor_part = th.zeros(layout.size, dtype=th.bool)
    actor_part[layout.actor_slice] = True
    critic_part = th.zeros(layout.size, dtype=th.bool)
    critic_part[layout.critic_slice if layout.critic is not None else layout.actor_slice] = True
    with th.no_grad():
        mean = policy.get_distribution(obs).distribution.mean
        value = policy.predict_values(obs)
        other = obs.clone()
        other[:, ~actor_part] += 10 * th.randn(6, int((~actor_part).sum()))
        assert th.equal(policy.get_distribution(other).distribution.mean, mean)
        other = obs.clone()
        other[:, ~critic_part] += 10 * th.randn(6, int((~critic_part).sum()))
        assert th.equal(policy.predict_values(other), value)
        # and both do read their own part (a random change: the input LayerNorm removes a shift)
        other = obs.clone()
        other[:, actor_part] += th.randn(6, int(actor_part.sum()))
        assert not th.allclose(policy.get_distribution(other).distribution.mean, mean)
        other = obs.clone()
        other[:, critic_part] += th.randn(6, int(critic_part.sum()))
        assert not th.allclose(policy.predict_values(other), value)


def test_no_shared_parameters_and_two_optimizers() -> None:
    policy = _policy()
    actor = {id(p) for p in policy.actor_parameters()}
    critic = {id(p) for p in policy.critic_parameters()}
    assert not actor & critic
    assert actor | critic == {id(p) for p in policy.parameters()}
    assert id(policy.log_std) in actor
    assert {id(p) for g in policy.optimizer.param_groups for p in g["params"]} == actor
    assert {id(p) for g in policy.critic_optimizer.param_groups for p in g["params"]} == critic
    for opt in (policy.optimizer, policy.critic_optimizer):
        assert opt.defaults["eps"] == 1e-8 and opt.defaults["weight_decay"] == 0.0
    with pytest.raises(ValueError, match="share"):
        SharedPolicy(*SPACES, LinearSchedule(1e-3, 0, 1), layout=LAYOUT)


def test_all_paths_agree_and_values_are_denormalised() -> None:
    policy = _policy()
    policy.value_norm.update(th.tensor([-900.0, -1100.0, -1000.0, -1300.0]))
    mean, std = policy.value_norm.mean_std()
    obs = th.randn(7, LAYOUT.size)
    with th.no_grad():
        raw = policy.critic(obs[:, LAYOUT.critic_slice])
        expected = raw.double() * std + mean
        actions, values, log_prob = policy(obs, deterministic=True)
        th.testing.assert_close(values.double(), expected, rtol=1e-6, atol=1e-3)
        assert th.equal(policy.predict_values(obs), values)
        ev_values, ev_log_prob, _ = policy.evaluate_actions(obs, actions)
        assert th.equal(ev_values, values)
        th.testing.assert_close(ev_log_prob, log_prob)
        evaluation = policy.evaluate_actions_normalized(obs, actions)
        assert th.equal(evaluation.values, raw)
        assert th.equal(evaluation.mean_actions, actions) and evaluation.auxiliary_losses == {}
        assert th.equal(policy.get_distribution(obs).distribution.mean, actions)
        assert th.equal(policy._predict(obs, deterministic=True), actions)


def test_auxiliary_loss_contract() -> None:
    policy = AuxPolicy(*SPACES, LinearSchedule(1e-3, 0, 1), layout=LAYOUT)
    obs = th.randn(4, LAYOUT.size)
    losses = policy.evaluate_actions_normalized(obs, th.zeros(4, 2)).auxiliary_losses
    actor_x0, critic_x0 = obs[:, LAYOUT.actor_slice][:, 0], obs[:, LAYOUT.critic_slice][:, 0]
    expected = (actor_x0**2).mean() * 5.0 + (critic_x0**2).mean() * 5.0  # sum(aux ** 2) = 1 + 4
    assert set(losses) == {"partition_loss"}  # the actor's and the critic's, summed by name
    th.testing.assert_close(losses["partition_loss"], expected)
    # a module without forward_with_losses contributes nothing, and the policy keeps no state of the pass
    mlp = _policy()
    assert mlp.evaluate_actions_normalized(obs, th.zeros(4, 2)).auxiliary_losses == {}
    assert not any(name.startswith("last_") for name in vars(mlp))

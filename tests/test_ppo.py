"""HEPNPPO: Table 1 defaults, the update, both learning rates, chunking, save/load and learning."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.utils import LinearSchedule

from sb3_hepn.policies.base import MAPPOPolicy
from sb3_hepn.policies.mlp import MAPPOMlpPolicy
from sb3_hepn.ppo import HEPNPPO
from tests.mappo_helpers import LAYOUT, AuxPolicy, OtherAuxPolicy, PointEnv, collect, make_env, make_model, params


def test_table1_defaults_and_aliases() -> None:
    model = make_model(n_steps=8)
    assert (model.n_epochs, model.batch_size, model.gamma, model.gae_lambda) == (5, None, 0.99, 0.95)
    assert (model.clip_range(1.0), model.clip_range_vf(1.0), model.ent_coef, model.vf_coef) == (0.2, 0.2, 0.01, 1.0)
    assert (model.huber_delta, model.max_grad_norm, model.critic_max_grad_norm) == (10.0, 10.0, 10.0)
    assert model.partition_coef == 1.0 and model.gradient_chunk_size is None
    for schedule in (model.lr_schedule, model.critic_lr_schedule):
        assert (schedule(1.0), schedule(0.5), schedule(0.0)) == pytest.approx((5e-4, 2.5e-4, 0.0))
    assert HEPNPPO.policy_aliases["MlpPolicy"] is MAPPOMlpPolicy
    with pytest.raises(TypeError):
        HEPNPPO(ActorCriticPolicy, make_env())
    with pytest.raises(ValueError, match="critic_learning_rate"):
        make_model(policy_kwargs={"critic_lr_schedule": LinearSchedule(1e-3, 0, 1)})


def test_train_logs_every_key() -> None:
    model = make_model(policy=AuxPolicy)
    collect(model)
    model.train()
    logged = model.logger.name_to_value
    for key in (
        "train/partition_loss",
        "train/value_loss",
        "train/policy_gradient_loss",
        "train/entropy_loss",
        "train/approx_kl",
        "train/clip_fraction",
        "train/explained_variance",
        "train/actor_learning_rate",
        "train/critic_learning_rate",
        "train/std",
    ):
        assert key in logged and np.isfinite(logged[key]), key
    assert logged["train/partition_loss"] > 0
    assert logged["train/std"] != pytest.approx(np.exp(-0.5), abs=1e-7)  # log_std was trained


def test_without_value_norm(tmp_path) -> None:
    model = make_model(policy_kwargs={"use_value_norm": False})
    assert model.policy.value_norm is None
    obs = th.randn(3, LAYOUT.size)
    with th.no_grad():
        assert th.equal(model.policy.predict_values(obs), model.policy.critic(obs[:, LAYOUT.critic_slice]))
    model.learn(2 * 16 * 4)
    model.save(tmp_path / "model.zip")
    loaded = HEPNPPO.load(tmp_path / "model.zip", env=model.get_env())
    assert loaded.policy.value_norm is None
    with th.no_grad():
        assert th.equal(loaded.policy.predict_values(obs), model.policy.predict_values(obs))


def test_both_learning_rates_decay_linearly() -> None:
    class RecordLR(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.seen: list[tuple[int, float, float]] = []

        def _on_rollout_start(self) -> None:  # right after the previous train()
            policy = self.model.policy
            actor_lr = policy.optimizer.param_groups[0]["lr"]
            critic_lr = policy.critic_optimizer.param_groups[0]["lr"]
            self.seen.append((self.model.num_timesteps, actor_lr, critic_lr))

        def _on_step(self) -> bool:
            return True

    model = make_model(
        n_steps=8, learning_rate=LinearSchedule(1e-3, 0.0, 1.0), critic_learning_rate=LinearSchedule(3e-3, 0.0, 1.0)
    )
    total = 5 * 8 * 4
    callback = RecordLR()
    model.learn(total, callback=callback)
    assert len(callback.seen) == 5
    for steps, actor_lr, critic_lr in callback.seen[1:]:
        progress = 1.0 - steps / total
        assert actor_lr == pytest.approx(1e-3 * progress, abs=1e-12)
        assert critic_lr == pytest.approx(3e-3 * progress, abs=1e-12)
    assert model.policy.optimizer.param_groups[0]["lr"] == pytest.approx(0.0)  # last update at progress 0


@pytest.mark.parametrize("policy, batch_size", [(MAPPOMlpPolicy, None), (AuxPolicy, None), (MAPPOMlpPolicy, 32)])
def test_gradient_chunking_is_exact(policy: type[MAPPOPolicy], batch_size: int | None) -> None:
    model = make_model(policy=policy, batch_size=batch_size)  # 16 x 4 = 64 rows
    collect(model)
    chunked = make_model(policy=policy, batch_size=batch_size, gradient_chunk_size=7)
    chunked.policy.load_state_dict(model.policy.state_dict())
    chunked.rollout_buffer = copy.deepcopy(model.rollout_buffer)
    chunked.set_logger(Logger(folder=None, output_formats=[]))
    for m in (model, chunked):
        np.random.seed(3)  # same minibatch permutations
        m.train()
    reference, result = params(model.policy), params(chunked.policy)
    moved = max(float((reference[k] - v).abs().max()) for k, v in params(make_model(policy=policy).policy).items())
    assert moved > 1e-3  # train() did change the parameters
    for key, value in reference.items():
        th.testing.assert_close(result[key], value, rtol=0, atol=1e-6, msg=key)
    for key in ("train/value_loss", "train/policy_gradient_loss", "train/partition_loss", "train/approx_kl"):
        assert chunked.logger.name_to_value[key] == pytest.approx(model.logger.name_to_value[key], rel=1e-5, abs=1e-7)


@pytest.mark.parametrize("policy", [AuxPolicy, OtherAuxPolicy])
@pytest.mark.parametrize("partition_coef", [0.0, 1.0])
def test_auxiliary_loss_enters_the_gradient(policy: type[AuxPolicy], partition_coef: float) -> None:
    model = make_model(policy=policy, partition_coef=partition_coef)
    before = params(model.policy)
    collect(model)
    model.train()
    after = params(model.policy)
    logged = model.logger.name_to_value
    assert logged[f"train/{policy.aux_name}"] > 0
    assert ("train/partition_loss" in logged) == (policy.aux_name == "partition_loss")
    for key in ("actor.aux", "critic.aux"):
        if partition_coef == 0.0 and policy.aux_name == "partition_loss":
            assert th.equal(after[key], before[key]), key
        else:
            # Adam moves each entry by about lr per step, towards zero
            assert th.all(after[key].abs() < before[key].abs() - 1e-3), key


def test_value_loss_uses_normalised_targets() -> None:
    """Returns near -1e3 per step: the critic is fit in ValueNorm's units, not in reward units."""
    model = make_model(make_env(reward_scale=1e3))
    collect(model)
    model.train()
    logged = model.logger.name_to_value
    mean, std = model.policy.value_norm.mean_std()
    returns = model.rollout_buffer.returns
    assert mean == pytest.approx(returns.mean(), rel=1e-4) and std == pytest.approx(returns.std(), rel=1e-3)
    assert std > 100
    assert logged["train/value_loss"] < 5.0  # raw errors of ~1e3 would give a Huber loss of ~1e4


def test_actor_and_critic_gradients_are_clipped_separately() -> None:
    """A huge critic loss must not shrink the actor's update (it would under a global clip)."""
    results = []
    for vf_coef in (1.0, 1e4):
        model = make_model(vf_coef=vf_coef, max_grad_norm=0.5)
        collect(model)
        np.random.seed(0)
        model.train()
        results.append(params(model.policy))
    for key in results[0]:
        if key.startswith("actor.") or key == "log_std":
            assert th.equal(results[0][key], results[1][key]), key
    assert any(not th.equal(results[0][k], results[1][k]) for k in results[0] if k.startswith("critic."))


def test_save_load_restores_everything(tmp_path) -> None:
    env = make_env()
    model = make_model(env, policy=AuxPolicy, learning_rate=1e-3, critic_learning_rate=2e-3)
    model.learn(3 * 16 * 4)
    path = tmp_path / "model.zip"
    model.save(path)
    loaded = HEPNPPO.load(path, env=env)
    assert type(loaded.policy) is AuxPolicy and loaded.policy.layout == LAYOUT
    obs = th.as_tensor(np.stack([PointEnv().reset(seed=s)[0] for s in range(9)]))
    actions, _ = model.predict(obs.numpy(), deterministic=True)
    loaded_actions, _ = loaded.predict(obs.numpy(), deterministic=True)
    np.testing.assert_array_equal(loaded_actions, actions)
    with th.no_grad():
        assert th.equal(loaded.policy.predict_values(obs), model.policy.predict_values(obs))
    for name in ("running_mean", "running_mean_sq", "debiasing_term"):
        assert th.equal(getattr(loaded.policy.value_norm, name), getattr(model.policy.value_norm, name))
    assert float(model.policy.value_norm.debiasing_term) > 0
    for opt_name in ("optimizer", "critic_optimizer"):
        saved, restored = getattr(model.policy, opt_name).state_dict(), getattr(loaded.policy, opt_name).state_dict()
        assert saved["state"], opt_name  # Adam has moments after training
        assert saved["param_groups"] == restored["param_groups"]
        assert saved["state"].keys() == restored["state"].keys()
        for idx, state in saved["state"].items():
            for key, value in state.items():
                assert th.equal(restored["state"][idx][key], value), (opt_name, idx, key)
    assert loaded.critic_learning_rate == 2e-3 and loaded.critic_lr_schedule(0.5) == 2e-3
    # the safe path (tensors only) restores the same policy and optimizer states
    fresh = make_model(env, policy=AuxPolicy, learning_rate=1e-3, critic_learning_rate=2e-3, seed=1)
    fresh.set_parameters(str(path), exact_match=True)
    np.testing.assert_array_equal(fresh.predict(obs.numpy(), deterministic=True)[0], actions)
    assert th.equal(fresh.policy.value_norm.running_mean, model.policy.value_norm.running_mean)
    critic_state = model.policy.critic_optimizer.state_dict()["state"]
    assert fresh.policy.critic_optimizer.state_dict()["state"].keys() == critic_state.keys()
    # the policy alone (BasePolicy.save / load) rebuilds from _get_constructor_parameters
    model.policy.save(tmp_path / "policy.pth")
    policy = AuxPolicy.load(tmp_path / "policy.pth")
    assert policy.layout == LAYOUT and policy.log_std_init == -0.5
    np.testing.assert_array_equal(policy.predict(obs.numpy(), deterministic=True)[0], actions)
    # training goes on
    before = params(loaded.policy)
    loaded.learn(2 * 16 * 4, reset_num_timesteps=False)
    assert loaded.num_timesteps == 5 * 16 * 4
    assert any(not th.equal(before[k], v) for k, v in params(loaded.policy).items())


def test_learns_point_env() -> None:
    env = make_env(8)
    model = make_model(env, n_steps=20, learning_rate=1e-3, critic_learning_rate=1e-3)

    def mean_distance(m: HEPNPPO) -> float:
        rng = np.random.default_rng(1)
        pos = rng.uniform(-2, 2, size=(64, 2))
        for _ in range(15):
            obs = 0.1 * rng.normal(size=(64, LAYOUT.size)).astype(np.float32)
            obs[:, 0:2] = pos
            obs[:, LAYOUT.critic_slice.start : LAYOUT.critic_slice.start + 2] = pos
            obs[:, 2:4] = 0
            obs[:, LAYOUT.critic_slice.start + 2 : LAYOUT.critic_slice.start + 4] = 0
            action, _ = m.predict(obs, deterministic=True)
            pos = pos + 0.2 * action
        return float(np.linalg.norm(pos, axis=1).mean())

    start = mean_distance(model)
    model.learn(25 * 20 * 8)
    assert mean_distance(model) < 0.5 * start


# ---------------------------------------------------------------------- real task
def test_learns_rendezvous() -> None:
    from sb3_hepn.common.vec_env import make_vec_env

    kwargs = dict(n_agents=4, visual_range=10.0, max_cycles=50)

    def team_return(model: HEPNPPO | None, n_copies: int = 8) -> float:
        venv = make_vec_env("rendezvous", n_envs=n_copies, env_kwargs=kwargs, seed=100)
        obs, total, rng = venv.reset(), np.zeros(n_copies), np.random.default_rng(0)
        for _ in range(kwargs["max_cycles"]):
            if model is None:
                action = rng.uniform(-1, 1, size=(venv.num_envs, 2)).astype(np.float32)
            else:
                action, _ = model.predict(obs, deterministic=True)
            obs, reward, _, _ = venv.step(action)
            total += reward.reshape(n_copies, 4).mean(axis=1)
        return float(total.mean())

    venv = make_vec_env("rendezvous", n_envs=4, env_kwargs=kwargs, seed=0)
    model = HEPNPPO("MlpPolicy", venv, n_steps=50, policy_kwargs=dict(layout=venv.layout), seed=0)
    random_return, initial_return = team_return(None), team_return(model)
    model.learn(32_000)  # agent-steps
    trained = team_return(model)
    assert trained > 0.5 * random_return, (trained, random_return)
    assert trained > initial_return + 100, (trained, initial_return)


def test_loss_is_the_sum_of_its_terms_with_the_weights_of_loss_weights() -> None:
    model = make_model(policy=OtherAuxPolicy, ent_coef=0.3, vf_coef=0.7, partition_coef=5.0)
    collect(model)
    weights = model.loss_weights()
    assert dict(weights.auxiliary) == {"partition_loss": 5.0, "consistency_loss": OtherAuxPolicy.aux_weight}
    assert (weights.ent_coef, weights.vf_coef, weights.imitation_coef) == (0.3, 0.7, 0.0)
    batch = next(model.rollout_buffer.get(None))
    losses = model.chunk_losses(batch, slice(0, 40), batch.advantages, weights, 0.2, 0.2, None)
    expected = (
        losses["policy_gradient_loss"]
        + 0.3 * losses["entropy_loss"]
        + 0.7 * losses["value_loss"]
        + OtherAuxPolicy.aux_weight * losses["consistency_loss"]
    )
    th.testing.assert_close(losses["loss"], expected)
    # one home, frozen: neither a weight nor the auxiliary table can be changed in place
    with pytest.raises(dataclasses.FrozenInstanceError):
        weights.vf_coef = 1.0  # type: ignore[misc]
    with pytest.raises(TypeError):
        weights.auxiliary["partition_loss"] = 0.0  # type: ignore[index]
    # a loss the weights do not name is an error that names it, not a silent weight of 1
    unnamed = dataclasses.replace(weights, auxiliary={"partition_loss": 5.0})
    with pytest.raises(KeyError, match="consistency_loss"):
        model.chunk_losses(batch, slice(0, 40), batch.advantages, unnamed, 0.2, 0.2, None)


def test_the_policy_keeps_no_state_of_a_forward_pass() -> None:
    model = make_model(policy=AuxPolicy)
    collect(model)
    model.train()
    state = vars(model.policy)
    assert not [name for name in state if name.startswith("last_")]
    assert not [name for module in model.policy.modules() for name in vars(module) if name.startswith("last_")]

"""SB3 conventions: layout from the VecEnv, team-aware evaluation, loading, VecNormalize, local acting."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy as sb3_evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor, VecNormalize

from envs import make_parallel_env
from sb3_hepn import HEPNPPO, EvalCallback, evaluate_policy, make_vec_env
from sb3_hepn.common.callbacks import RolloutProgressBar
from tests.mappo_helpers import LAYOUT, PointEnv

SMALL = dict(hidden_dim=8, message_dim=4)
ENV = dict(n_agents=3, max_cycles=12)


def _venv(copies: int = 2, seed: int = 0, **env):
    return make_vec_env("rendezvous", copies, {**ENV, **env}, seed=seed)


def _model(venv, policy: str = "HEPNPolicy", **kwargs) -> HEPNPPO:
    policy_kwargs = dict(SMALL) if policy != "MlpPolicy" else dict(net_arch=[8])
    return HEPNPPO(policy, venv, n_steps=8, seed=0, policy_kwargs=policy_kwargs, **kwargs)


class _Toward:
    """A scripted model: every agent moves at 0.7 of full speed along its ego velocity's sign (deterministic)."""

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        return 0.7 * np.sign(obs[:, 2:4] + 1e-3), None


def test_layout_comes_from_the_vec_env() -> None:
    venv = _venv()
    model = _model(venv)
    assert model.policy.layout == venv.layout and model.policy_kwargs["layout"] == venv.layout
    explicit = type(venv.layout)(actor=venv.layout.actor, critic=venv.layout.critic)
    model = HEPNPPO("HEPNPolicy", venv, n_steps=8, policy_kwargs=dict(layout=explicit, **SMALL))
    assert model.policy.layout is explicit  # an explicit layout wins
    with pytest.raises(ValueError, match="layout"):
        HEPNPPO("MlpPolicy", DummyVecEnv([PointEnv]), n_steps=8)  # a VecEnv without one


def test_evaluate_policy_counts_team_episodes() -> None:
    venv = _venv(copies=2)
    returns, lengths = evaluate_policy(_Toward(), venv, n_eval_episodes=5, return_episode_rewards=True)
    assert len(returns) == len(lengths) == 5 and set(lengths) == {ENV["max_cycles"]}
    # the same team returns by hand: copy k's teams, each the sum over steps of the agents' mean reward
    venv = _venv(copies=2)
    obs, by_copy, totals = venv.reset(), [[], []], np.zeros(2)
    for _ in range(3 * ENV["max_cycles"]):
        obs, rewards, dones, _ = venv.step(_Toward().predict(obs)[0])
        totals += rewards.reshape(2, 3).mean(1)
        for k in np.flatnonzero(dones.reshape(2, 3).any(1)):
            by_copy[k].append(totals[k])
            totals[k] = 0.0
    expected = sorted(by_copy[0][:2] + by_copy[1][:3])  # 5 episodes over 2 copies: 2 and 3
    np.testing.assert_allclose(sorted(returns), expected, rtol=1e-5)
    mean, std = evaluate_policy(_Toward(), _venv(copies=2), n_eval_episodes=5)
    assert mean == pytest.approx(np.mean(expected), rel=1e-5) and std == pytest.approx(np.std(expected), rel=1e-4)
    with pytest.raises(AssertionError, match="threshold"):
        evaluate_policy(_Toward(), _venv(copies=2), n_eval_episodes=2, reward_threshold=0.0)


def test_sb3s_own_evaluation_and_vec_monitor_warn() -> None:
    venv = _venv(copies=1)
    with pytest.warns(UserWarning, match="sb3_hepn.evaluate_policy"):
        rows, _ = sb3_evaluate_policy(_Toward(), venv, n_eval_episodes=3, return_episode_rewards=True)
    assert len(rows) == 3  # SB3 took 3 agent rows of ONE team episode for 3 episodes
    with pytest.warns(UserWarning, match="count every agent as an episode"):
        VecMonitor(_venv())


def test_evaluate_policy_falls_back_to_sb3_for_other_vec_envs() -> None:
    env = DummyVecEnv([PointEnv])
    model = HEPNPPO("MlpPolicy", env, n_steps=8, policy_kwargs=dict(layout=LAYOUT, net_arch=[8]))
    with pytest.warns(UserWarning, match="Monitor"):
        rewards, lengths = evaluate_policy(model, env, n_eval_episodes=2, return_episode_rewards=True)
    assert len(rewards) == 2


def test_eval_callback_logs_team_episodes(tmp_path) -> None:
    venv = _venv(copies=2)
    callback = EvalCallback(
        _venv(copies=2, seed=7),
        n_eval_episodes=3,
        eval_freq=8,
        log_path=str(tmp_path),
        best_model_save_path=str(tmp_path),
        verbose=0,
    )
    model = _model(venv)
    model.learn(2 * 8 * venv.num_envs, callback=callback)
    results = np.load(tmp_path / "evaluations.npz")
    assert results["results"].shape == (2, 3) and results["ep_lengths"].shape == (2, 3)  # 3 team episodes each
    assert (results["ep_lengths"] == ENV["max_cycles"]).all()
    assert (tmp_path / "best_model.zip").exists() and callback.last_mean_reward == pytest.approx(
        results["results"][-1].mean()
    )


def test_stock_ppo_refuses_hepn_policies_with_a_clear_message(tmp_path) -> None:
    venv = _venv()
    _model(venv).save(tmp_path / "hepn.zip")
    with pytest.raises(TypeError, match=r"HEPNPPO\.load"):
        PPO.load(tmp_path / "hepn.zip", env=venv)
    with pytest.raises(TypeError, match="HEPNPPO"):
        PPO(type(_model(venv).policy), venv)


def test_vec_normalize_is_refused_for_symmetric_policies() -> None:
    for policy in ("HEPNPolicy", "EGNNPolicy", "ESPPolicy"):
        with pytest.raises(ValueError, match="VecNormalize"):
            _model(VecNormalize(_venv()), policy) if policy != "ESPPolicy" else HEPNPPO(
                policy, VecNormalize(_venv()), n_steps=8, policy_kwargs=dict(net_arch=[8])
            )
    # rewards only: fine; the observations reach the policy as the env gives them
    venv = VecNormalize(_venv(), norm_obs=False)
    model = _model(venv)
    assert model.policy.layout == venv.layout and model.get_vec_normalize_env() is venv
    obs = venv.reset()
    np.testing.assert_array_equal(obs, _venv().reset())
    actions = _check_actions(model, obs)
    np.testing.assert_allclose(model.policy.predict_local(obs[:, venv.layout.actor_slice]), actions, atol=1e-6)
    _, rewards, _, _ = venv.step(actions)
    scaled = venv.get_original_reward() / np.sqrt(venv.ret_rms.var + venv.epsilon)
    np.testing.assert_allclose(rewards, np.clip(scaled, -venv.clip_reward, venv.clip_reward), rtol=1e-5)
    # the MLP is not equivariant anyway: it acts on the normalised observations
    venv = VecNormalize(_venv())
    model = _model(venv, "MlpPolicy")
    assert model.get_vec_normalize_env() is venv
    obs = venv.reset()
    assert not np.allclose(obs, venv.get_original_obs())
    _check_actions(model, obs)


def _check_actions(model: HEPNPPO, obs: np.ndarray) -> np.ndarray:
    """The model's deterministic actions for ``obs``: one finite pair per row inside the action box,
    the policy's Gaussian means clipped; the critic's values one finite number per row."""
    actions, _ = model.predict(obs, deterministic=True)
    low, high = model.action_space.low, model.action_space.high
    assert actions.shape == (len(obs), 2) and np.isfinite(actions).all()
    assert (low <= actions).all() and (actions <= high).all()
    with th.no_grad():
        rows = model.policy.obs_to_tensor(obs)[0]
        means = model.policy.get_distribution(rows).distribution.mean.numpy()
        values = model.policy.predict_values(rows)
    np.testing.assert_allclose(actions, np.clip(means, low, high), atol=1e-6)
    assert values.shape == (len(obs), 1) and th.isfinite(values).all()
    return actions


def test_predict_local_acts_from_plain_pettingzoo_observations() -> None:
    venv = _venv()
    model = _model(venv)
    obs = venv.reset()
    full, _ = model.predict(obs, deterministic=True)
    local = model.policy.predict_local(obs[:, venv.layout.actor_slice])
    np.testing.assert_allclose(local, full, atol=1e-6)
    env = make_parallel_env("rendezvous", **ENV)  # plain PettingZoo: local rows only
    observations, _ = env.reset(seed=3)
    actions = model.policy.predict_local(observations)
    assert set(actions) == set(env.agents) and all(a.shape == (2,) for a in actions.values())
    env.step(actions)
    single = model.policy.predict_local(observations["agent_0"])
    np.testing.assert_allclose(single, actions["agent_0"], atol=1e-6)
    sampled = model.policy.predict_local(observations, deterministic=False)
    assert any(not np.allclose(sampled[a], actions[a]) for a in actions)
    with pytest.raises(ValueError, match="local rows"):
        model.policy.predict_local(obs)  # full rows are not local rows


def test_progress_bar_counts_to_whole_rollouts() -> None:
    venv = _venv()
    model = _model(venv)
    bar = RolloutProgressBar()
    bar.init_callback(model)
    bar.locals = {"total_timesteps": 100}
    bar._on_training_start()
    rollout = 8 * venv.num_envs
    assert bar.pbar.total == 3 * rollout == 144  # 100 agent-steps take 3 rollouts of 48
    bar._on_training_end()
    model.learn(100, progress_bar=True)
    assert model.num_timesteps == 144


def test_an_interrupted_learn_closes_its_progress_bar(monkeypatch) -> None:
    bars = []
    start = RolloutProgressBar._on_training_start

    def record(self) -> None:
        start(self)
        bars.append(self.pbar)

    monkeypatch.setattr(RolloutProgressBar, "_on_training_start", record)

    class Interrupt(BaseCallback):
        def _on_step(self) -> bool:
            if self.n_calls == 3:
                raise KeyboardInterrupt
            return True

    model = _model(_venv())
    with pytest.raises(KeyboardInterrupt):
        model.learn(1000, callback=Interrupt(), progress_bar=True)
    assert len(bars) == 1 and bars[0].disable  # tqdm's mark of a closed bar
    assert getattr(model, "_progress_bar", None) is None
    assert "_progress_bar" in model._excluded_save_params()

"""The team critic (one graph per team state) and HEPNPPO's deferred, batched rollout values.

Both are speed-ups that must not change the numbers: the team path must give every agent the
value that its own row gives, a wrong row order must be an error, and the deferred rollout
must fill the buffer exactly as SB3's step-by-step loop does.
"""

import copy
from collections import deque

import numpy as np
import pytest
import torch
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm

from envs import TASKS
from sb3_hepn import HEPNPPO, make_vec_env
from sb3_hepn.common.symmetry import random_orthogonal, transform_observation
from sb3_hepn.policies.team_critic import TeamCritic, check_team_rows
from sb3_hepn.ppo.buffers import whole_teams

GRAPH_POLICIES = ["HEPNPolicy", "EGNNPolicy", "GNNPolicy"]

SMALL = dict(hidden_dim=16, message_dim=8)


def _venv(task, n_agents=4, copies=3, **env_kwargs):
    return make_vec_env(task, copies, dict(n_agents=n_agents, **env_kwargs), seed=0)


def _rows(venv, steps=4, seed=0):
    rng = np.random.default_rng(seed)
    obs = venv.reset()
    for _ in range(steps):
        obs, *_ = venv.step(rng.uniform(-1, 1, (venv.num_envs, 2)).astype(np.float32))
    return torch.as_tensor(obs)


def _model(venv, policy, **kwargs):
    sizes = SMALL if policy in GRAPH_POLICIES else dict(net_arch=[16])
    model = HEPNPPO(policy, venv, n_steps=8, seed=0, policy_kwargs=dict(layout=venv.layout, **sizes), **kwargs)
    with torch.no_grad():  # untrained critics are almost constant: make the values differ
        for p in model.policy.critic.parameters():
            p.normal_(0.0, 0.5)
    return model


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("policy", GRAPH_POLICIES)
def test_team_values_equal_row_values(task, policy) -> None:
    venv = _venv(task)
    model = _model(venv, policy)
    assert isinstance(model.policy.critic, TeamCritic) and model.policy.critic_team_size == 4
    obs = _rows(venv)
    with torch.no_grad():
        by_row = model.policy.predict_values(obs)
        by_team = model.policy.predict_values(obs, team_size=4)
    assert by_row.std() > 1e-2  # the agents' values really differ
    torch.testing.assert_close(by_team, by_row, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("policy", GRAPH_POLICIES)
def test_team_gradients_equal_row_gradients(policy) -> None:
    venv = _venv("resource_collection")
    model = _model(venv, policy)
    model.policy.double()  # float64: random critics are saturated and amplify rounding
    obs = _rows(venv).double()
    grads = []
    for team_size in (None, 4):
        model.policy.critic.zero_grad()
        critic = model.policy.critic
        values, losses = critic.forward_with_losses(obs[:, venv.layout.critic_slice], team_size)  # SB3: float32
        loss = (values.flatten() * torch.linspace(-1, 1, len(obs)).double()).sum()
        aux = losses.get("partition_loss")
        assert (aux is not None) == (policy == "HEPNPolicy")
        (loss if aux is None else loss + aux).backward()
        grads.append({n: p.grad.clone() for n, p in model.policy.critic.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys() and grads[0]
    for name, grad in grads[0].items():
        assert (grads[1][name] - grad).norm() <= 1e-5 * grad.norm() + 1e-12, name  # rows are float32 data


@pytest.mark.parametrize("policy", ["HEPNPolicy", "EGNNPolicy"])
def test_team_values_are_invariant(policy) -> None:
    """Rotating/reflecting and translating the whole state leaves every agent's team value unchanged."""
    venv = _venv("pursuit")
    model = _model(venv, policy)
    obs = _rows(venv)
    q = random_orthogonal(1, generator=torch.Generator().manual_seed(1)).expand(len(obs), 2, 2)
    t = torch.tensor([[0.7, -1.3]]).expand(len(obs), 2)
    moved = transform_observation(obs, venv.layout, q, t)
    with torch.no_grad():
        torch.testing.assert_close(
            model.policy.predict_values(moved, team_size=4),
            model.policy.predict_values(obs, team_size=4),
            rtol=1e-4,
            atol=1e-5,
        )


def test_wrong_row_order_is_an_error() -> None:
    venv = _venv("rendezvous")
    model = _model(venv, "HEPNPolicy")
    obs = _rows(venv)
    layout = venv.layout.critic
    part = obs[:, venv.layout.critic_slice]
    check_team_rows(part, layout, 4)  # the VecEnv's order passes
    swapped = part[[0, 2, 1, *range(3, len(part))]]
    with pytest.raises(ValueError, match="not grouped by team"):
        check_team_rows(swapped, layout, 4)
    # rows [1, 0, 2, 3] are agent 1's view in its own node order [1, 0, 2, 3]: valid, and exact
    order = [1, 0, *range(2, len(part))]
    with torch.no_grad():
        torch.testing.assert_close(
            model.policy.predict_values(obs[order], 4), model.policy.predict_values(obs)[order], rtol=1e-4, atol=1e-5
        )
    with pytest.raises(ValueError, match="whole teams"):
        check_team_rows(part[:-1], layout, 4)
    with pytest.raises(ValueError, match="team_size=3"):
        check_team_rows(part[:9], layout, 3)
    with pytest.raises(ValueError, match="not grouped by team"):
        model.policy.predict_values(obs[torch.randperm(len(obs), generator=torch.Generator().manual_seed(0))], 4)
    mlp = HEPNPPO("MlpPolicy", venv, n_steps=8, seed=0, policy_kwargs=dict(layout=venv.layout))
    assert mlp.policy.critic_team_size is None
    with pytest.raises(ValueError, match="rows one by one"):
        mlp.policy.predict_values(obs, team_size=4)


def test_team_critic_can_be_switched_off() -> None:
    venv = _venv("rendezvous")
    for policy in GRAPH_POLICIES:
        model = HEPNPPO(policy, venv, n_steps=8, policy_kwargs=dict(layout=venv.layout, team_critic=False, **SMALL))
        assert model.policy.critic_team_size is None and not isinstance(model.policy.critic, TeamCritic)
        assert model._team_size() is None


@pytest.mark.filterwarnings("ignore:batch_size=10 does not divide")
def test_minibatches_hold_whole_shuffled_teams() -> None:
    venv = _venv("rendezvous", copies=2)
    model = _model(venv, "HEPNPolicy", batch_size=10)  # rounded down to 2 teams of 4
    model.set_logger(Logger(folder=None, output_formats=[]))
    _start(model, venv)
    model.collect_rollouts(venv, _NoCallback(), model.rollout_buffer, model.n_steps)
    batches = list(model.rollout_buffer.get(whole_teams(10, 4), team_size=4))
    assert [len(b.observations) for b in batches] == [8] * 8  # 8 steps x 2 copies = 16 teams, 2 per batch
    seen = torch.cat([b.observations for b in batches])
    everything = torch.as_tensor(model.rollout_buffer.observations).flatten(0, 1)  # (step, row) -> rows
    assert len(seen) == len(everything)
    assert torch.equal(seen.unique(dim=0), everything.unique(dim=0))  # every row exactly once
    for b in batches:
        check_team_rows(b.observations[:, venv.layout.critic_slice], venv.layout.critic, 4)
    model.train()  # one epoch over team minibatches runs


def _start(model, venv) -> None:
    """What ``learn()`` sets up before the first rollout, with seeded env copies."""
    model.ep_info_buffer, model.ep_success_buffer = deque(maxlen=100), deque(maxlen=100)
    venv.seed(0)
    model._last_obs, model._last_episode_starts = venv.reset(), np.ones(venv.num_envs, dtype=bool)


class _NoCallback:
    def on_rollout_start(self):
        pass

    def update_locals(self, _):
        pass

    def on_step(self):
        return True

    def on_rollout_end(self):
        pass


@pytest.mark.parametrize("policy", ["HEPNPolicy", "MlpPolicy"])
def test_deferred_rollout_equals_sb3_rollout(policy) -> None:
    """Same seeds, same actions: HEPNPPO's batched values, bootstraps, returns and advantages
    match SB3's step-by-step loop, including truncations (episodes of 5 steps, rollouts of 8)."""
    results = []
    for collect in (HEPNPPO.collect_rollouts, OnPolicyAlgorithm.collect_rollouts):
        venv = _venv("pursuit", copies=2, max_cycles=5)
        model = _model(venv, policy)
        model.set_logger(Logger(folder=None, output_formats=[]))
        _start(model, venv)
        torch.manual_seed(0)
        assert collect(model, venv, _NoCallback(), model.rollout_buffer, model.n_steps)
        results.append(copy.deepcopy(model.rollout_buffer))
    ours, sb3 = results
    np.testing.assert_array_equal(ours.observations, sb3.observations)
    np.testing.assert_array_equal(ours.actions, sb3.actions)
    np.testing.assert_array_equal(ours.log_probs, sb3.log_probs)
    assert np.abs(sb3.values).max() > 0.1
    for name in ("values", "rewards", "returns", "advantages"):
        np.testing.assert_allclose(getattr(ours, name), getattr(sb3, name), rtol=1e-4, atol=1e-5, err_msg=name)
    assert ours.episode_starts[5].all()  # a truncation happened inside the rollout

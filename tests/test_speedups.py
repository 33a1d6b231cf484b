"""Every speed-up path against the plain path it replaces, on the three tasks.

- **Traced inference** (:attr:`~sb3_hepn.policies.base.MAPPOPolicy.trace_inference`): without
  gradients (rollouts, ``predict``) a graph policy's actor runs as a TorchScript trace, one per
  input shape. It must give the eager actor's means on any rows of that shape, follow every
  weight update, be rebuilt after ``.to()``, stay out of pickles and leave the gradient path
  (training) on the eager module.
- **Nearest neighbours** (``max_neighbours``) is not an equivalence but a different observation:
  it is tested with the envs (``tests/test_envs.py``) and the policies (``tests/test_hepn_policy.py``,
  ``tests/test_baselines.py``).
"""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest
import torch as th

from envs import TASKS
from sb3_hepn import HEPNPPO, make_vec_env

GRAPH_POLICIES = [
    ("HEPNPolicy", {}),
    ("EGNNPolicy", {}),
    ("GNNPolicy", {}),
    ("HEPNPolicy", dict(mean_radius=1.0, use_sin=True)),
    ("HEPNPolicy", dict(readout="neighbours", partition="knn_mincut")),
]
SMALL = dict(hidden_dim=16, message_dim=8)


def _model(task: str, policy: str, kwargs: dict, **env_kwargs) -> HEPNPPO:
    venv = make_vec_env(task, 2, dict(n_agents=5, visual_range=0.8, **env_kwargs), seed=0)
    return HEPNPPO(
        policy, venv, n_steps=8, n_epochs=2, seed=0, policy_kwargs=dict(layout=venv.layout, **SMALL, **kwargs)
    )


def _rows(model: HEPNPPO, n_rows: int, seed: int) -> th.Tensor:
    """Observation rows from random play (various visibility patterns)."""
    venv, rng = model.get_env(), np.random.default_rng(seed)
    rows = [venv.reset()]
    while sum(len(r) for r in rows) < n_rows:
        rows.append(venv.step(rng.uniform(-1, 1, (venv.num_envs, 2)).astype(np.float32))[0])
    return th.as_tensor(np.concatenate(rows)[:n_rows])


def _means(model: HEPNPPO, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """The actor's means through the traced path (no gradients) and through the eager module."""
    policy = model.policy
    with th.inference_mode():
        traced = policy._mean_actions(obs)
    with th.no_grad():
        plain = policy.actor(obs[:, policy.layout.actor_slice])
    return traced, plain


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("policy,kwargs", GRAPH_POLICIES)
def test_traced_inference_matches_the_eager_actor(task: str, policy: str, kwargs: dict) -> None:
    model = _model(task, policy, kwargs)
    assert model.policy.trace_inference
    rollout_rows = model.get_env().num_envs
    for seed in range(3):  # the rollout's shape on fresh rows (one trace), then other shapes
        for n_rows in (rollout_rows, 3, 64):
            traced, plain = _means(model, _rows(model, n_rows, seed))
            th.testing.assert_close(traced, plain, rtol=1e-6, atol=1e-6)
    assert len(model.policy._actor_traces) == 3
    model.learn(2 * 8 * rollout_rows)  # rollouts use the trace, updates change the weights in place
    assert model._n_updates == 4
    traced, plain = _means(model, _rows(model, rollout_rows, 7))
    th.testing.assert_close(traced, plain, rtol=1e-6, atol=1e-6)
    obs = _rows(model, rollout_rows, 8)
    actions, _ = model.predict(obs.numpy(), deterministic=True)
    with th.no_grad():
        expected = model.policy.actor(obs[:, model.policy.layout.actor_slice])
    np.testing.assert_allclose(actions, np.clip(expected.numpy(), -1, 1), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("task", TASKS)
def test_the_gradient_path_stays_eager(task: str) -> None:
    """With gradients the trace is never used: the means and every parameter's gradient are the
    plain actor's, and the partition loss is still computed."""
    model = _model(task, "HEPNPolicy", {})
    policy, obs = model.policy, _rows(model, 40, 0)
    with th.inference_mode():
        policy._mean_actions(obs)  # a trace exists for this shape
    policy.zero_grad()
    mean = policy._mean_actions(obs)
    mean.square().sum().backward()
    grads = [p.grad.clone() for p in policy.actor.parameters()]
    assert "partition_loss" in policy.evaluate_actions_normalized(obs, mean.detach()).auxiliary_losses
    policy.zero_grad()
    policy.actor(obs[:, policy.layout.actor_slice]).square().sum().backward()
    for got, expected in zip(grads, (p.grad for p in policy.actor.parameters())):
        th.testing.assert_close(got, expected, rtol=0, atol=0)


def test_traces_are_rebuilt_after_to_and_left_out_of_copies() -> None:
    model = _model("pursuit", "HEPNPolicy", {})
    policy, obs = model.policy, _rows(model, 10, 0)
    _means(model, obs)
    assert policy._actor_traces
    for clone in (copy.deepcopy(policy), pickle.loads(pickle.dumps(policy))):
        assert clone._actor_traces == {}
        th.testing.assert_close(_means_of(clone, obs), _means(model, obs)[1], rtol=0, atol=0)
    policy.double()
    assert policy._actor_traces == {}
    traced, plain = _means(model, obs.double())
    assert traced.dtype == th.float64
    th.testing.assert_close(traced, plain, rtol=1e-12, atol=1e-12)


def _means_of(policy, obs: th.Tensor) -> th.Tensor:
    with th.inference_mode():
        return policy._mean_actions(obs)

"""HEPNPolicy inside SB3: the symmetry contract on real observation rows, decentralisation,
save/load, and that HEPN-PPO learns Rendezvous."""

import numpy as np
import pytest
import torch

from envs import TASKS, make_parallel_env
from sb3_hepn import HEPNPPO, CentralisedCriticWrapper, make_vec_env
from sb3_hepn.common.symmetry import random_orthogonal, transform_observation
from sb3_hepn.policies import HEPNPolicy
from tests.helpers import learn_rendezvous, scramble_coord_weights
from tests.helpers import random_orthogonal as orthogonal_matrix

SMALL = dict(hidden_dim=16, message_dim=8, n_clusters=2)


def _rows(task, n_agents=4, steps=3, seed=0, **env_kwargs):
    venv = make_vec_env(task, 2, dict(n_agents=n_agents, **env_kwargs), seed=seed)
    rng = np.random.default_rng(seed)
    obs = venv.reset()
    for _ in range(steps):
        obs, *_ = venv.step(rng.uniform(-1, 1, (venv.num_envs, 2)).astype(np.float32))
    return venv, torch.as_tensor(obs)


def _model(venv, **kwargs):
    return HEPNPPO("HEPNPolicy", venv, n_steps=8, seed=0, policy_kwargs=dict(layout=venv.layout, **SMALL, **kwargs))


def _outputs(policy, obs):
    """Actor mean, value, log-std and both partition losses of one forward with gradients."""
    layout = policy.layout
    mean, actor_losses = policy.actor.forward_with_losses(obs[:, layout.actor_slice])
    value, critic_losses = policy.critic.forward_with_losses(obs[:, layout.critic_slice])
    return mean, value, policy.log_std.clone(), actor_losses["partition_loss"], critic_losses["partition_loss"]


def _check_symmetry(policy, obs, q, t, rtol):
    mean, value, log_std, part_a, part_c = _outputs(policy, obs)
    mean2, value2, log_std2, part_a2, part_c2 = _outputs(policy, transform_observation(obs, policy.layout, q, t))
    expected = torch.einsum("bij,bj->bi", q.to(obs.dtype).expand(len(obs), 2, 2), mean)
    rel = (mean2 - expected).norm() / expected.norm()
    assert rel < rtol, f"actor mean not equivariant: relative error {rel:.2e}"
    assert ((value2 - value).abs().max() / value.abs().max()) < rtol
    assert torch.equal(log_std2, log_std)
    assert torch.isclose(part_a2, part_a, rtol=rtol) and torch.isclose(part_c2, part_c, rtol=rtol)
    return rel.item()


#: the heads: Eq. 17, the neighbour readout, and the neighbour readout with a residual hierarchy
HEADS = {
    "eq17": dict(readout="eq17", partition="gaussian"),
    "neighbours": dict(readout="neighbours", partition="knn_mincut"),
    "residual": dict(readout="neighbours", partition="knn_mincut", residual_hierarchy=True),
    "residual_vectors": dict(
        readout="neighbours", partition="knn_mincut", residual_hierarchy=True, cluster_scalars=False
    ),
}


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("reflect", [False, True])
@pytest.mark.parametrize("max_neighbours", [None, 2])
@pytest.mark.parametrize("head", list(HEADS))
def test_actor_equivariant_value_invariant_untrained(task, reflect, max_neighbours, head):
    venv, obs = _rows(task, n_agents=5, visual_range=0.8, max_neighbours=max_neighbours)
    policy = _model(venv, **HEADS[head]).policy
    scramble_coord_weights(policy)  # and opens the residual hierarchy's gates
    g = torch.Generator().manual_seed(1)
    q = orthogonal_matrix(2, reflect, generator=g)  # float64: orthogonal to float64 precision
    t = torch.randn(2, generator=g, dtype=torch.float64) * 3
    policy64 = _model(venv, **HEADS[head]).policy.double()
    policy64.load_state_dict(policy.state_dict())
    error64 = _check_symmetry(policy64, obs.double(), q, t, rtol=1e-9)
    error32 = _check_symmetry(policy, obs, q.float(), t.float(), rtol=1e-4)
    assert error64 < 1e-9 and error32 < 1e-4
    # float32 agrees with float64 on the untransformed rows too
    mean32 = policy.actor(obs[:, venv.layout.actor_slice]).double()
    mean64 = policy64.actor(obs.double()[:, venv.layout.actor_slice])
    assert ((mean32 - mean64).norm() / mean64.norm()) < 1e-4


def test_symmetry_holds_after_training_and_per_row_transforms():
    venv, obs = _rows("pursuit", visual_range=0.8)
    model = _model(venv)
    model.learn(2 * 8 * venv.num_envs)  # two updates
    policy = model.policy
    q = random_orthogonal(len(obs), torch.Generator().manual_seed(3))  # rotations and reflections mixed
    mean, value, *_ = _outputs(policy, obs)
    mean2, value2, *_ = _outputs(policy, transform_observation(obs, policy.layout, q, torch.randn(len(obs), 2)))
    np.testing.assert_allclose(mean2.detach(), torch.einsum("bij,bj->bi", q, mean).detach(), atol=1e-5)
    np.testing.assert_allclose(value2.detach(), value.detach(), rtol=1e-5, atol=1e-4)


def test_permuting_other_slots_changes_nothing():
    venv, obs = _rows("resource_collection", n_agents=4)
    policy = _model(venv).policy
    scramble_coord_weights(policy)
    layout = venv.layout
    for part, sl in ((layout.actor, layout.actor_slice), (layout.critic, layout.critic_slice)):
        permuted = obs.clone()
        ego, slots = part.split(obs[:, sl])
        perm = torch.randperm(part.n_slots, generator=torch.Generator().manual_seed(0))
        permuted[:, sl] = torch.cat([ego, slots[:, perm].flatten(1)], dim=1)
        a, v, *_ = _outputs(policy, obs)
        a2, v2, *_ = _outputs(policy, permuted)
        torch.testing.assert_close(a2, a, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(v2, v, rtol=1e-5, atol=1e-5)


def test_agent_outside_visual_range_does_not_move_the_ego_action():
    env = CentralisedCriticWrapper(make_parallel_env("rendezvous", n_agents=4, visual_range=1.0))
    venv = make_vec_env("rendezvous", 1, dict(n_agents=4, visual_range=1.0))
    policy = _model(venv).policy
    scramble_coord_weights(policy)
    start = dict(
        agent_positions=np.array([[0.0, 0.0], [0.6, 0.1], [4.0, 4.0], [-0.3, 0.5]]),
        agent_velocities=np.array([[0.2, 0.1], [0.0, 0.3], [0.5, -0.5], [0.1, 0.0]]),
    )
    # agent 2 moves to (-0.6, 1.3): still out of agent 0's range, inside agent 3's
    moved = dict(
        start,
        agent_positions=start["agent_positions"] + [[0, 0], [0, 0], [-4.6, -2.7], [0, 0]],
        agent_velocities=start["agent_velocities"] + [[0, 0], [0, 0], [-0.9, 0.4], [0, 0]],
    )
    actions = []
    for options in (start, moved):
        obs, _ = env.reset(seed=0, options=options)
        rows = torch.as_tensor(np.stack(list(obs.values())))
        with torch.no_grad():
            actions.append(policy.actor(rows[:, venv.layout.actor_slice]))
    assert torch.equal(actions[0][0], actions[1][0])  # bit for bit: the ego never saw agent 2
    assert not torch.allclose(actions[0][3], actions[1][3])  # agent 3, who now sees it, reacts


def test_only_the_k_nearest_agents_move_the_ego_action():
    """With ``max_neighbours=2`` an agent in visual range but not among the ego's 2 nearest has
    no influence on the ego's action (bit for bit); once it comes nearer, it has."""
    kwargs = dict(n_agents=4, visual_range=1.0, max_neighbours=2)
    env = CentralisedCriticWrapper(make_parallel_env("rendezvous", **kwargs))
    venv = make_vec_env("rendezvous", 1, kwargs)
    policy = _model(venv).policy
    scramble_coord_weights(policy)
    start = dict(
        agent_positions=np.array([[0.0, 0.0], [0.3, 0.1], [0.8, -0.3], [-0.2, 0.4]]),
        agent_velocities=np.array([[0.2, 0.1], [0.0, 0.3], [0.5, -0.5], [0.1, 0.0]]),
    )
    actions = []
    for shift in ([0.0, 0.0], [-0.1, 0.5], [-0.7, 0.25]):  # agent 2: third nearest, still third, then second
        options = dict(start, agent_positions=start["agent_positions"] + np.array([[0, 0], [0, 0], shift, [0, 0]]))
        obs, _ = env.reset(seed=0, options=options)
        rows = torch.as_tensor(np.stack(list(obs.values())))
        with torch.no_grad():
            actions.append(policy.actor(rows[:, venv.layout.actor_slice]))
    assert torch.equal(actions[0][0], actions[1][0])
    assert not torch.allclose(actions[0][0], actions[2][0])


def test_save_load_round_trip_is_exact(tmp_path):
    venv, obs = _rows("pursuit")
    model = _model(venv)
    model.learn(2 * 8 * venv.num_envs)
    model.save(tmp_path / "model.zip")
    loaded = HEPNPPO.load(tmp_path / "model.zip", env=venv)
    assert isinstance(loaded.policy, HEPNPolicy) and loaded.policy.hidden_dim == SMALL["hidden_dim"]
    np.testing.assert_array_equal(
        model.predict(obs.numpy(), deterministic=True)[0], loaded.predict(obs.numpy(), deterministic=True)[0]
    )
    with torch.no_grad():
        torch.testing.assert_close(loaded.policy.predict_values(obs), model.policy.predict_values(obs), rtol=0, atol=0)
    for name, buffer in model.policy.value_norm.state_dict().items():
        assert torch.equal(buffer, loaded.policy.value_norm.state_dict()[name])
    for opt in ("optimizer", "critic_optimizer"):
        original, restored = getattr(model.policy, opt).state_dict(), getattr(loaded.policy, opt).state_dict()
        for key, state in original["state"].items():
            assert torch.equal(state["exp_avg"], restored["state"][key]["exp_avg"])
    loaded.learn(8 * venv.num_envs, reset_num_timesteps=False)  # and training goes on


@pytest.mark.slow
def test_hepn_ppo_learns_rendezvous():
    _, random_return, untrained, trained = learn_rendezvous("HEPNPolicy")
    assert trained > 0.5 * random_return  # returns are negative: at least twice as good
    assert trained > untrained + 0.4 * abs(untrained)


@pytest.mark.slow
def test_the_shipped_rendezvous_defaults_solve_the_task():
    """``make train TASK=rendezvous``'s settings (the zoo config's HEPN section), on a seed that
    nothing else fixes and a fifth of the shipped budget: the deterministic policy scores 0.9 or
    more against the scripted reference (measured: 1.0 at 40k agent-steps on seeds 0 and 1)."""
    from sb3_hepn.common.evaluation import evaluate
    from sb3_hepn.run.config import default_config, load_config
    from sb3_hepn.run.models import build_model

    config = load_config(default_config("rendezvous"), "rendezvous", "hepn", {})
    assert config.algo_kwargs["n_steps"] == 50 and config.env_kwargs["visual_range"] == 2.0
    seed = int(np.random.default_rng().integers(1000, 10**6))
    model = build_model(config, seed=seed)
    model.learn(config.n_timesteps // 4)
    summary = evaluate(model, "rendezvous", config.env_kwargs, episodes=8, seed=123)
    assert summary["normalised_score"] >= 0.9, f"seed {seed}: {summary}"


def test_a_radially_bounded_mean_keeps_direction_and_equivariance():
    from sb3_hepn.nn.heads import radial_squash

    g = torch.Generator().manual_seed(4)
    v = torch.randn(200, 2, generator=g, dtype=torch.float64) * 10 ** torch.empty(200, 1, dtype=torch.float64).uniform_(
        -4, 2, generator=g
    )
    out = radial_squash(v, 0.8)
    assert torch.all(out.norm(dim=-1) <= 0.8 + 1e-12) and torch.all(torch.cosine_similarity(out, v, dim=-1) > 1 - 1e-12)
    small = v.norm(dim=-1) < 1e-3
    torch.testing.assert_close(out[small], v[small], rtol=1e-6, atol=0)  # the identity near 0
    q = orthogonal_matrix(2, True, generator=g)
    torch.testing.assert_close(radial_squash(v @ q.T, 0.8), out @ q.T)
    venv, obs = _rows("resource_collection", visual_range=0.8)
    policy = _model(venv, mean_radius=0.9).policy
    scramble_coord_weights(policy)
    with torch.no_grad():
        policy.actor.network.action_module.phi_o[-1].weight.mul_(50.0)  # means far outside the box
        mean = policy.actor(obs[:, venv.layout.actor_slice])
        q32, t = q.float(), torch.tensor([3.0, -2.0])
        moved = policy.actor(transform_observation(obs, venv.layout, q32, t)[:, venv.layout.actor_slice])
    assert mean.norm(dim=-1).max() < 0.9 and mean.norm(dim=-1).max() > 0.5
    torch.testing.assert_close(moved, mean @ q32.T, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(policy.predict_local(obs[:, venv.layout.actor_slice].numpy()), mean.numpy(), atol=1e-6)

"""GCS (sb3_hepn.policies.gcs, sb3_hepn.nn.dag): acyclic depth-bounded DAGs, actions conditioned on the parents'
actions only, the joint log-probability, the trainer's whole teams, save/load, ONNX, learning."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest
import torch as th
import yaml
from stable_baselines3.common.logger import Logger

from envs import make_parallel_env
from sb3_hepn import HEPNPPO, make_vec_env
from sb3_hepn.deploy.onnx_export import export_gcs_onnx
from sb3_hepn.nn.dag import (
    acyclic_structure,
    dag_depth,
    dagness,
    depth_excess,
    is_acyclic,
    priority_order,
    state_uniforms,
)
from sb3_hepn.policies.gcs import GCSPolicy
from sb3_hepn.policies.team_critic import check_team_rows
from sb3_hepn.ppo.buffers import whole_teams
from sb3_hepn.run.algos import ALGOS
from tests.helpers import learn_rendezvous
from tests.test_team_critic import _NoCallback, _start

SMALL = dict(net_arch=[32, 32], hidden_dim=16, message_dim=8)


# ---------------------------------------------------------------- helpers
def _venv(task: str = "rendezvous", n_agents: int = 4, copies: int = 3, seed: int = 0, **env_kwargs):
    return make_vec_env(task, copies, dict(n_agents=n_agents, **env_kwargs), seed=seed)


def _rows(venv, steps: int = 3, seed: int = 0) -> th.Tensor:
    rng = np.random.default_rng(seed)
    obs = venv.reset()
    for _ in range(steps):
        obs, *_ = venv.step(rng.uniform(-1, 1, (venv.num_envs, 2)).astype(np.float32))
    return th.as_tensor(obs)


def _model(venv, **kwargs) -> HEPNPPO:
    policy_kwargs = {**SMALL, **kwargs.pop("policy_kwargs", {})}
    return HEPNPPO(
        "GCSPolicy", venv, n_steps=8, seed=0, policy_kwargs=dict(layout=venv.layout, **policy_kwargs), **kwargs
    )


def _dense_generator(policy: GCSPolicy, seed: int = 0) -> None:
    """Decoder weights far from their start: edge probabilities spread over (0, 1), most above 1/2."""
    gen = th.Generator().manual_seed(seed)
    g = policy.actor.generator
    with th.no_grad():
        g.score.weight.copy_(th.randn(g.score.weight.shape, generator=gen))
        g.score.bias.fill_(1.5)
        g.rank.weight.copy_(th.randn(g.rank.weight.shape, generator=gen))


def _strong_head(policy: GCSPolicy, seed: int = 0) -> None:
    """A head whose parent inputs matter (the 0.01 init makes them tiny)."""
    gen = th.Generator().manual_seed(seed)
    with th.no_grad():
        policy.actor.head.weight.copy_(0.5 * th.randn(policy.actor.head.weight.shape, generator=gen))


def _brute_force(edges: np.ndarray) -> tuple[bool, int]:
    """(acyclic, agents on the longest path) of one 0/1 graph, by depth-first search."""
    n = len(edges)
    state, longest = [0] * n, [0] * n

    def visit(i: int) -> bool:  # False: a cycle
        if state[i] == 1:
            return False
        if state[i] == 2:
            return True
        state[i] = 1
        best = 1
        for j in range(n):
            if edges[i, j]:
                if not visit(j):
                    return False
                best = max(best, 1 + longest[j])
        state[i], longest[i] = 2, best
        return True

    acyclic = all(visit(i) for i in range(n))
    return acyclic, (max(longest) if acyclic else n + 1)


def _random_dags(count: int, n: int, p: float, gen: th.Generator) -> th.Tensor:
    """Random DAGs: upper-triangular Bernoulli edges under a random relabelling of the agents."""
    upper = th.triu((th.rand(count, n, n, generator=gen) < p).double(), 1)
    perm = th.stack([th.randperm(n, generator=gen) for _ in range(count)])
    p_mat = th.eye(n, dtype=th.float64)[perm]  # (count, n, n) permutations
    return p_mat @ upper @ p_mat.transpose(-1, -2)


# ---------------------------------------------------------------- DAG utilities
def test_checkers_agree_with_depth_first_search() -> None:
    gen = th.Generator().manual_seed(0)
    graphs = (th.rand(300, 5, 5, generator=gen) < 0.25).double() * (1 - th.eye(5, dtype=th.float64))
    graphs = th.cat([graphs, _random_dags(100, 5, 0.6, gen)])
    acyclic, depth = is_acyclic(graphs), dag_depth(graphs)
    truth = [_brute_force(g.numpy()) for g in graphs]
    assert acyclic.tolist() == [a for a, _ in truth]
    assert depth.tolist() == [d for _, d in truth]
    assert 0.2 < acyclic.double().mean() < 0.9  # both kinds are tested


@pytest.mark.parametrize("n", [2, 3, 5, 7])
def test_structures_of_random_graphs_are_acyclic_within_the_bound(n: int) -> None:
    gen = th.Generator().manual_seed(n)
    edges = (th.rand(2000, n, n, generator=gen) < 0.5).double() * (1 - th.eye(n, dtype=th.float64))
    weights = th.rand(2000, n, n, generator=gen, dtype=th.float64)
    assert (~is_acyclic(edges)).double().mean() > 0.2  # many inputs have cycles (a quarter for N = 2)
    for max_depth in sorted({1, 2, 3, n, n + 2}):
        for w in (None, weights):
            structure, level = acyclic_structure(edges, max_depth, w)
            assert is_acyclic(structure).all()
            assert (dag_depth(structure) <= max_depth).all()
            assert ((structure == 0) | (edges == 1)).all()  # only edges of the sample
            assert level.min() >= 0 and level.max() <= max_depth - 1
            kept = structure.bool()
            assert (level[..., :, None] < level[..., None, :])[kept].all()
        if max_depth > 1:
            assert structure.sum() > 0.1 * edges.sum()  # not emptied


def test_dags_within_the_bound_are_kept_whole_and_cycles_are_cut_at_the_weakest_edge() -> None:
    gen = th.Generator().manual_seed(1)
    dags = _random_dags(500, 6, 0.5, gen)
    depth = dag_depth(dags)
    for max_depth in (2, 3, 4, 6):
        structure, level = acyclic_structure(dags, max_depth)
        within = depth <= max_depth
        assert within.any() and (~within).any() if max_depth < 6 else within.all()
        assert th.equal(structure[within], dags[within])
        # Kahn's layering: a level is the longest chain of parents above it
        assert th.equal(level[within], (dag_depth_levels(dags[within])))
    # a 3-cycle 0 -> 1 -> 2 -> 0 with a weak edge 2 -> 0: that edge is the one cut
    cycle = th.zeros(1, 3, 3, dtype=th.float64)
    cycle[0, 0, 1] = cycle[0, 1, 2] = cycle[0, 2, 0] = 1.0
    weights = th.tensor([[[0, 0.9, 0], [0, 0, 0.8], [0.1, 0, 0]]], dtype=th.float64)
    structure, level = acyclic_structure(cycle, 3, weights)
    assert structure[0].tolist() == [[0, 1, 0], [0, 0, 1], [0, 0, 0]] and level[0].tolist() == [0, 1, 2]


def dag_depth_levels(dags: th.Tensor) -> th.Tensor:
    """Each agent's longest chain of ancestors (0 for a source), by brute force."""
    out = th.zeros(dags.shape[:2], dtype=dags.dtype)
    n = dags.shape[-1]
    for t, g in enumerate(dags.numpy()):
        above = [0] * n
        for _ in range(n):  # relax n times: longest chains in a DAG of n agents
            above = [max([1 + above[i] for i in range(n) if g[i, j]], default=0) for j in range(n)]
        out[t] = th.tensor(above, dtype=dags.dtype)
    return out


def test_priority_order_is_a_strict_total_order() -> None:
    gen = th.Generator().manual_seed(2)
    priority = th.randint(0, 3, (400, 5), generator=gen).double()  # many ties
    order = priority_order(priority)
    assert th.equal(order + order.transpose(-1, -2), 1 - th.eye(5, dtype=th.float64).expand(400, 5, 5))
    assert is_acyclic(order).all() and (dag_depth(order) == 5).all()  # a chain through all agents


def test_dagness_and_depth_losses() -> None:
    gen = th.Generator().manual_seed(3)
    dags = _random_dags(200, 5, 0.7, gen) * th.rand(200, 5, 5, generator=gen, dtype=th.float64)
    th.testing.assert_close(dagness(dags), th.zeros(200, dtype=th.float64), atol=1e-12, rtol=0)
    probs = th.rand(200, 5, 5, generator=gen, dtype=th.float64) * (1 - th.eye(5, dtype=th.float64))
    sq = probs * probs  # the series of NOTEARS' h
    series = sum(
        th.linalg.matrix_power(sq, k).diagonal(dim1=-2, dim2=-1).sum(-1) / float(math.factorial(k))
        for k in range(1, 25)
    )
    th.testing.assert_close(dagness(probs), series, rtol=1e-10, atol=1e-12)
    assert (dagness(probs) > 0).all()
    # depth: the walks of D edges, per agent; 0 exactly for 0/1 DAGs no deeper than D
    binary = _random_dags(200, 5, 0.5, gen)
    depth = dag_depth(binary)
    for max_depth in (1, 2, 3):
        walks = th.linalg.matrix_power(binary, max_depth).sum((-2, -1)) / 5
        th.testing.assert_close(depth_excess(binary, max_depth), walks)
        assert th.equal(depth_excess(binary, max_depth) == 0, depth <= max_depth)


def test_state_uniforms_are_reproducible_and_uniform() -> None:
    gen = th.Generator().manual_seed(4)
    state = th.randn(20000, 16, generator=gen)
    u = state_uniforms(state, 4)
    assert u.shape == (20000, 4, 4) and u.min() >= 0 and u.max() < 1
    assert abs(u.mean().item() - 0.5) < 0.005 and abs(u.var().item() - 1 / 12) < 0.002
    corr = th.corrcoef(u.flatten(1).T.double()) - th.eye(16, dtype=th.float64)
    assert corr.abs().max() < 0.05
    counts = th.histc(u.flatten(), 10, 0, 1) / u.numel()
    assert (counts - 0.1).abs().max() < 0.005
    # exactly the same numbers for any batch layout and from float64 copies of float32 states
    assert th.equal(state_uniforms(state[123:130], 4), u[123:130])
    assert th.equal(state_uniforms(state.double(), 4).float(), u)
    # one ulp of one coordinate gives other numbers
    moved = state.clone()
    moved[:, 3] = th.nextafter(moved[:, 3], th.tensor(10.0))
    assert (state_uniforms(moved, 4) != u).double().mean() > 0.99


# ---------------------------------------------------------------- the policy's DAGs
@pytest.mark.parametrize("task", ["rendezvous", "resource_collection"])
def test_policy_dags_are_acyclic_and_within_the_depth_bound(task: str) -> None:
    venv = _venv(task, n_agents=5, copies=4)
    model = _model(venv, policy_kwargs=dict(max_depth=2))
    policy = model.policy
    _dense_generator(policy)
    obs = th.cat([_rows(venv, steps=s, seed=s) for s in range(1, 26)])  # 100 team states
    for deterministic in (False, True):
        probs, structure, level = policy.decision_graph(obs, deterministic=deterministic)
        assert structure.shape == (100, 5, 5) and level.shape == (100, 5)
        assert is_acyclic(structure).all() and (dag_depth(structure) <= 2).all()
        assert (dag_depth(structure) == 2).any()  # edges there are
        assert len({tuple(s.flatten().tolist()) for s in structure}) > 10  # the DAG depends on the state
        out = policy.actor.generator(policy.actor.teams(obs[:, venv.layout.actor_slice]))
        order = priority_order(out.priority)
        raw = (
            (out.edge > 0.5)
            if deterministic
            else (
                state_uniforms(policy.actor.teams(obs[:, venv.layout.actor_slice])[..., :4].flatten(-2), 5) < out.edge
            )
        ).double() * order
        assert (dag_depth(raw) > 2).any()  # the cap really cuts
        assert th.equal(structure.bool() & ~raw.bool(), th.zeros_like(structure, dtype=th.bool))
    # the rollout and the training pass see the same sampled DAG
    again = policy.decision_graph(obs.clone())[1]
    assert th.equal(again, policy.decision_graph(obs)[1])


# ---------------------------------------------------------------- conditioning on the parents
def test_actions_depend_on_the_parents_actions_and_on_no_other() -> None:
    venv = _venv("pursuit", n_agents=4, copies=4)
    policy = _model(venv).policy.double()
    _dense_generator(policy)
    _strong_head(policy)
    obs = th.cat([_rows(venv, steps=s, seed=s) for s in range(1, 6)]).double()  # 20 teams of 4
    local = obs[:, venv.layout.actor_slice]
    actions = th.as_tensor(np.random.default_rng(0).uniform(-0.5, 0.5, (len(obs), 2)))
    with th.no_grad():  # the networks directly: SB3's preprocessing would cast float64 rows to float32
        _, structure, _ = policy.actor.graph(policy.actor.teams(local), sample=True)
        structure = structure.bool()
        base = policy.actor.conditional_means(local, actions)[0].reshape(-1, 4, 2)
        parent_pairs = non_parent_pairs = 0
        for i in range(4):
            moved = actions.reshape(-1, 4, 2).clone()
            moved[:, i] += th.tensor([0.3, -0.2], dtype=th.float64)
            means = policy.actor.conditional_means(local, moved.reshape(-1, 2))[0].reshape(-1, 4, 2)
            change = (means - base).abs().amax(-1)  # (T, N)
            for t, j in itertools.product(range(len(base)), range(4)):
                if structure[t, i, j]:
                    assert change[t, j] > 1e-4, (t, i, j)  # a parent: the action moves
                    parent_pairs += 1
                else:
                    assert change[t, j] == 0, (t, i, j)  # bit for bit
                    non_parent_pairs += 1
        assert parent_pairs > 10 and non_parent_pairs > 10
        # a parent's action enters as executed: beyond the box it is the box's edge
        far, edge = actions.reshape(-1, 4, 2).clone(), actions.reshape(-1, 4, 2).clone()
        far[:, 0, 0], edge[:, 0, 0] = 7.0, 1.0
        th.testing.assert_close(
            policy.actor.conditional_means(local, far.reshape(-1, 2))[0],
            policy.actor.conditional_means(local, edge.reshape(-1, 2))[0],
            rtol=0,
            atol=0,
        )


def _one_agent_at_a_time(
    policy: GCSPolicy, obs: th.Tensor, actions: th.Tensor, structure: th.Tensor, level: th.Tensor
) -> tuple[th.Tensor, th.Tensor]:
    """Each agent's mean and Gaussian log-density, computed alone from its local row and the
    actions of its parents, agents taken in the order of their levels."""
    actor, n = policy.actor, policy.team_size
    local = obs[:, policy.layout.actor_slice].reshape(-1, n, policy.layout.actor.size)
    acts = actions.reshape(-1, n, 2)
    std = th.exp(policy.log_std).item()
    means, log_probs = th.zeros_like(acts), th.zeros(acts.shape[:2], dtype=acts.dtype)
    low, high = th.as_tensor(policy.action_space.low), th.as_tensor(policy.action_space.high)
    for t in range(len(local)):
        for j in sorted(range(n), key=lambda a: level[t, a].item()):
            slots = []
            for m in range(n - 1):
                other = m if m < j else m + 1
                s = float(structure[t, other, j])
                assert s == 0 or level[t, other] < level[t, j]  # parents act first
                slots += [s, *(s * th.clamp(acts[t, other], low, high)).tolist()]
            x = th.cat([actor.body(local[t, j][None])[0], th.tensor(slots, dtype=local.dtype)])
            means[t, j] = actor.head(x)
            d = acts[t, j] - means[t, j]
            log_probs[t, j] = -(d * d).sum() / (2 * std**2) - 2 * math.log(std) - math.log(2 * math.pi)
    return means, log_probs


def test_joint_log_prob_is_the_product_of_the_conditionals() -> None:
    venv = _venv("rendezvous", n_agents=4, copies=3)
    policy = _model(venv).policy
    _dense_generator(policy)
    _strong_head(policy)
    obs = th.cat([_rows(venv, steps=s, seed=s) for s in range(1, 4)])  # 9 teams
    th.manual_seed(0)
    with th.no_grad():
        actions, log_prob = policy.actions_and_log_prob(obs)  # the rollout: level by level
        _, structure, level = policy.decision_graph(obs)
        assert (dag_depth(structure) >= 2).double().mean() > 0.5 and (dag_depth(structure) == 3).any()
        _, train_log_prob, entropy, *_ = policy.evaluate_actions_normalized(obs, actions, 4)  # one pass
        means, alone = _one_agent_at_a_time(policy, obs, actions, structure, level)
    th.testing.assert_close(train_log_prob, log_prob, rtol=0, atol=1e-5)
    th.testing.assert_close(alone.flatten(), log_prob, rtol=0, atol=1e-4)
    joint = log_prob.reshape(-1, 4).sum(-1)  # log pi(a_1..a_N | s)
    th.testing.assert_close(alone.sum(-1), joint, rtol=0, atol=1e-4)
    assert th.allclose(entropy, entropy[0].expand_as(entropy))  # state-independent std
    # the actions were drawn around those conditional means (their spread is the policy's std)
    z = (actions - means.reshape(-1, 2)) / th.exp(policy.log_std)
    assert 0.5 < z.std() < 1.6 and z.abs().max() < 5
    # the deterministic decision: the means, given the parents' means, with E = [q > 1/2]
    with th.no_grad():
        mean_actions, _ = policy.actions_and_log_prob(obs, deterministic=True)
        _, mode, mode_level = policy.decision_graph(obs, deterministic=True)
        expected, _ = _one_agent_at_a_time(policy, obs, mean_actions, mode, mode_level)
    th.testing.assert_close(mean_actions, expected.reshape(-1, 2), rtol=0, atol=1e-5)
    assert not th.equal(mode, structure)


def test_dag_loss_formula_and_gradients() -> None:
    venv = _venv("rendezvous", n_agents=4, copies=2)
    policy = _model(venv, policy_kwargs=dict(dag_coef=2.0, depth_coef=0.5, max_depth=2)).policy
    obs = _rows(venv)
    actions = th.zeros(len(obs), 2)
    losses = policy.evaluate_actions_normalized(obs, actions, 4).auxiliary_losses
    assert set(losses) == {"dag_loss", "depth_loss"}
    assert policy.auxiliary_loss_weights() == {"dag_loss": 2.0, "depth_loss": 0.5}
    out = policy.actor.generator(policy.actor.teams(obs[:, venv.layout.actor_slice]))
    p = out.edge.detach() * out.order
    th.testing.assert_close(losses["dag_loss"], dagness(p).mean())
    th.testing.assert_close(losses["depth_loss"], depth_excess(p, 2).mean())
    assert losses["dag_loss"] > 0
    weighted = 2.0 * losses["dag_loss"] + 0.5 * losses["depth_loss"]
    # its gradient shapes the agents' order, not the edge probabilities (only the return does)
    policy.zero_grad()
    weighted.backward()
    generator = policy.actor.generator
    assert generator.rank.weight.grad.abs().sum() > 0
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in (generator.score.weight, generator.left.weight))
    # a mean over teams: whole-team halves of the batch average to the whole
    halves = []
    for part in (obs[:4], obs[4:]):
        halves.append(policy.evaluate_actions_normalized(part, actions[:4], 4).auxiliary_losses["dag_loss"].detach())
    th.testing.assert_close((halves[0] + halves[1]) / 2, losses["dag_loss"].detach())
    # rollouts (no gradients) compute none; a zero weight computes none either
    with th.no_grad():
        assert policy.evaluate_actions_normalized(obs, actions, 4).auxiliary_losses == {}
    policy.actor.depth_coef = 0.0
    assert set(policy.evaluate_actions_normalized(obs, actions, 4).auxiliary_losses) == {"dag_loss"}


# ---------------------------------------------------------------- the trainer
@pytest.mark.filterwarnings("ignore:batch_size=10 does not divide")
def test_trainer_keeps_whole_teams_and_chunks_give_the_same_gradient() -> None:
    venv = _venv("rendezvous", n_agents=4, copies=2)
    model = _model(venv, batch_size=10)  # rounded down to 2 teams
    assert model._team_size() == 4 and model.policy.critic_team_size is None
    model.set_logger(Logger(folder=None, output_formats=[]))
    _start(model, venv)
    model.collect_rollouts(venv, _NoCallback(), model.rollout_buffer, model.n_steps)
    batches = list(model.rollout_buffer.get(whole_teams(10, 4), team_size=4))
    assert [len(b.observations) for b in batches] == [8] * 8
    for b in batches:
        check_team_rows(b.observations[:, venv.layout.critic_slice], venv.layout.critic, 4)
    # one minibatch's gradient, in one piece and in chunks of one team (as HEPNPPO.train accumulates it)
    model.policy.update_value_norm(th.as_tensor(model.rollout_buffer.returns))
    batch = batches[0]
    advantages = (batch.advantages - batch.advantages.mean()) / (batch.advantages.std() + 1e-8)
    grads = []
    weights = model.loss_weights()
    for chunk in (8, 4):
        model.policy.zero_grad()
        for start in range(0, 8, chunk):
            losses = model.chunk_losses(batch, slice(start, start + chunk), advantages, weights, 0.2, 0.2, 4)
            (losses["loss"] * chunk / 8).backward()
        assert losses["dag_loss"] > 0
        grads.append({n: p.grad.clone() for n, p in model.policy.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys() and len(grads[0]) == len(list(model.policy.parameters()))
    for name, grad in grads[0].items():  # float32 rounding: relative 1e-5, or 1e-7 beside gradients of size ~1
        assert (grads[1][name] - grad).norm() <= 1e-5 * grad.norm() + 1e-7, name
    model.train()
    assert model.logger.name_to_value["train/dag_loss"] > 0


def test_rows_must_be_whole_teams_in_agent_order() -> None:
    venv = _venv("rendezvous", n_agents=4, copies=2)
    policy = _model(venv).policy
    obs = _rows(venv)
    with pytest.raises(ValueError, match="whole teams"):
        policy.actions_and_log_prob(obs[:6])
    with pytest.raises(ValueError, match="not grouped by team"):
        policy.actions_and_log_prob(obs[[0, 2, 1, 3, 4, 5, 6, 7]])
    with pytest.raises(ValueError, match="team_size=3"):
        policy.evaluate_actions_normalized(obs, th.zeros(8, 2), 3)
    with pytest.raises(ValueError, match="whole teams"):
        policy.predict_local(obs[:3, venv.layout.actor_slice].numpy())
    # a PettingZoo dict of one team works, and gives the VecEnv's deterministic actions
    local = {f"agent_{a}": obs[a, venv.layout.actor_slice].numpy() for a in range(4)}
    actions = policy.predict_local(local)
    np.testing.assert_allclose(
        np.stack(list(actions.values())), policy.predict(obs[:4].numpy(), deterministic=True)[0], rtol=0, atol=1e-6
    )


def test_registry_and_bad_arguments() -> None:
    assert ALGOS["gcs"].policy_class is GCSPolicy and not ALGOS["gcs"].is_graph
    assert HEPNPPO.policy_aliases["GCSPolicy"] is GCSPolicy
    venv = _venv("rendezvous", copies=1)
    for bad in (
        dict(max_depth=0),
        dict(dag_coef=-1.0),
        dict(depth_coef=math.nan),
        dict(hidden_dim=0),
        dict(message_dim=2.5),
    ):
        with pytest.raises(ValueError):
            _model(venv, policy_kwargs=bad)


# ---------------------------------------------------------------- save / load, CLI, ONNX
def test_train_save_load_eval_and_safe_eval(tmp_path) -> None:
    from sb3_hepn.run.cli import main

    section = {
        "n_timesteps": 384,
        "n_envs": 2,
        "env_kwargs": {"n_agents": 3, "max_cycles": 32},
        "n_steps": 32,
        "n_epochs": 2,
        "policy_kwargs": {"net_arch": [32, 32], "hidden_dim": 16, "max_depth": 2},
    }
    config = tmp_path / "rendezvous.yml"
    config.write_text(yaml.safe_dump({"rendezvous_v0": {"gcs": section}}))
    runs = str(tmp_path / "runs")
    assert (
        main(
            ["train", "--task", "rendezvous", "--algo", "gcs", "--config", str(config), "--runs", runs, "--no-progress"]
        )
        == 0
    )
    zip_path = tmp_path / "runs" / "rendezvous" / "gcs_seed0" / "model.zip"
    model = HEPNPPO.load(zip_path, device="cpu")
    assert type(model.policy) is GCSPolicy and model.policy.max_depth == 2 and model.policy.hidden_dim == 16
    venv = _venv("rendezvous", n_agents=3, copies=2, max_cycles=32)
    loaded = HEPNPPO.load(zip_path, env=venv, device="cpu")
    obs = _rows(venv).numpy()
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    sampled = []
    for m in (model, loaded):
        th.manual_seed(5)
        sampled.append(m.predict(obs, deterministic=False)[0])
    np.testing.assert_array_equal(*sampled)
    assert not np.array_equal(sampled[0], model.predict(obs, deterministic=True)[0])
    rows = th.as_tensor(obs)
    assert th.equal(model.policy.decision_graph(rows)[1], loaded.policy.decision_graph(rows)[1])
    assert main(["eval", "--model", str(zip_path), "--episodes", "2"]) == 0
    summary = json.loads((zip_path.parent / "eval.json").read_text())
    assert main(["eval", "--model", str(zip_path), "--episodes", "2", "--safe", "--out", str(tmp_path / "s.json")]) == 0
    safe = json.loads((tmp_path / "s.json").read_text())
    assert safe["team_return_mean"] == summary["team_return_mean"] < 0  # same weights, same episodes
    loaded.learn(32 * venv.num_envs, reset_num_timesteps=False)  # training goes on


def test_onnx_exports_match_torch(tmp_path) -> None:
    import onnxruntime

    from sb3_hepn.deploy.controller import Controller
    from sb3_hepn.deploy.onnx_export import check_onnx, env_observations

    env_kwargs = dict(n_agents=4, visual_range=0.6)
    venv = make_vec_env("rendezvous", 1, env_kwargs, seed=0)
    model = _model(venv)
    _dense_generator(model.policy)
    _strong_head(model.policy)
    policy = model.policy
    team = export_gcs_onnx(model, tmp_path / "team.onnx")
    assert check_onnx(team, policy, task="rendezvous", env_kwargs=env_kwargs) < 1e-5
    rows = env_observations("rendezvous", env_kwargs, n=4 * 7, seed=3)  # 7 teams
    local = th.as_tensor(rows)
    with th.no_grad():
        out, structure, level = policy.actor.graph(policy.actor.teams(local), sample=False)
        assert structure.sum() > 5
    session = onnxruntime.InferenceSession(str(export_gcs_onnx(model, tmp_path / "gen.onnx", part="generator")))
    got_structure, got_level = session.run(["structure", "level"], {"observation": rows})
    np.testing.assert_array_equal(got_structure, structure.numpy())
    np.testing.assert_array_equal(got_level, level.numpy())
    # one robot's half: its row and (1, command) per parent slot
    session = onnxruntime.InferenceSession(str(export_gcs_onnx(model, tmp_path / "actor.onnx", part="actor")))
    parents = np.random.default_rng(0).uniform(-1, 1, (len(rows), 3, 3)).astype(np.float32)
    parents[..., 0] = parents[..., 0] > 0
    parents[..., 1:] *= parents[..., :1]
    (got,) = session.run(["action"], {"observation": rows, "parents": parents})
    with th.no_grad():
        want = policy.actor.head(th.cat([policy.actor.body(local), th.as_tensor(parents).flatten(1)], -1)).numpy()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
    # chaining the halves level by level is the team decision
    commands = np.zeros((len(rows), 2), np.float32)
    for d in range(policy.max_depth):
        parents = np.zeros((len(rows), 3, 3), np.float32)
        for t, j, m in itertools.product(range(7), range(4), range(3)):
            other = m if m < j else m + 1
            if got_structure[t, other, j]:
                parents[4 * t + j, m] = [1.0, *np.clip(commands[4 * t + other], -1, 1)]
        (step,) = session.run(["action"], {"observation": rows, "parents": parents})
        acting = got_level.reshape(-1) == d
        commands[acting] = step[acting]
    np.testing.assert_allclose(commands, policy.actor(local).detach().numpy(), rtol=0, atol=1e-5)
    # the motion-capture host: the Controller runs the team graph
    rng = np.random.default_rng(1)
    positions, velocities = rng.uniform(-1, 1, (4, 2)), rng.uniform(-0.5, 0.5, (4, 2))
    by_torch = Controller(policy, make_parallel_env("rendezvous", **env_kwargs)).act(positions, velocities)
    by_onnx = Controller.from_onnx(team, "rendezvous", env_kwargs).act(positions, velocities)
    np.testing.assert_allclose(by_onnx, by_torch, rtol=0, atol=1e-5)
    assert np.abs(by_torch).max() > 1e-2


# ---------------------------------------------------------------- learning
@pytest.mark.slow
def test_gcs_ppo_learns_rendezvous() -> None:
    """The budget of tests/test_hepn_policy.py::test_hepn_ppo_learns_rendezvous."""
    model, random_return, untrained, trained = learn_rendezvous("GCSPolicy")
    eval_env = make_vec_env("rendezvous", 4, dict(n_agents=4, max_cycles=50, visual_range=1.5), seed=1000)
    _, structure, _ = model.policy.decision_graph(th.as_tensor(eval_env.reset()), deterministic=True)
    print(f"{structure.sum().item():.0f} edges in {len(structure)} deterministic DAGs")
    assert trained > 0.5 * random_return  # returns are negative: at least twice as good
    assert trained > untrained + 0.4 * abs(untrained)


def test_the_cli_exports_gcs_as_the_team_decision(tmp_path, capsys) -> None:
    from sb3_hepn.run.cli import main
    from tests.test_cli import _config

    config = _config(tmp_path, algo="gcs", policy="GCSPolicy", policy_kwargs={"net_arch": [16]})
    runs = str(tmp_path / "runs")
    assert (
        main(["train", "--task", "rendezvous", "--algo", "gcs", "--config", str(config), "-f", runs, "--no-progress"])
        == 0
    )
    model = tmp_path / "runs" / "rendezvous" / "gcs_seed0" / "model.zip"
    assert main(["export", "--model", str(model), "--onnx", str(tmp_path / "gcs.onnx")]) == 0
    assert "onnxruntime matches torch on real rows" in capsys.readouterr().out

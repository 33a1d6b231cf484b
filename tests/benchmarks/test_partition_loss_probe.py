"""The partition-loss probe (benchmarks.partition_loss): its numbers are what they claim to be."""

import itertools
import json

import pytest
import torch

from benchmarks import partition_loss as probe
from sb3_hepn.nn.hierarchy import partition_loss
from sb3_hepn.run.config import default_config, load_config
from sb3_hepn.run.models import build_model


def _model(n_agents: int = 2):
    """HEPN with the dense loss, as the probe trains it (the grid's preset)."""
    overrides = {"env_kwargs": {"n_agents": n_agents}, "n_envs": 1, "n_steps": 16}
    config = load_config(default_config("pursuit"), "pursuit", "hepn", overrides, preset="reward_only")
    model = build_model(config, seed=0)
    model.learn(16 * n_agents)
    return model


def test_best_partition_is_the_minimum_over_every_hard_assignment():
    """Against a plain loop over every assignment of the first rollout graph's nodes."""
    model = _model()
    buffer = model.rollout_buffer
    rows = torch.as_tensor(buffer.observations.reshape(-1, buffer.observations.shape[-1])).float()
    graph = probe._graph(model.policy, rows)
    X, A, mask = graph.X[:1, :, 0], graph.A[:1], graph.mask[:1]
    K, M = 3, mask.shape[1]
    for row in probe.best_partition(model, [1.0, 0.3], graphs=1):
        assert row["nodes"] == M and row["graphs"] == 1
        losses = []
        for labels in itertools.product(range(K), repeat=M):
            P = torch.nn.functional.one_hot(torch.tensor([labels]), K).float() * mask[..., None]
            losses.append(float(partition_loss(P, X, A, mask, row["sigma"], 1.0, "none")))
        assert row["best_hard_partition_loss"] == pytest.approx(min(losses), abs=1e-6)
        uniform = torch.full((1, M, K), 1.0 / K) * mask[..., None]
        assert row["uniform_assignment_loss"] == pytest.approx(float(partition_loss(uniform, X, A, mask, row["sigma"])))
        assert max(losses) > min(losses)  # the search has something to choose from


def test_training_terms_are_consistent(capsys):
    model = _model()
    terms = probe.training_terms(model, "now")
    assert terms["partition_loss"] == terms["partition_loss"]  # not NaN
    assert abs(terms["partition_loss"] - (terms["L_cut"] + terms["L_orth"])) < 0.05  # beta 1; rows of one rollout
    assert terms["policy_grad_norm"] > 0 and terms["partition_grad_norm"] > 0
    assert 0.0 <= terms["assignment_entropy"] <= 1.0 + 1e-6
    assert 1.0 <= terms["clusters_used"] <= 3.0
    json.dumps(terms)


def test_the_partition_gradient_reaches_only_the_modules_before_the_assignment():
    """P comes from the low-level EGN and the cluster module: the high level and the action
    module get no gradient from the partition loss, and the per-module norms add up."""
    terms = probe.training_terms(_model(), "now")
    modules = terms["grad_norms_per_module"]
    assert modules["egn_high"]["partition"] == 0.0 and modules["action_module"]["partition"] == 0.0
    assert modules["ecm"]["partition"] > 0 and modules["egn_low"]["partition"] > 0
    for which in ("policy", "partition"):
        total = sum(m[which] ** 2 for m in modules.values()) ** 0.5
        assert total == pytest.approx(terms[f"{which}_grad_norm"], rel=1e-5)

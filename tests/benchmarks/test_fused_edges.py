"""The fused EGN edge kernel of ``benchmarks/fused_edges`` (a measured prototype, not used by the
package) computes what :class:`~sb3_hepn.nn.egn.EGNLayer` computes, so its timings compare like
with like. The kernel is compiled once per machine (about 40 s; torch's extension cache)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from benchmarks import fused_edges
from sb3_hepn import HEPNPPO, make_vec_env
from sb3_hepn.nn.egn import EGNLayer


@pytest.fixture(scope="module")
def ext():
    kernel, _ = fused_edges.build()
    return kernel


def test_the_kernel_gives_the_eager_layers_outputs_and_gradients(ext):
    """Seeded random graphs of 3, 4, 7 and 9 nodes with absent nodes, random edge weights and the
    coordinate MLP at full gain: the outputs and the gradients of X, H, A and every weight agree."""
    assert fused_edges.check(ext, cases=8) < 1e-5


@pytest.mark.parametrize("task", ["rendezvous", "pursuit", "resource_collection"])
def test_hepn_under_the_fused_layers_equals_eager_hepn_on_every_task(ext, task):
    """On a task's own observation rows, HEPN's actor and critic give the same outputs and parameter
    gradients with the kernel in every EGN layer (low and high level) as without; afterwards the
    eager layer is back."""
    venv = make_vec_env(task, 2, dict(n_agents=5), seed=3)
    model = HEPNPPO("HEPNPolicy", venv, n_steps=8, seed=0, policy_kwargs=dict(layout=venv.layout))
    obs = np.concatenate(
        [venv.reset()] + [venv.step(np.random.default_rng(k).uniform(-1, 1, (venv.num_envs, 2)))[0] for k in range(3)]
    )
    obs = torch.as_tensor(obs, dtype=torch.float32)
    actions = torch.as_tensor(np.random.default_rng(0).uniform(-1, 1, (len(obs), 2)), dtype=torch.float32)
    policy = model.policy

    def outputs_and_gradients() -> list[torch.Tensor]:
        policy.zero_grad(set_to_none=True)
        values, log_prob, _, _, losses = policy.evaluate_actions_normalized(obs, actions, team_size=5)  # trainer's
        loss = values.sum() + log_prob.sum() + sum(losses.values())
        loss.backward()
        grads = [p.grad.clone() for p in policy.parameters() if p.grad is not None]
        return [values.detach(), log_prob.detach(), *grads]

    eager_forward = EGNLayer.forward
    eager = outputs_and_gradients()
    with fused_edges.fused_egn_layers(ext):
        assert EGNLayer.forward is not eager_forward
        fused = outputs_and_gradients()
    assert EGNLayer.forward is eager_forward
    assert len(eager) == len(fused) > 10
    for u, v in zip(eager, fused):
        torch.testing.assert_close(v, u, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("widths", [dict(message_dim=8), dict(message_dim=16, coord_hidden_dim=32)])
def test_the_kernel_refuses_widths_it_was_not_compiled_for(ext, widths):
    layer = EGNLayer(32, 2, **widths)
    X, H = torch.randn(4, 3, 2, 2), torch.randn(4, 3, 32)
    A, mask = (1 - torch.eye(3)).expand(4, 3, 3), torch.ones(4, 3, dtype=torch.bool)
    with pytest.raises(ValueError, match="compiled for"):
        fused_edges.fused_layer_forward(ext, layer, X, H, A, mask)
    with pytest.raises(ValueError, match="compiled for"):
        fused_edges.fused_layer_forward(ext, EGNLayer(32, 2, message_dim=16), torch.randn(4, 3, 2, 3), H, A, mask)

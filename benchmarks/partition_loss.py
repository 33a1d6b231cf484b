"""What HEPN's partition loss does during training: its terms, its gradient against the policy's,
and how far the best hard partition of an observed graph lies below an uninformative one.

For one task and team size: train HEPN with the paper's dense loss (the shipped config under the
learning grid's ``reward_only`` preset: ``HEPNPolicy``'s own partition), and at the start and after
``--steps`` agent-steps measure on the last rollout's rows

- the partition loss ``L_cut + beta L_orth`` of the actor, and each term;
- the norms of the actor's gradients of the PPO policy loss (``-A log pi`` with normalised
  advantages) and of the partition loss, side by side, over the whole actor and per module
  (``embed``, ``egn_low``, ``ecm``, ...: where the partition loss's gradient dominates, Adam
  scales the step to the learning rate whatever the loss's weight);
- the entropy of the soft assignment ``P`` (per present node, in units of ``log K``) and the
  number of clusters the hard assignment ``argmax P`` uses per graph;

and, on ``--graphs`` of those rows, the lowest partition loss over every hard assignment of the
nodes to the K clusters (enumerated: ``K^M`` of them), against the loss of the uniform ``P = 1/K``,
for each ``--sigmas``. Prints one JSON line per measurement.

Run: ``python -m benchmarks.partition_loss --task pursuit --agents 8 --steps 120000``
"""

from __future__ import annotations

import argparse
import itertools
import json
import math

import numpy as np


def _graph(policy, obs):
    from sb3_hepn.nn.egn import mask_graph
    from sb3_hepn.nn.graph import observation_to_graph

    rows = policy._features(obs)[:, policy._actor_slice]
    return mask_graph(observation_to_graph(rows, policy.actor.layout, policy.actor.use_sin))


def training_terms(model, tag: str) -> dict:
    """The partition loss's terms, gradient and assignment on the model's last rollout."""
    import torch

    from sb3_hepn.nn.hierarchy import partition_loss_terms

    policy, buffer = model.policy, model.rollout_buffer
    obs = torch.as_tensor(buffer.observations.reshape(-1, buffer.observations.shape[-1])).float()
    actions = torch.as_tensor(buffer.actions.reshape(-1, buffer.actions.shape[-1])).float()
    advantages = torch.as_tensor(buffer.advantages.reshape(-1)).float()
    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    named = [(name, p) for name, p in policy.actor.network.named_parameters() if p.requires_grad]
    params = [p for _, p in named]
    mean_actions, losses = policy.actor.forward_with_losses(policy._features(obs)[:, policy.layout.actor_slice])
    log_prob = policy._distribution(mean_actions).log_prob(actions)
    partition = losses["partition_loss"]
    policy_loss = -(advantages * log_prob).mean()
    grads = {
        "policy": torch.autograd.grad(policy_loss, params, retain_graph=True, allow_unused=True),
        "partition": torch.autograd.grad(partition, params, allow_unused=True),
    }

    def norm(which, module=None):
        squares = [
            float((g**2).sum())
            for (name, _), g in zip(named, grads[which])
            if g is not None and (module is None or name.split(".")[0] == module)
        ]
        return math.sqrt(sum(squares))

    modules = dict.fromkeys(name.split(".")[0] for name, _ in named)
    per_module = {m: {"policy": norm("policy", m), "partition": norm("partition", m)} for m in modules}
    policy_norm, partition_norm = norm("policy"), norm("partition")
    with torch.no_grad():
        graph = _graph(policy, obs)
        network = policy.actor.network
        P = network(*graph, readout_nodes=1, with_partition_loss=False).P
        entropy = -(P.clamp_min(1e-12).log() * P).sum(-1) / math.log(P.shape[-1])
        cut, orth = partition_loss_terms(P, graph.X[:, :, 0], graph.A, graph.mask, network.sigma)
        hard = P.argmax(-1)
        used = [len(torch.unique(h[m])) for h, m in zip(hard, graph.mask)]
    return {
        "at": tag,
        "agent_steps": model.num_timesteps,
        "partition_loss": float(partition.detach()),
        "L_cut": float(cut.mean()),
        "L_orth": float(orth.mean()),
        "policy_grad_norm": policy_norm,
        "partition_grad_norm": partition_norm,
        "grad_norms_per_module": per_module,
        "assignment_entropy": float(entropy[graph.mask].mean()),
        "clusters_used": float(np.mean(used)),
    }


def best_partition(model, sigmas: list[float], graphs: int) -> list[dict]:
    """Lowest partition loss over all hard assignments of ``graphs`` rollout graphs, against uniform P."""
    import torch

    from sb3_hepn.nn.hierarchy import partition_loss

    policy, buffer = model.policy, model.rollout_buffer
    obs = torch.as_tensor(buffer.observations.reshape(-1, buffer.observations.shape[-1])).float()
    step = max(1, len(obs) // graphs)
    graph = _graph(policy, obs[::step][:graphs])
    K, M, beta = policy.actor.network.ecm.n_clusters, graph.mask.shape[1], policy.actor.network.beta
    hard = torch.nn.functional.one_hot(torch.tensor(list(itertools.product(range(K), repeat=M))), K).float()
    out = []
    for sigma in sigmas:
        best, uniform = [], []
        for b in range(graph.mask.shape[0]):
            X, A, mask = graph.X[b : b + 1, :, 0], graph.A[b : b + 1], graph.mask[b : b + 1]
            n = len(hard)
            P = hard * mask[..., None]
            losses = partition_loss(
                P, X.expand(n, -1, -1), A.expand(n, -1, -1), mask.expand(n, -1), sigma, beta, "none"
            )
            best.append(float(losses.min()))
            flat = torch.full((1, M, K), 1.0 / K) * mask[..., None]
            uniform.append(float(partition_loss(flat, X, A, mask, sigma, beta, "none")))
        out.append(
            {
                "sigma": sigma,
                "graphs": len(best),
                "nodes": M,
                "best_hard_partition_loss": float(np.mean(best)),
                "uniform_assignment_loss": float(np.mean(uniform)),
            }
        )
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="pursuit", help="the task")
    parser.add_argument("--agents", type=int, default=4, help="team size N")
    parser.add_argument("--steps", type=int, default=60_000, help="agent-steps of training between the measurements")
    parser.add_argument("--seed", type=int, default=0, help="training seed")
    parser.add_argument("--graphs", type=int, default=40, help="graphs for the best-partition search")
    parser.add_argument("--sigmas", type=float, nargs="+", default=[1.0, 0.5, 0.3, 0.2], help="affinity scales")
    args = parser.parse_args(argv)
    import torch

    from sb3_hepn.run.config import default_config, load_config
    from sb3_hepn.run.models import build_model

    torch.set_num_threads(1)
    overrides = {"env_kwargs": {"n_agents": args.agents}}
    config = load_config(default_config(args.task), args.task, "hepn", overrides, preset="reward_only")
    model = build_model(config, seed=args.seed)
    head = {"task": args.task, "N": args.agents, "seed": args.seed}
    model.learn(model.n_steps * model.n_envs)  # one rollout (SB3's n_envs: rows, copies x agents)
    print(json.dumps({**head, **training_terms(model, "start")}), flush=True)
    for row in best_partition(model, args.sigmas, args.graphs):
        print(json.dumps({**head, **row}), flush=True)
    model.learn(args.steps, reset_num_timesteps=False)
    print(json.dumps({**head, **training_terms(model, "trained")}), flush=True)


if __name__ == "__main__":
    main()

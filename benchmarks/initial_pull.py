"""Initial pull: what the untrained actor of a grid cell commands at the first state its training sees.

A graph actor's untrained command is a draw of its initial weights. For each cell (a task, team
size, method and seed of a grid spec) this builds the cell's model as ``benchmarks/learning.py``
does (same config, seed and env seeds), resets its env (the state its training starts from), and
reads the deterministic command ``a`` of every agent of every env copy. From each agent's own
graph (its observation: the ego at the origin, the others as relative positions) it measures

- ``cos_centroid``: the cosine between ``a`` and the direction to the centroid of the agents the
  ego sees (itself included), averaged over the agents;
- ``cos_prey``: the same for the direction to the prey (Pursuit; agents that see it);
- ``speed``: the mean norm of ``a`` (before the action box clips it).

Beside each cell it lists the grid's final score for that cell (``--grid-out``), to read whether
the draw of the initial pull predicts where a cell ends. Nothing trains; a cell takes seconds.

Run: ``python -m benchmarks.initial_pull --grid benchmarks/grid_hierarchy.yml --task pursuit
--n-agents 16 --methods egnn hepn-nopart hepn-res-vec --seeds 0 1 2 3 4 --grid-out
results/grid_hierarchy --out results/probes/initial_pull_pursuit16.jsonl``
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import yaml

from benchmarks.learning import cell_name, cell_run_config, grid_cells


def _cosine(a, d):

    return (a * d).sum(-1) / (a.norm(dim=-1) * d.norm(dim=-1)).clamp_min(1e-12)


def pull_statistics(command, positions, mask, types) -> dict[str, float]:
    """``cos_centroid``, ``cos_prey`` (NaN when no agent sees a prey) and ``speed`` of the commands
    ``command`` (B, 2) of egos whose graphs have node positions ``positions`` (B, M, 2; the ego,
    node 0, at the origin), present nodes ``mask`` (B, M) and node types ``types`` (M,)."""
    from envs.layout import NODE_TYPES

    agents = (mask & (types == NODE_TYPES.index("agent"))).to(positions.dtype)  # the ego is one
    centroid = (positions * agents[..., None]).sum(1) / agents.sum(1, keepdim=True)
    stats = {"cos_centroid": _cosine(command, centroid).mean().item(), "speed": command.norm(dim=-1).mean().item()}
    prey = mask & (types == NODE_TYPES.index("prey"))
    seen = prey.any(1)
    direction = (positions * prey[..., None].to(positions.dtype)).sum(1)
    stats["cos_prey"] = _cosine(command[seen], direction[seen]).mean().item() if seen.any() else float("nan")
    return stats


def first_commands(cell: dict[str, Any]) -> dict[str, float]:
    """:func:`pull_statistics` of the untrained actor of ``cell`` at its training's first state."""
    import torch

    from sb3_hepn.nn.egn import mask_graph
    from sb3_hepn.nn.graph import node_type_indices, observation_to_graph
    from sb3_hepn.run.models import build_model

    model = build_model(cell_run_config(cell), cell["seed"])
    try:
        layout = model.env.layout
        obs = torch.as_tensor(model.env.reset())
        with torch.no_grad():
            command = model.policy.get_distribution(obs).distribution.mean
        X, _, _, mask = mask_graph(observation_to_graph(obs[:, layout.actor_slice], layout.actor))
    finally:
        model.env.close()
    return pull_statistics(command, X[:, :, 0], mask, node_type_indices(layout.actor))


def _score(grid_out: Path | None, cell: dict[str, Any]) -> float | None:
    path = None if grid_out is None else grid_out / "cells" / f"{cell_name(cell)}.json"
    return json.loads(path.read_text())["in_dist"]["normalised_score"] if path and path.exists() else None


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--grid", required=True, help="the grid spec whose cells are read")
    parser.add_argument("--task", required=True, help="the task")
    parser.add_argument("--n-agents", type=int, required=True, help="the team size")
    parser.add_argument("--methods", nargs="+", required=True, help="graph methods of the grid")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds")
    parser.add_argument("--grid-out", help="the grid's output folder, for each cell's final score")
    parser.add_argument("--out", required=True, help="the JSON-lines file to write (one line per cell)")
    parser.add_argument("--smoke", action="store_true", help="tiny networks and rollouts (tests)")
    args = parser.parse_args(argv)
    with open(args.grid) as f:
        spec = yaml.safe_load(f)
    # one cell per method: its settings, with each seed asked for (a seed the spec does not run too)
    cells = {
        (c["task"], c["n_agents"], c["method"]): c
        for c in grid_cells(spec, smoke=args.smoke)
        if c["task"] == args.task and c["n_agents"] == args.n_agents
    }
    missing = [m for m in args.methods if (args.task, args.n_agents, m) not in cells]
    if missing:
        parser.error(f"the grid has no {args.task} N = {args.n_agents} cell of {', '.join(missing)}")
    grid_out = Path(args.grid_out) if args.grid_out else None
    rows = []
    print("| method | seed | cos to centroid | cos to prey | speed | final score |")
    print("|---|---|---|---|---|---|")
    for method in args.methods:
        for seed in args.seeds:
            cell = {**cells[(args.task, args.n_agents, method)], "seed": seed}
            row = {"task": args.task, "n_agents": args.n_agents, "method": method, "seed": seed, **first_commands(cell)}
            row["score"] = _score(grid_out, cell)
            rows.append(row)
            score = "-" if row["score"] is None else f"{row['score']:.2f}"
            print(
                f"| {method} | {seed} | {row['cos_centroid']:+.2f} | {row['cos_prey']:+.2f} | {row['speed']:.3f} "
                f"| {score} |",
                flush=True,
            )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))
    tmp.replace(out)


if __name__ == "__main__":
    main()

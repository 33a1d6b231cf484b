"""Gate probe: where does ``hepn-res`` lose to the flat EGNN, in the gates or before them?

``hepn-res`` (``HEPNPolicy(residual_hierarchy=True)``) is the flat EGN's neighbour readout plus the
hierarchy's cluster vectors ``Xhat_map`` and scalars ``H_map``, times two gates ``(g_x, g_h)`` that
start at 0. With both gates held at 0 the actor and critic are the flat EGNN's functions (the
cluster module and the high-level EGN have no influence, bit for bit), so a grid cell trained that
way separates the hierarchy's effect from everything else that differs between the two methods.

``hepn-res-vec`` (``cluster_scalars=False``) has the one gate ``g_x``: ``closed`` holds it, and
``closed_h`` is refused (it would hold nothing). ``--method`` picks which of the two is probed.

Each variant trains one cell of a grid spec (``benchmarks/learning.py``'s ``run_cell``: the same
budget, settings, evaluation seeds and stored fields) with one intervention:

- ``closed``: both gates held at 0 (their gradients zeroed, so Adam never moves them);
- ``closed_x`` / ``closed_h``: only ``g_x`` (cluster vectors) or only ``g_h`` (cluster scalars) held;
- ``free_nopart``: the gates free, no partition loss (the assignment trained by the PPO losses alone).

A finished cell is stored as ``<out>/cells/<task>__N<n>__<method>__seed<k>__<variant>.json`` and
never rerun; ``<out>/gate_probe.md`` tabulates every stored cell beside the grid's own ``egnn`` and
``<method>`` cells of the same task, team size and seed.

Run: ``python -m benchmarks.gate_probe --grid benchmarks/grid_hierarchy_guided.yml --task
resource_collection --n-agents 8 --seeds 0 1 2 --variants closed --grid-out
results/grid_hierarchy_guided --out results/gate_probe/guided``
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import yaml

from benchmarks.learning import _write_atomic, cell_name, code_version, grid_cells, run_cell

#: the methods with hierarchy gates (``residual_hierarchy=True``)
METHODS = ("hepn-res", "hepn-res-vec")
#: variant -> (which gates are held at 0: (g_x, g_h), config overrides)
VARIANTS: dict[str, tuple[tuple[bool, bool], dict[str, Any]]] = {
    "closed": ((True, True), {}),
    "closed_x": ((True, False), {}),
    "closed_h": ((False, True), {}),
    "free_nopart": ((False, False), {"partition_coef": 0.0}),
}


def hold_gates(model, held: tuple[bool, bool]) -> None:
    """Zero the gradient of the held gates ``(g_x, g_h)`` of every HEPN network of ``model``'s policy,
    so they stay at their initial 0 (Adam's moments of an element whose gradient is always 0 stay 0).

    :raises ValueError: the policy has no gates, or holding ``g_h`` alone of a policy without it
    """
    import torch

    gates = [m.hierarchy_gate for m in model.policy.modules() if getattr(m, "hierarchy_gate", None) is not None]
    if not gates:
        raise ValueError(f"the policy has no hierarchy gates (methods {', '.join(METHODS)} have them)")
    for gate in gates:
        own = held[: gate.numel()]  # without cluster scalars: g_x alone
        if not any(own) and any(held):
            raise ValueError("the policy has the one gate g_x (cluster_scalars=False): holding g_h alone holds nothing")
        keep = torch.tensor([0.0 if h else 1.0 for h in own])
        gate.register_hook(lambda grad, keep=keep: grad * keep.to(grad))


def probe_cell(cell: dict[str, Any], variant: str, out: Path) -> Path:
    """Train and store one cell with ``variant``'s intervention (skipped if stored)."""
    held, overrides = VARIANTS[variant]
    path = out / "cells" / f"{cell_name(cell)}__{variant}.json"
    if path.exists():
        print(f"skip {path.name}: stored", flush=True)
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    cell = {**cell, "hyperparams": {**(cell.get("hyperparams") or {}), **overrides}}
    result = run_cell(cell, code_version(), prepare=lambda model: hold_gates(model, held))
    result["variant"] = variant
    _write_atomic(path, result)
    print(f"done {path.name}: score {result['in_dist']['normalised_score']:.3f}", flush=True)
    return path


def _row(name: str, result: dict[str, Any]) -> str:
    score = result["in_dist"]
    part = result.get("partition") or {}
    gates = " / ".join(f"{part[k]:.3f}" for k in ("gate_x", "gate_h") if k in part) or "-"
    collisions = f"{score['collisions_mean']:.0f}" if "collisions_mean" in score else "-"  # not every task's metric
    return (
        f"| {name} | {result['seed']} | {score['normalised_score']:.2f} | {collisions} "
        f"| {gates} | {result['train_seconds']:.0f} |"
    )


def report(out: Path, grid_out: Path | None) -> str:
    """``gate_probe.md``: every probe cell, with the grid's egnn cell and own method's cell of its seed."""
    lines = [
        "# Gate probe",
        "",
        "`python -m benchmarks.gate_probe`: `hepn-res` (or `hepn-res-vec`) cells of a grid spec trained with",
        "gates held at 0 (`closed`: every gate; `closed_x`, `closed_h`: one) or without the partition loss",
        "(`free_nopart`), beside the grid's own `egnn` and same-method cells. Score: deterministic,",
        "normalised (1.0 the scripted reference, 0.0 random commands); collisions per episode; gates at the",
        "end of training.",
        "",
        "| run | seed | score | collisions | g_x / g_h | train s |",
        "|---|---|---|---|---|---|",
    ]
    probes = [json.loads(path.read_text()) for path in sorted((out / "cells").glob("*.json"))]
    cells = {cell_name(result): result for result in probes}
    for key, probed in sorted(cells.items()):  # per grid cell: the grid's own runs, then the probes
        for method in ("egnn", probed["method"]) if grid_out else ():
            grid_cell = grid_out / "cells" / f"{cell_name({**probed, 'method': method})}.json"
            if grid_cell.exists():
                lines.append(_row(f"{method} (grid)", json.loads(grid_cell.read_text())))
        lines += [_row(f"{r['method']}, {r['variant']}", r) for r in probes if cell_name(r) == key]
    text = "\n".join(lines) + "\n"
    (out / "gate_probe.md").write_text(text)
    return text


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--grid", required=True, help="the grid spec whose cells are probed")
    parser.add_argument("--method", choices=METHODS, default="hepn-res", help="the gated method probed")
    parser.add_argument("--task", required=True, help="the task")
    parser.add_argument("--n-agents", type=int, required=True, help="the team size")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds")
    parser.add_argument("--variants", nargs="+", choices=sorted(VARIANTS), default=["closed"], help="interventions")
    parser.add_argument("--out", required=True, help="output folder (cells/ and gate_probe.md)")
    parser.add_argument("--grid-out", help="the grid's output folder, for its egnn and same-method cells beside")
    parser.add_argument("--report-only", action="store_true", help="only rewrite gate_probe.md")
    parser.add_argument("--smoke", action="store_true", help="tiny networks and rollouts (tests)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    if not args.report_only:
        with open(args.grid) as f:
            spec = yaml.safe_load(f)
        wanted = {(args.task, args.n_agents, args.method, seed) for seed in args.seeds}
        cells = grid_cells(spec, smoke=args.smoke)
        cells = [c for c in cells if (c["task"], c["n_agents"], c["method"], c["seed"]) in wanted]
        if len(cells) != len(wanted):
            parser.error(f"the grid has no {args.method} cell for every seed of {args.task} N = {args.n_agents}")
        for variant in args.variants:
            for cell in cells:
                probe_cell(cell, variant, out)
    print(report(out, Path(args.grid_out) if args.grid_out else None))


if __name__ == "__main__":
    main()

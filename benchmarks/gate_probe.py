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
- ``free_nopart``: the gates free, no partition loss (the assignment trained by the PPO losses alone);
- ``closed_egnn_init``: ``closed``, started from the grid's ``egnn`` cell of the same seed: its initial
  weights copied into the low-level EGN, the readout and the critic (:func:`copy_egnn_start`), and
  the random state that cell's training starts from. The run then differs from that ``egnn`` cell
  only by the cluster module trained beside it and by floating-point summation order, so it tells
  whether a gap to EGNN on a seed is the initial draw (it scores as the ``egnn`` cell) or the
  training (it does not).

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
from typing import Any, NamedTuple

import yaml

from benchmarks.learning import _write_atomic, cell_name, cell_run_config, code_version, grid_cells, run_cell

#: the methods with hierarchy gates (``residual_hierarchy=True``)
METHODS = ("hepn-res", "hepn-res-vec")


class Variant(NamedTuple):
    """One intervention: which gates are held at 0 ``(g_x, g_h)``, config overrides, and whether the
    run starts from the ``egnn`` cell's initial weights and random state."""

    held: tuple[bool, bool]
    overrides: dict[str, Any]
    egnn_start: bool = False


VARIANTS: dict[str, Variant] = {
    "closed": Variant((True, True), {}),
    "closed_x": Variant((True, False), {}),
    "closed_h": Variant((False, True), {}),
    "free_nopart": Variant((False, False), {"partition_coef": 0.0}),
    "closed_egnn_init": Variant((True, True), {}, egnn_start=True),
}
#: EGNN's parameter path -> the gated HEPN's (``EGNNPolicy`` -> ``HEPNPolicy``), first match per part
_EGNN_TO_HEPN = (
    ("actor.", "actor.network."),
    ("critic.network.", "critic.network.network."),
    (".egn.", ".egn_low."),
    (".readout.", ".neighbour_readout."),
)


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


def _hepn_key(egnn_key: str) -> str:
    for old, new in _EGNN_TO_HEPN:
        egnn_key = egnn_key.replace(old, new, 1)
    return egnn_key


def _readout_first_layer(source, target):
    """``target``'s ``phi_o[0].weight`` with ``source``'s columns where they read the same inputs:
    the Gram entries of the basis vectors both have (the first ones), ``h_i`` and ``m_i``."""
    weight = target.phi_o[0].weight.detach().clone()
    source_pairs, target_pairs = source.ego_pairs.T.tolist(), target.ego_pairs.T.tolist()
    hidden, message = source.u_i.in_features, source.u_i.out_features
    # the inputs, in order: [Gram pairs, h_i, extra scalars (target only), m_i]
    columns = [target_pairs.index(pair) for pair in source_pairs]
    columns += range(len(target_pairs), len(target_pairs) + hidden)
    columns += range(weight.shape[1] - message, weight.shape[1])
    weight[:, columns] = source.phi_o[0].weight.detach()
    return weight


def copy_egnn_start(model, egnn_model) -> int:
    """Copy ``egnn_model``'s (an ``EGNNPolicy`` model's) parameters into the gated HEPN ``model``'s
    low-level EGN, neighbour readout, critic and ``log_std``, where they compute the same thing.

    The readout's first layer takes the EGNN columns of the inputs both have; its last layer (the
    actor's) the EGNN rows of the basis vectors both have. What the closed gates multiply by 0 (the
    cluster vectors' columns and rows, the cluster module, the high-level EGN) keeps HEPN's draw.
    With the gates at 0 the two policies then compute the same actions and values.

    :return: the number of tensors copied
    :raises ValueError: a parameter of ``egnn_model`` has no place in ``model``
    """
    import torch

    target = model.policy.state_dict()
    readouts = {
        name: module for name, module in model.policy.named_modules() if type(module).__name__ == "NeighbourReadout"
    }
    egnn_readouts = {
        _hepn_key(name + "."): module
        for name, module in egnn_model.policy.named_modules()
        if type(module).__name__ == "NeighbourReadout"
    }
    copied = {}
    for key, value in egnn_model.policy.state_dict().items():
        new_key = _hepn_key(key)
        if new_key not in target:
            raise ValueError(f"the HEPN policy has no parameter for EGNN's {key} (looked for {new_key})")
        old = target[new_key]
        readout_key = next((k for k in egnn_readouts if new_key.startswith(k)), None)
        if old.shape == value.shape:
            copied[new_key] = value
        elif readout_key and new_key == readout_key + "phi_o.0.weight":
            copied[new_key] = _readout_first_layer(egnn_readouts[readout_key], readouts[readout_key[:-1]])
        elif readout_key and new_key.startswith(readout_key + "phi_o.2."):  # the actor's basis coefficients
            rows = old.detach().clone()
            rows[: value.shape[0]] = value
            copied[new_key] = rows
        else:
            raise ValueError(f"EGNN's {key} {tuple(value.shape)} does not fit HEPN's {new_key} {tuple(old.shape)}")
    with torch.no_grad():
        model.policy.load_state_dict({**target, **copied})
    return len(copied)


def egnn_start(model, cell: dict[str, Any]) -> None:
    """Start ``model`` (the gated HEPN of ``cell``) as the grid's ``egnn`` cell of the same seed
    starts: build that cell's model (which seeds every random generator as its own run does and
    leaves them where its training begins), copy its weights (:func:`copy_egnn_start`), close it."""
    from sb3_hepn.run.models import build_model

    egnn_cell = {**cell, "method": "egnn"}
    egnn_model = build_model(cell_run_config(egnn_cell), egnn_cell["seed"])
    try:
        copy_egnn_start(model, egnn_model)
    finally:
        egnn_model.env.close()


def probe_cell(cell: dict[str, Any], variant: str, out: Path) -> Path:
    """Train and store one cell with ``variant``'s intervention (skipped if stored)."""
    held, overrides, from_egnn = VARIANTS[variant]
    path = out / "cells" / f"{cell_name(cell)}__{variant}.json"
    if path.exists():
        print(f"skip {path.name}: stored", flush=True)
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    cell = {**cell, "hyperparams": {**(cell.get("hyperparams") or {}), **overrides}}

    def prepare(model) -> None:
        if from_egnn:
            egnn_start(model, cell)
        hold_gates(model, held)

    result = run_cell(cell, code_version(), prepare=prepare)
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

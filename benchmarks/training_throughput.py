"""Training throughput of HEPN-PPO against SB3's MlpPolicy PPO, side by side in one run.

Every cell trains on the same VecEnv (Rendezvous, ``--copies`` env copies of N agents) with
the same rollout settings (``n_steps`` 200 per row, one full-batch minibatch, 5 epochs) and
reports training agent-steps/s (rollout collection plus updates, after one warm-up update)
and the peak resident memory of its own process (each cell runs in a fresh subprocess).

Run: ``python -m benchmarks.training_throughput [--agents 4 8 16] [--memory-agents 32]``
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from typing import Any, NamedTuple

from sb3_hepn.run.algos import ALGOS


class Variant(NamedTuple):
    """What one throughput cell trains."""

    policy: str | None  #: HEPNPPO policy alias, or None for SB3's own PPO("MlpPolicy")
    policy_kwargs: dict[str, Any]  #: on top of the policy's defaults
    description: str


#: the registry's methods at their policies' defaults (hepn-nopart times as hepn), and variants
METHODS: dict[str, Variant] = {
    "sb3-mlp": Variant(None, {}, "SB3 PPO MlpPolicy (reference)"),
    **{
        name: Variant(spec.policy, dict(spec.policy_fixed), spec.description)
        for name, spec in ALGOS.items()
        if not spec.fixed
    },
    "hepn-wide": Variant(
        "HEPNPolicy",
        dict(hidden_dim=128, message_dim=128, n_layers=2),
        "HEPN at Table 1's width: hidden 128, messages 128, 2+1 EGN layers",
    ),
    "egnn-2": Variant("EGNNPolicy", dict(n_layers=2), "flat EGNN with 2 EGN layers"),
}


def run_cell(
    method: str, n_agents: int, copies: int, updates: int, chunk: int | None, neighbours: int | None = None
) -> dict:
    import torch
    from stable_baselines3 import PPO

    from sb3_hepn import HEPNPPO, make_vec_env

    torch.set_num_threads(2)
    venv = make_vec_env("rendezvous", copies, dict(n_agents=n_agents, max_neighbours=neighbours), seed=0)
    rows = 200 * venv.num_envs
    variant = METHODS[method]
    if variant.policy is None:
        model = PPO("MlpPolicy", venv, n_steps=200, batch_size=rows, n_epochs=5, seed=0)
    else:
        model = HEPNPPO(
            variant.policy,
            venv,
            n_steps=200,
            gradient_chunk_size=chunk,
            seed=0,
            policy_kwargs=dict(layout=venv.layout, **variant.policy_kwargs),
        )
    start = time.perf_counter()
    model.learn(rows)  # warm-up: allocations, numba, first update
    if updates > 0:
        start = time.perf_counter()
        model.learn(updates * rows, reset_num_timesteps=False)
    seconds = time.perf_counter() - start
    updates = max(updates, 1)
    peak_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    return {
        "method": method,
        "N": n_agents,
        "neighbours": neighbours,
        "agent_steps_per_s": updates * rows / seconds,
        "peak_gb": peak_gb,
    }


def _subprocess_cell(method: str, n_agents: int, args) -> dict:
    cmd = [
        sys.executable,
        "-m",
        "benchmarks.training_throughput",
        "--cell",
        method,
        str(n_agents),
        "--copies",
        str(args.copies),
        "--updates",
        str(args.updates),
    ]
    if args.chunk:
        cmd += ["--chunk", str(args.chunk)]
    if getattr(args, "neighbours", None):
        cmd += ["--neighbours", str(args.neighbours)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agents", type=int, nargs="+", default=[4, 8, 16])
    parser.add_argument("--memory-agents", type=int, nargs="*", default=[32], help="N for the peak-memory row")
    parser.add_argument("--methods", nargs="+", default=[m for m in METHODS if m != "hepn-wide"], choices=list(METHODS))
    parser.add_argument("--copies", type=int, default=4)
    parser.add_argument("--updates", type=int, default=1)
    parser.add_argument("--chunk", type=int, default=2048, help="HEPN gradient_chunk_size (rows)")
    parser.add_argument("--neighbours", type=int, default=None, help="the env's max_neighbours (default: all)")
    parser.add_argument("--cell", nargs=2, metavar=("METHOD", "N"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.cell:
        print(
            json.dumps(
                run_cell(args.cell[0], int(args.cell[1]), args.copies, args.updates, args.chunk, args.neighbours)
            )
        )
        return

    print(
        f"Rendezvous, {args.copies} copies, n_steps 200, 1 minibatch, 5 epochs; "
        f"HEPN gradient chunks of {args.chunk} rows"
    )
    print(f"{'method':<10} {'N':>3} {'agent-steps/s':>14} {'x MLP':>7} {'peak GB':>8}")
    from benchmarks.env_throughput import _rate, vecenv_step

    for n in args.agents + list(args.memory_agents):
        env_rate = _rate(vecenv_step("rendezvous", n, args.copies), args.copies * n, 1.0)
        print(f"env only (VecEnv, {args.copies} copies, random actions), N={n}: {env_rate:,.0f} agent-steps/s")
    for n in args.agents:
        cells = {m: _subprocess_cell(m, n, args) for m in args.methods}
        reference = cells.get("sb3-mlp", {}).get("agent_steps_per_s")
        for m, c in cells.items():
            ratio = c["agent_steps_per_s"] / reference if reference else float("nan")
            print(f"{m:<10} {n:>3} {c['agent_steps_per_s']:>14,.0f} {ratio:>7.3f} {c['peak_gb']:>8.2f}", flush=True)
    for n in args.memory_agents:
        for m in [m for m in args.methods if m != "hepn-wide"]:
            c = _subprocess_cell(m, n, argparse.Namespace(**{**vars(args), "updates": 0}))
            print(f"{m:<10} {n:>3} {c['agent_steps_per_s']:>14,.0f} {'':>7} {c['peak_gb']:>8.2f}", flush=True)
    print("memory rows (N in --memory-agents) time a single first update, warm-up included")
    for m in args.methods:
        print(f"  {m}: {METHODS[m].description}")


if __name__ == "__main__":
    main()

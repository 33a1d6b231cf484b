"""Throughput and time-to-return of every method, one table measured in one run.

Throughput (Rendezvous): for each method and N, on the same VecEnv (``--copies`` env copies
of N agents) and rollout settings as ``benchmarks.training_throughput`` (whose cells this
runs, each in a fresh subprocess):

- ``env agent-steps/s``: the VecEnv alone with random actions (``benchmarks.env_throughput``);
- ``train agent-steps/s``: rollout collection plus updates, after one warm-up update; for N in
  ``--memory-agents`` a single first update only, warm-up included;
- ``x sb3-mlp``: the training rate over SB3's PPO MlpPolicy at the same N;
- ``peak GB``: peak resident memory of the cell's process.

Race: each method trains once on Rendezvous (``--race-agents`` agents, its section of
``zoo_configs/rendezvous.yml``, one grid cell of ``benchmarks.learning``, each in a fresh
process) for ``--race-steps`` agent-steps; the target is the MLP's final 10-episode moving
mean of team return, and each method's row gives the first env step and training second at
which its own 10-episode moving mean reaches it.

Neighbours: at ``--neighbour-agents`` every method except GCS also runs on envs with
``max_neighbours=--neighbours`` (each agent observes its k nearest agents only: an O(k^2) graph
per agent); above ``--dense-max-agents`` the graph methods run with nearest neighbours only.

Run: ``python -m benchmarks.throughput [--agents 4 8 16 32 64] [--neighbours 8] [--chunk-for egnn@32=1024] [--out]``
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import learning
from benchmarks.env_throughput import _rate, vecenv_step
from benchmarks.training_throughput import METHODS, _subprocess_cell

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_METHODS = ("sb3-mlp", "mlp", "hepn", "egnn", "gnn", "esp", "gcs")


# ------------------------------------------------------------------ throughput
def parse_chunk_for(specs: list[str]) -> dict[tuple[str, int | None], int]:
    """Per-method gradient chunk overrides.

    :param specs: ``METHOD=ROWS`` (every N) or ``METHOD@N=ROWS`` (that N only)
    :return: ``(method, N or None) -> rows``
    """
    overrides: dict[tuple[str, int | None], int] = {}
    for spec in specs:
        key, sep, rows = spec.partition("=")
        method, _, n = key.partition("@")
        if not sep or method not in METHODS or not rows.isdigit() or (n and not n.isdigit()):
            raise ValueError(f"--chunk-for {spec!r}: expected METHOD=ROWS or METHOD@N=ROWS, METHOD in {list(METHODS)}")
        overrides[(method, int(n) if n else None)] = int(rows)
    return overrides


def chunk_for(method: str, n_agents: int, default: int, overrides: dict[tuple[str, int | None], int]) -> int:
    """The gradient chunk of one cell: ``METHOD@N`` beats ``METHOD`` beats ``--chunk``.

    :param method: a key of ``METHODS``
    :param n_agents: team size N
    :param default: the ``--chunk`` value
    :param overrides: the output of :func:`parse_chunk_for`
    :return: chunk size in rows
    """
    return overrides.get((method, n_agents), overrides.get((method, None), default))


def is_dense_graph(method: str) -> bool:
    """A graph policy (HEPN, EGNN, GNN): its networks run on every pair of nodes of each agent's
    graph, O(N^2) per agent (GCS's generator is O(N^2) per team, O(N) per agent)."""
    from sb3_hepn import HEPNPPO
    from sb3_hepn.policies import GraphPolicy

    policy = METHODS[method].policy
    return policy is not None and issubclass(HEPNPPO.policy_aliases[policy], GraphPolicy)


def throughput_rows(
    methods: list[str],
    agents: list[int],
    memory_agents: list[int],
    copies: int,
    updates: int,
    chunk: int,
    overrides: dict[tuple[str, int | None], int],
    env_seconds: float,
    neighbours: int | None = None,
    neighbour_agents: list[int] | None = None,
    dense_max_agents: int | None = None,
) -> list[dict[str, Any]]:
    """Measure env and training throughput for every method, N and neighbour setting.

    :param methods: keys of ``METHODS``
    :param agents: team sizes timed over ``updates`` updates after a warm-up update
    :param memory_agents: team sizes timed over a single first update (warm-up included)
    :param copies: env copies per VecEnv
    :param updates: timed updates per cell (N in ``agents``)
    :param chunk: default gradient chunk (rows), ignored by ``sb3-mlp``
    :param overrides: per-method chunks, from :func:`parse_chunk_for`
    :param env_seconds: time per env-only measurement
    :param neighbours: ``max_neighbours`` of the extra rows (``None``: no extra rows)
    :param neighbour_agents: the team sizes that also get a row with ``max_neighbours=neighbours``
    :param dense_max_agents: above this N the graph methods are not run with dense graphs (their
        O(N^3) work per team step takes hours there); those cells are reported as skipped
    :return: one dict per (N, neighbours, method), in table order
    """
    sizes = list(dict.fromkeys(agents + memory_agents))
    settings = [(n, None) for n in sizes]
    if neighbours is not None:
        settings += [(n, neighbours) for n in neighbour_agents or []]
    settings.sort(key=lambda s: (s[0], s[1] is not None))
    # env-only first, while no training process competes for the cores
    env_rates = {s: _rate(vecenv_step("rendezvous", s[0], copies, s[1]), copies * s[0], env_seconds) for s in settings}
    rows = []
    for n, k in settings:
        first_only = n in memory_agents
        cells = {}
        for m in methods:
            c = chunk_for(m, n, chunk, overrides)
            if k is None and dense_max_agents is not None and n > dense_max_agents and is_dense_graph(m):
                cells[m] = {"agent_steps_per_s": math.nan, "peak_gb": math.nan, "failed": True, "skipped": True}
            elif k is not None and m == "gcs":  # GCS needs every other agent's slot (it refuses max_neighbours)
                continue
            else:
                cell_args = argparse.Namespace(
                    copies=copies, updates=0 if first_only else updates, chunk=c, neighbours=k
                )
                try:
                    cells[m] = _subprocess_cell(m, n, cell_args)
                except subprocess.CalledProcessError as error:  # e.g. out of memory: keep the other cells
                    print(f"{m} N={n} k={k} failed (exit {error.returncode}):\n{error.stderr[-2000:]}", file=sys.stderr)
                    cells[m] = {"agent_steps_per_s": math.nan, "peak_gb": math.nan, "failed": True}
            cells[m]["chunk"] = None if METHODS[m].policy is None else c
            rate = cells[m]["agent_steps_per_s"]
            print(f"{m:<10} N={n:<3} k={k} {rate:>10,.0f} agent-steps/s", file=sys.stderr, flush=True)
        reference = cells.get("sb3-mlp", {}).get("agent_steps_per_s", math.nan)
        for m, c in cells.items():
            rows.append(
                {
                    "method": m,
                    "N": n,
                    "neighbours": k,
                    "timing": "first update" if first_only else f"{updates} after warm-up",
                    "chunk": c["chunk"],
                    "env_agent_steps_per_s": env_rates[(n, k)],
                    "agent_steps_per_s": c["agent_steps_per_s"],
                    "x_sb3_mlp": c["agent_steps_per_s"] / reference,
                    "peak_gb": c["peak_gb"],
                    "failed": c.get("failed", False),
                    "skipped": c.get("skipped", False),
                }
            )
    return rows


# ------------------------------------------------------------------------ race
def moving_mean(episodes: list, window: int = 10) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ``window``-episode moving mean of team return, once per env step that ends episodes.

    :param episodes: ``(env_steps, team_return)`` or ``(env_steps, team_return, seconds)``, in the
        order they finished
    :param window: episodes per mean
    :return: env steps, the moving mean once every episode of that step is in, and the seconds
        (NaN where the curve has no timestamps)
    """
    steps = np.array([e[0] for e in episodes], dtype=float)
    returns = np.array([e[1] for e in episodes], dtype=float)
    seconds = np.array([e[2] if len(e) > 2 else np.nan for e in episodes], dtype=float)
    smooth = np.array([returns[max(0, i - window + 1) : i + 1].mean() for i in range(len(returns))])
    last = np.r_[steps[1:] != steps[:-1], True][: len(steps)]  # copies end episodes at the same step
    return steps[last], smooth[last], seconds[last]


def race(
    methods: list[str], n_agents: int, visual_range: float, steps: int, seed: int, threads: int, smoke: bool = False
) -> tuple[float, list[dict[str, Any]]]:
    """Train each method once and time it to the MLP's final return.

    :param methods: methods of ``benchmarks.learning`` (``mlp`` is added if missing)
    :param n_agents: team size
    :param visual_range: Rendezvous visual range
    :param steps: budget per method, in agent-steps
    :param seed: the one seed of every run
    :param threads: torch threads of each run
    :param smoke: tiny networks and rollouts (``benchmarks.learning.shrink``)
    :return: the target (MLP's final moving mean) and one dict per method
    """
    methods = ["mlp"] + [m for m in methods if m != "mlp"]
    cells = [
        dict(
            task="rendezvous",
            method=m,
            seed=seed,
            steps=steps,
            n_agents=n_agents,
            visual_range=visual_range,
            half_plane=False,
            transfer_agents=0,
            eval_episodes=1,
            smoke=smoke,
            threads=threads,
        )
        for m in methods
    ]
    results = {}
    # one fresh process per run (no torch state or warm caches carried over), one at a time (no core sharing)
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=1, mp_context=context, max_tasks_per_child=1) as pool:
        for cell in cells:
            result = results[cell["method"]] = pool.submit(learning.run_cell, cell).result()
            print(f"race {cell['method']}: {result['train_seconds']:.1f} s", file=sys.stderr, flush=True)
    if not results["mlp"]["episodes"]:
        raise ValueError(f"race: the MLP finished no episode in {steps} agent-steps; raise --race-steps")
    target = float(moving_mean(results["mlp"]["episodes"])[1][-1])
    rows = []
    for m, r in results.items():
        at, smooth, seconds = moving_mean(r["episodes"])
        scaled = bool(np.isnan(seconds).any())
        if scaled:  # no timestamps in the curve: training time scaled by the fraction of env steps
            horizon = max(at[-1] if len(at) else 0.0, steps // n_agents)
            seconds = r["train_seconds"] * at / horizon
        hit = np.flatnonzero(smooth >= target)
        rows.append(
            {
                "method": m,
                "final": float(smooth[-1]) if len(smooth) else math.nan,
                "episodes": len(r["episodes"]),
                "train_seconds": r["train_seconds"],
                "scaled": scaled,
                "steps_to_target": float(at[hit[0]]) if len(hit) else None,
                "seconds_to_target": float(seconds[hit[0]]) if len(hit) else None,
            }
        )
    return target, rows


# --------------------------------------------------------------------- report
def _num(x: float, fmt: str, skipped: bool = False) -> str:
    return ("not run" if skipped else "failed") if not math.isfinite(x) else format(x, fmt)


def format_report(
    rows: list[dict[str, Any]],
    race_rows: list[dict[str, Any]] | None,
    target: float | None,
    settings: str,
    race_settings: str,
) -> str:
    """The markdown report: the throughput table, then the race table.

    :param rows: output of :func:`throughput_rows`
    :param race_rows: output of :func:`race`, or None when the race is off
    :param target: the MLP's final moving mean (race target)
    :param settings: paragraph under the title
    :param race_settings: paragraph under the race heading
    :return: markdown text
    """
    lines = [
        f"# Throughput\n\n{settings}\n",
        "| method | N | neighbours | timing | chunk | env agent-steps/s | train agent-steps/s | x sb3-mlp | peak GB |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        chunk = "-" if r["chunk"] is None else str(r["chunk"])
        ratio = "-" if r["failed"] or not math.isfinite(r["x_sb3_mlp"]) else f"{r['x_sb3_mlp']:.3f}"
        k = "all" if r.get("neighbours") is None else str(r["neighbours"])
        skipped = r.get("skipped", False)
        lines.append(
            f"| {r['method']} | {r['N']} | {k} | {r['timing']} | {chunk} | "
            f"{r['env_agent_steps_per_s']:,.0f} | {_num(r['agent_steps_per_s'], ',.0f', skipped)} | {ratio} | "
            f"{_num(r['peak_gb'], '.2f', skipped)} |"
        )
    lines.append("\nMethods:\n")
    lines += [f"- `{m}`: {METHODS[m].description}" for m in dict.fromkeys(r["method"] for r in rows)]
    if race_rows is not None:
        lines.append(
            f"\n## Race: wall-clock to the MLP's final return\n\n{race_settings} "
            f"Target: the MLP's final 10-episode moving mean of team return, {target:.1f}.\n"
        )
        lines.append(
            "| method | env steps to MLP's final | seconds to MLP's final | final moving mean | episodes | train s |"
        )
        lines.append("|---|---|---|---|---|---|")
        for r in race_rows:
            steps, seconds = (
                ("not reached", "-")
                if r["steps_to_target"] is None
                else (f"{r['steps_to_target']:,.0f}", f"{r['seconds_to_target']:.1f}")
            )
            lines.append(
                f"| {r['method']} | {steps} | {seconds} | {r['final']:.1f} | {r['episodes']} | "
                f"{r['train_seconds']:.1f} |"
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS), choices=list(METHODS))
    parser.add_argument("--agents", type=int, nargs="+", default=[4, 8, 16, 32, 64], help="team sizes N")
    parser.add_argument(
        "--neighbours",
        type=int,
        default=8,
        help="max_neighbours of the extra rows at --neighbour-agents (0: no extra rows)",
    )
    parser.add_argument(
        "--neighbour-agents",
        type=int,
        nargs="*",
        default=[16, 32, 64],
        help="team sizes that also get a row with max_neighbours=--neighbours",
    )
    parser.add_argument(
        "--dense-max-agents",
        type=int,
        default=32,
        help="graph methods skip dense graphs above this N (O(N^3) work per team step)",
    )
    parser.add_argument(
        "--memory-agents", type=int, nargs="*", default=[32], help="N timed over a single first update only (large N)"
    )
    parser.add_argument("--copies", type=int, default=4, help="env copies per VecEnv")
    parser.add_argument("--updates", type=int, default=1, help="timed updates per cell, after a warm-up update")
    parser.add_argument("--chunk", type=int, default=2048, help="gradient_chunk_size (rows) of the HEPN-PPO methods")
    parser.add_argument(
        "--chunk-for",
        action="append",
        default=[],
        metavar="METHOD[@N]=ROWS",
        help="chunk override for one method (at every N, or at N only), repeatable",
    )
    parser.add_argument("--env-seconds", type=float, default=1.0, help="time per env-only measurement")
    parser.add_argument(
        "--race-steps", type=int, default=30_000, help="race budget per method, in agent-steps (0: no race)"
    )
    parser.add_argument("--race-agents", type=int, default=4)
    parser.add_argument("--race-visual-range", type=float, default=1.0)
    parser.add_argument("--race-seed", type=int, default=0)
    parser.add_argument("--race-threads", type=int, default=2, help="torch threads of each race run")
    parser.add_argument("--smoke", action="store_true", help="tiny networks and rollouts in the race (a quick check)")
    parser.add_argument(
        "--out",
        nargs="?",
        const=str(ROOT / "results" / "throughput.md"),
        default=None,
        help="write the markdown here (default with no value: results/throughput.md)",
    )
    args = parser.parse_args(argv)
    try:
        overrides = parse_chunk_for(args.chunk_for)
    except ValueError as error:
        parser.error(str(error))

    start = time.perf_counter()
    rows = throughput_rows(
        args.methods,
        args.agents,
        args.memory_agents,
        args.copies,
        args.updates,
        args.chunk,
        overrides,
        args.env_seconds,
        args.neighbours or None,
        args.neighbour_agents,
        args.dense_max_agents,
    )
    race_methods = [m for m in args.methods if m in learning.METHODS]  # sb3-mlp, hepn-wide: no zoo config
    target, race_rows = (
        race(
            race_methods,
            args.race_agents,
            args.race_visual_range,
            args.race_steps,
            args.race_seed,
            args.race_threads,
            args.smoke,
        )
        if args.race_steps > 0
        else (None, None)
    )
    command = " ".join(argv if argv is not None else sys.argv[1:])
    clock = (
        ", estimated as the run's training time times the fraction of its env steps done by then (the curve "
        "has no per-episode timestamps)"
        if race_rows and any(r["scaled"] for r in race_rows)
        else ""
    )
    settings = (
        f"Rendezvous, {args.copies} copies, n_steps 200 per row, 1 full-batch minibatch, 5 epochs; training "
        f"cells time {args.updates} update(s) after a warm-up update, except N in --memory-agents "
        f"{args.memory_agents} (a single first update, warm-up included); each cell in its own process "
        f"(torch 2 threads). Gradient chunk: {args.chunk} rows unless the chunk column says otherwise. "
        f"Neighbours: `all` is the dense graph, k the env's max_neighbours=k; graph methods with dense graphs "
        f"are not run above N = {args.dense_max_agents}, and GCS takes no max_neighbours. Env: "
        f"the VecEnv alone with random actions, {args.env_seconds:g} s per N. Measured in one run of "
        f"{time.perf_counter() - start:,.0f} s. Command: `python -m benchmarks.throughput {command}`"
    )
    race_settings = (
        f"Rendezvous, N = {args.race_agents} agents, visual range {args.race_visual_range}, budget "
        f"{args.race_steps:,} agent-steps ({args.race_steps // args.race_agents:,} env steps) per method, "
        f"seed {args.race_seed}, one run per method (its `zoo_configs/rendezvous.yml` section"
        f"{', shrunk: --smoke' if args.smoke else ''}), each in a fresh process with torch "
        f"{args.race_threads} thread(s). Seconds: training time (model build included) at the first env "
        f"step where the method's 10-episode moving mean reaches the target"
        f"{clock}."
    )
    text = format_report(rows, race_rows, target, settings, race_settings)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()

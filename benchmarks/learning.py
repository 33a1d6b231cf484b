"""Learning benchmark: tasks x methods x seeds in the same harness, on one machine or on Ray.

Each grid cell trains one method on one task with one seed (the method's section of
``zoo_configs/<task>.yml`` under the ``reward_only`` preset, so that every method learns from the
team reward alone, with the budget, team size and visual range given here; a spec's
``hyperparams`` may add settings to every method of a task, as ``benchmarks/grid_guided.yml`` adds
the scripted teacher, and its ``method_hyperparams`` settings to one method, as
``benchmarks/grid_recipe.yml`` bounds the action mean of the policies that have one), then evaluates it
deterministically:

- ``in_dist``: on the start distribution it was trained on;
- ``mirrored``: with ``--half-plane``, training starts every team in the half-plane at angle 0
  and this evaluates the mirrored half (angle pi), which training never saw;
- ``transfer``: graph methods only, the trained weights on a team of ``--transfer-agents``.

A finished cell is stored as ``<out>/cells/<task>__<method>__seed<k>.json`` and never rerun;
a cell whose worker dies is retried (``--retries``). ``--backend ray`` submits each cell as a
Ray task (to the cluster at ``RAY_ADDRESS`` if set, else a local Ray instance).

Outputs: ``learning.csv`` (every episode of every run), ``learning.md`` (per task and method:
final team return mean and std over seeds, env steps to reach the MLP's final mean return,
and the generalisation columns) and ``learning_<task>.png`` (mean curves, shaded spread).

Run: ``python -m benchmarks.learning --grid benchmarks/grid.yml --out results/grid`` (``make bench``):
the grid of the spec file (per task: budget, visual range; team sizes, methods and seeds per
method), reported over every finished cell of the spec; ``--only-tasks``, ``--only-methods``
and ``--only-n-agents`` run a part of it. Without ``--grid`` the grid is given by the options
(``--tasks``, ``--methods``, ``--seeds``, ``--steps``, ...).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import time
import warnings
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

import numpy as np

from envs import REGISTRY, TASKS
from sb3_hepn.run.algos import ALGOS
from sb3_hepn.run.config import merge_section

ROOT = Path(__file__).resolve().parents[1]
METHODS = tuple(ALGOS)
#: every cell learns from the team reward alone: a shipped config's expert guidance is turned off
GRID_PRESET = "reward_only"


def grid_cells(spec: dict[str, Any], smoke: bool = False) -> list[dict[str, Any]]:
    """The cells of a grid spec (``benchmarks/grid.yml``: ``defaults`` and one entry per task).

    :param spec: the spec, as ``yaml.safe_load`` reads it; a task's entry may override any default,
        its ``steps`` is one budget or one per team size (``{4: 500000, 8: 1000000}``), its
        ``methods`` one list or one per team size with ``other`` for the rest
        (``{16: [egnn, hepn], other: [egnn, hepn, hepn-knn]}``), and its
        ``hyperparams`` are config keys over the ``reward_only`` preset for every method (validated
        like ``--hyperparams``; a cell records them, so changing them reruns the cells), and its
        ``method_hyperparams`` (``{egnn: {policy_kwargs: {mean_radius: 1.0}}}``) more such keys for one
        of its methods, merged over ``hyperparams`` key by key
    :param smoke: tiny networks and rollouts in every cell
    :return: one cell per (task, N, method, seed), in that order
    :raises ValueError: an unknown task, method or key, or a missing budget (for some N)
    """
    known = {
        "n_agents",
        "methods",
        "seeds",
        "half_plane",
        "transfer_factor",
        "eval_episodes",
        "steps",
        "visual_range",
        "hyperparams",
        "method_hyperparams",
    }
    defaults = spec.get("defaults", {})
    cells = []
    for task, entry in spec.get("tasks", {}).items():
        settings = {**defaults, **(entry or {})}
        unknown = sorted(set(settings) - known)
        missing = [key for key in ("steps", "methods", "n_agents", "seeds") if key not in settings]
        if task not in REGISTRY or unknown or missing:
            raise ValueError(f"grid spec, task {task!r}: unknown task, unknown keys {unknown} or missing {missing}")
        methods = settings["methods"]
        methods_at = {int(n): _methods_at(methods, int(n), task) for n in settings["n_agents"]}
        every_method = {m for listed in methods_at.values() for m in listed}
        bad = sorted(every_method - set(METHODS))
        if bad:
            raise ValueError(f"grid spec, task {task!r}: unknown methods {bad}; expected some of {list(METHODS)}")
        hyperparams = settings.get("hyperparams") or {}
        if not isinstance(hyperparams, dict):
            raise ValueError(f"grid spec, task {task!r}: 'hyperparams' must be a mapping of config keys")
        per_method = settings.get("method_hyperparams") or {}
        if not isinstance(per_method, dict) or not all(isinstance(v, dict) for v in per_method.values()):
            raise ValueError(f"grid spec, task {task!r}: 'method_hyperparams' must map methods to config keys")
        strays = sorted(set(per_method) - every_method, key=str)
        if strays:
            raise ValueError(f"grid spec, task {task!r}: 'method_hyperparams' names methods it does not run: {strays}")
        seeds, budget = settings["seeds"], settings["steps"]
        missing = sorted(set(settings["n_agents"]) - set(budget)) if isinstance(budget, dict) else []
        if missing:
            raise ValueError(f"grid spec, task {task!r}: 'steps' per team size has no budget for N = {missing}")
        for n in settings["n_agents"]:
            steps = budget[n] if isinstance(budget, dict) else budget
            for method in methods_at[int(n)]:
                changes = merge_section(hyperparams, per_method.get(method, {}))
                for seed in seeds.get(method, seeds.get("other", [])) if isinstance(seeds, dict) else seeds:
                    cells.append(
                        dict(
                            task=task,
                            method=method,
                            seed=int(seed),
                            steps=int(steps),
                            n_agents=int(n),
                            visual_range=None
                            if settings.get("visual_range", 1.0) is None
                            else float(settings.get("visual_range", 1.0)),
                            half_plane=bool(settings.get("half_plane", False)),
                            transfer_agents=int(settings.get("transfer_factor", 2)) * int(n),
                            eval_episodes=int(settings.get("eval_episodes", 10)),
                            smoke=smoke,
                            **({"hyperparams": changes} if changes else {}),
                        )
                    )
    return cells


def _methods_at(methods: Any, n_agents: int, task: str) -> list[str]:
    """A task entry's methods at one team size: ``methods`` is a list, or a mapping from team sizes
    (and ``other``) to lists."""
    if isinstance(methods, dict):
        unknown = sorted((str(k) for k in methods if k != "other" and not isinstance(k, int)), key=str)
        if unknown:
            raise ValueError(f"grid spec, task {task!r}: 'methods' has keys {unknown}; expected team sizes, 'other'")
        methods = methods.get(n_agents, methods.get("other"))
        if methods is None:
            raise ValueError(f"grid spec, task {task!r}: 'methods' per team size has no list for N = {n_agents}")
    if not isinstance(methods, list) or not all(isinstance(m, str) for m in methods):
        raise ValueError(f"grid spec, task {task!r}: 'methods' must be a list of method names (at N = {n_agents})")
    return methods


def finished_cells(cells: list[dict[str, Any]], out: Path) -> list[dict[str, Any]]:
    """The cells of ``cells`` with a stored result of the same settings in ``out/cells``."""
    return [c for c in cells if _finished(out / "cells", c)]


def cell_config(cell: dict[str, Any]):
    """The run config a cell trains from: its method's section of the task's shipped config under
    the grid's preset, with the spec's ``hyperparams`` (before the cell's budget and env settings)."""
    from sb3_hepn.run.config import default_config, load_config

    return load_config(default_config(cell["task"]), cell["task"], cell["method"], cell.get("hyperparams"), GRID_PRESET)


def cell_run_config(cell: dict[str, Any]):
    """:func:`cell_config` with the cell's budget, team size, visual range and spawn (and shrunk for
    a smoke cell): the config :func:`run_cell` builds its model from."""
    config = cell_config(cell)
    config.n_timesteps = cell["steps"]
    config.env_kwargs.update(n_agents=cell["n_agents"], visual_range=cell["visual_range"])
    if cell["half_plane"]:
        config.env_kwargs.update(spawn="half_plane", spawn_angle=0.0)
    if cell.get("smoke"):
        shrink(config)
    return config


def cell_name(cell: dict[str, Any]) -> str:
    """The file name of a cell's result: task, team size, method and seed."""
    return f"{cell['task']}__N{cell['n_agents']}__{cell['method']}__seed{cell['seed']}"


def code_version() -> str:
    """The commit the cell ran on (``+dirty`` when the working tree had changes), or ``unknown``."""
    import subprocess

    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return commit + ("+dirty" if dirty else "")


def shrink(config) -> None:
    """The smoke setting: tiny networks and rollouts, so that a cell takes seconds (CI)."""
    config.n_envs = 2
    if ALGOS[config.algo].off_policy:
        config.algo_kwargs.update(learning_starts=64, buffer_size=2048, batch_size=4)
    else:
        config.algo_kwargs.update(n_steps=32, n_epochs=1)
    config.env_kwargs["max_cycles"] = 32
    if ALGOS[config.algo].is_graph:
        config.policy_kwargs.update(hidden_dim=8, message_dim=4)
    else:
        config.policy_kwargs["net_arch"] = [16]


def run_cell(cell: dict[str, Any], version: str | None = None, prepare: Callable | None = None) -> dict[str, Any]:
    """Train and evaluate one grid cell (runs in a worker process or a Ray task).

    :param cell: the cell's settings
    :param version: the code version the run's processes loaded (:func:`code_version` when the
        grid started); None: read it now, before this process imports the trainer
    :param prepare: called with the built model before training (an intervention of a probe,
        e.g. ``benchmarks.gate_probe``); None: the cell as the grid runs it
    """
    version = version or code_version()
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_hepn.common.evaluation import evaluate
    from sb3_hepn.run.models import build_model, with_policy_of

    torch.set_num_threads(cell.get("threads", 1))
    task, method, seed = cell["task"], cell["method"], cell["seed"]
    config = cell_run_config(cell)

    episodes: list[tuple[int, float, float]] = []  # (env steps, team return, wall-clock seconds)

    class Episodes(BaseCallback):
        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    episodes.append(
                        (self.num_timesteps // cell["n_agents"], info["episode"]["r"], time.perf_counter() - start)
                    )
            return True

    start = time.perf_counter()
    model = build_model(config, seed)
    if prepare is not None:
        prepare(model)
    model.learn(config.n_timesteps, callback=Episodes())
    train_seconds = time.perf_counter() - start
    n_eval = cell["eval_episodes"]
    result = {
        **cell,
        "episodes": episodes,
        "train_seconds": train_seconds,
        "code_version": version,
        "config": config.to_yaml_dict(),
        "in_dist": evaluate(model, task, config.env_kwargs, episodes=n_eval, seed=10_000 + seed),
    }
    if callable(getattr(model.policy, "partition_diagnostics", None)):  # what HEPN's partition learned
        rows = model.rollout_buffer.observations.reshape(-1, model.observation_space.shape[0])
        rows = torch.as_tensor(rows[:: max(1, len(rows) // 1024)][:1024])  # the last rollout, spread evenly
        result["partition"] = model.policy.partition_diagnostics(rows)
    if cell["half_plane"]:
        mirrored = dict(config.env_kwargs, spawn_angle=math.pi)
        result["mirrored"] = evaluate(model, task, mirrored, episodes=n_eval, seed=20_000 + seed)
    if ALGOS[method].is_graph and cell["transfer_agents"]:
        bigger = dict(config.env_kwargs, n_agents=cell["transfer_agents"])
        other = cell_config(cell)
        other.env_kwargs = bigger
        if cell.get("smoke"):
            shrink(other)
            other.env_kwargs = bigger
        transferred = with_policy_of(model, other, seed)  # graph weights do not depend on N
        result["transfer"] = evaluate(transferred, task, bigger, episodes=n_eval, seed=30_000 + seed)
    return result


def _write_atomic(path: Path, payload: dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(payload))
    tmp.replace(path)


def run_grid(cells: list[dict[str, Any]], out: Path, backend: str, workers: int, retries: int) -> None:
    cell_dir = out / "cells"
    cell_dir.mkdir(parents=True, exist_ok=True)
    todo = [c for c in cells if not _finished(cell_dir, c)]
    print(f"{len(cells) - len(todo)} cells done, {len(todo)} to run on {backend}", flush=True)
    if not todo:
        return
    version = code_version()  # read once, when the workers load the code: later commits did not run
    if backend == "ray":
        _run_ray(todo, cell_dir, retries, version)
    else:
        _run_local(todo, cell_dir, workers, retries, version)


def _finished(cell_dir: Path, cell: dict[str, Any]) -> bool:
    """A stored result of this cell with the same settings (budget, N, ...); other settings rerun."""
    path = cell_dir / f"{cell_name(cell)}.json"
    if not path.exists():
        return False
    stored = json.loads(path.read_text())
    return all(stored.get(key) == value for key, value in cell.items())


def _store(cell_dir: Path, result: dict[str, Any]) -> None:
    name = cell_name(result)
    _write_atomic(cell_dir / f"{name}.json", result)
    print(
        f"done {name}: in-dist return {result['in_dist']['team_return_mean']:.1f} ({result['train_seconds']:.0f} s)",
        flush=True,
    )


def _run_local(todo: list[dict], cell_dir: Path, workers: int, retries: int, version: str) -> None:
    attempts = {cell_name(c): 0 for c in todo}
    pending = list(todo)
    while pending:
        lost = []
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futures = {pool.submit(run_cell, c, version): c for c in pending}
            for future in as_completed(futures):
                cell = futures[future]
                try:
                    _store(cell_dir, future.result())
                except BrokenProcessPool:
                    lost.append(cell)  # the worker died (killed, out of memory): retry the cell
        for cell in lost:
            name = cell_name(cell)
            attempts[name] += 1
            if attempts[name] > retries:
                raise RuntimeError(f"cell {name} failed {attempts[name]} times")
        pending = lost


def _run_ray(todo: list[dict], cell_dir: Path, retries: int, version: str) -> None:
    import ray

    if not ray.is_initialized():
        address = os.environ.get("RAY_ADDRESS")
        ray.init(address=address) if address else ray.init(num_cpus=os.cpu_count(), include_dashboard=False)
    remote = ray.remote(num_cpus=1, max_retries=retries)(run_cell)
    futures = {remote.remote(c, version): c for c in todo}
    waiting = list(futures)
    while waiting:
        ready, waiting = ray.wait(waiting, num_returns=1)
        _store(cell_dir, ray.get(ready[0]))


# ---------------------------------------------------------------------- reports
def _curve(episodes: list, grid: np.ndarray, window: int = 10) -> np.ndarray:
    steps = np.array([e[0] for e in episodes], dtype=float)
    returns = np.array([e[1] for e in episodes], dtype=float)
    if len(returns) == 0:
        return np.full(len(grid), np.nan)
    smooth = np.array([returns[max(0, i - window + 1) : i + 1].mean() for i in range(len(returns))])
    return np.interp(grid, steps, smooth, left=np.nan)


def seconds_at(result: dict[str, Any], step: float, horizon: float) -> float:
    """Wall-clock training seconds of a run when it reached ``step`` env steps: the time
    stamp of its first episode ending at or after ``step`` (cells stored without time
    stamps: the training time scaled by ``step / horizon``)."""
    stamped = [e for e in result["episodes"] if len(e) > 2 and e[0] >= step]
    if stamped:
        return float(stamped[0][2])
    return result["train_seconds"] * step / horizon


def _score(result: dict[str, Any], team_return: Any) -> Any:
    """Team returns normalised by the cell's yardstick (reference and random on its in-dist episodes)."""
    ref, rnd = result["in_dist"]["reference_return_mean"], result["in_dist"]["random_return_mean"]
    return (np.asarray(team_return, dtype=float) - rnd) / (ref - rnd)


def _kept(curve: np.ndarray) -> np.ndarray:
    """At each grid point, the lowest value the curve takes from there to the end (NaN where the
    curve is NaN, before a run's first episode): the level it reaches there and keeps."""
    kept = np.fmin.accumulate(curve[::-1])[::-1]
    return np.where(np.isnan(curve), np.nan, kept)


def _first_reach(grid: np.ndarray, curve: np.ndarray, level: float) -> float | None:
    """The first grid point from which ``curve`` stays at or above ``level``, or None."""
    hit = np.flatnonzero(_kept(curve) >= level)
    return float(grid[hit[0]]) if len(hit) else None


def _mean_std(values: list[float]) -> str:
    return f"{np.mean(values):.2f} ± {np.std(values):.2f}" if values else "n/a"


def report(cells: list[dict[str, Any]], out: Path, settings: str, target: float = 0.9) -> str:
    """Tables and figures of the grid, per task and team size, from the stored cells.

    Scores are normalised, ``(R - R_random) / (R_reference - R_random)`` (:mod:`envs.scoring`):
    the deterministic policy after training (in-dist, mirrored start, transfer to another team
    size, each against the yardstick of its own episodes), and the training curves (the stochastic
    policy's episodes, 10-episode moving mean, against the in-dist yardstick).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = [json.loads((out / "cells" / f"{cell_name(c)}.json").read_text()) for c in cells]
    with (out / "learning.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(
            ["task", "n_agents", "method", "seed", "env_steps", "team_return", "normalised_score", "wall_seconds"]
        )
        for r in results:
            for steps, ret, *seconds in r["episodes"]:
                writer.writerow(
                    [
                        r["task"],
                        r["n_agents"],
                        r["method"],
                        r["seed"],
                        steps,
                        f"{ret:.6g}",
                        f"{float(_score(r, ret)):.4f}",
                        f"{seconds[0]:.2f}" if seconds else "",
                    ]
                )
    lines = [f"# Learning benchmark\n\n{settings}\n"]
    for task, n in dict.fromkeys((r["task"], r["n_agents"]) for r in results):
        rows = [r for r in results if (r["task"], r["n_agents"]) == (task, n)]
        horizon = max(e[0] for r in rows for e in r["episodes"])
        grid = np.linspace(0, horizon, 100)
        by_method = {m: [r for r in rows if r["method"] == m] for m in METHODS if any(r["method"] == m for r in rows)}
        with warnings.catch_warnings():  # grid points before a run's first episode are NaN
            warnings.simplefilter("ignore", RuntimeWarning)
            curves = {
                m: np.nanmean([_score(r, _curve(r["episodes"], grid)) for r in rs], 0) for m, rs in by_method.items()
            }
            common = min(float(np.nanmax(_kept(c))) for c in curves.values())
        fig, ax = plt.subplots(figsize=(7, 4.5))
        table = []
        for method, rs in by_method.items():
            ax.plot(grid, curves[method], label=method)
            cols = [
                method,
                _mean_std([r["in_dist"]["normalised_score"] for r in rs]),
                f"{np.mean([r['in_dist']['team_return_mean'] for r in rs]):.1f}",
            ]
            for level in (target, common):
                step = _first_reach(grid, curves[method], level)
                cols += (
                    ["not reached", "-"]
                    if step is None
                    else [f"{step:,.0f}", f"{np.mean([seconds_at(r, step, horizon) for r in rs]):.0f}"]
                )
            for key in ("mirrored", "transfer"):
                cols.append(_mean_std([r[key]["normalised_score"] for r in rs if key in r]))
            cols.append(f"{np.mean([r['train_seconds'] for r in rs]):.0f}")
            table.append(cols)
        ax.axhline(1.0, color="grey", lw=0.8, ls="--")
        ax.set_title(f"{task}, N = {n}: normalised score during training (seed mean)")
        ax.set_xlabel("env steps (all copies)")
        ax.set_ylabel("normalised score (0 random, 1 reference)")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / f"learning_{task}_N{n}.png", dpi=100)
        plt.close(fig)
        seeds = ", ".join(f"{m} {sorted(r['seed'] for r in rs)}" for m, rs in by_method.items())
        lines.append(
            f"\n## {task}, N = {n}\n\nSeeds: {seeds}. Scores: deterministic policy after training, mean ± "
            f"std over seeds. Steps and seconds: first point from which the seed-mean training curve stays "
            f"at or above {target}, or above the best level every method reaches and keeps ({common:.2f}).\n"
        )
        lines.append(
            f"| method | final score | final team return | env steps to {target} | seconds to {target} | "
            f"env steps to {common:.2f} | seconds to {common:.2f} | mirrored start | transfer | train s |"
        )
        lines.append("|---|---|---|---|---|---|---|---|---|---|")
        lines += ["| " + " | ".join(row) + " |" for row in table]
    text = "\n".join(lines) + "\n"
    (out / "learning.md").write_text(text)
    return text


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(REGISTRY))
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=50_000, help="budget per run, in agent-steps")
    parser.add_argument("--n-agents", type=int, nargs="+", default=[4], help="team sizes (a grid per size)")
    parser.add_argument("--visual-range", type=float, default=1.0)
    parser.add_argument("--half-plane", action="store_true", help="train in one half-plane, test the mirrored one")
    parser.add_argument(
        "--transfer-factor",
        type=int,
        default=2,
        help="graph methods are also evaluated at this many times the team size (0: no transfer)",
    )
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--backend", choices=("local", "ray"), default="local")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--retries", type=int, default=2)
    parser.add_argument("--smoke", action="store_true", help="tiny networks and rollouts (a quick end-to-end check)")
    parser.add_argument("--out", default=str(ROOT / "results"))
    parser.add_argument("--grid", default=None, help="a grid spec (benchmarks/grid.yml); replaces the options above")
    parser.add_argument("--only-tasks", nargs="+", default=None, help="with --grid: run only these tasks' cells")
    parser.add_argument("--only-methods", nargs="+", default=None, help="with --grid: run only these methods' cells")
    parser.add_argument("--only-n-agents", nargs="+", type=int, default=None, help="with --grid: only these N")
    parser.add_argument("--report-only", action="store_true", help="with --grid: run nothing, rebuild the report")
    args = parser.parse_args(argv)
    out = Path(args.out)
    command = f"python -m benchmarks.learning {' '.join(argv) if argv is not None else ' '.join(os.sys.argv[1:])}"
    if args.grid:
        import yaml

        cells = grid_cells(yaml.safe_load(Path(args.grid).read_text()), args.smoke)
        todo = [
            c
            for c in cells
            if not args.report_only
            and (args.only_tasks is None or c["task"] in args.only_tasks)
            and (args.only_methods is None or c["method"] in args.only_methods)
            and (args.only_n_agents is None or c["n_agents"] in args.only_n_agents)
        ]
        run_grid(todo, out, args.backend, args.workers, args.retries)
        cells = finished_cells(cells, out)  # the report covers every finished cell of the spec
        settings = (
            f"The grid of `{args.grid}` (each task's budget and visual range, seeds per method, "
            f"half-plane start and mirrored test, transfer to 2 N); the cells finished so far: "
            f"{len(cells)}. Command: `{command}`"
        )
    else:
        cells = [
            dict(
                task=t,
                method=m,
                seed=s,
                steps=args.steps,
                n_agents=n,
                visual_range=args.visual_range,
                half_plane=args.half_plane,
                transfer_agents=args.transfer_factor * n,
                eval_episodes=args.eval_episodes,
                smoke=args.smoke,
            )
            for t in args.tasks
            for n in args.n_agents
            for m in args.methods
            for s in args.seeds
        ]
        run_grid(cells, out, args.backend, args.workers, args.retries)
        settings = (
            f"N = {args.n_agents} agents, visual range {args.visual_range}, budget {args.steps:,} agent-steps "
            f"per run, seeds {args.seeds}, "
            f"{'half-plane start (angle 0), mirrored test at angle pi' if args.half_plane else 'disc start'}, "
            f"transfer to {args.transfer_factor} N. Command: `{command}`"
        )
    print(report(cells, out, settings) if cells else "no finished cell yet")


if __name__ == "__main__":
    main()

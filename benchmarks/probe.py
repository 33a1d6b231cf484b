"""Learning probes for choosing defaults: train a config variant, evaluate it every few agent-steps.

Each probe trains one method on one task from its shipped config with ``--hyperparams`` /
``--env-kwargs`` overrides and evaluates the deterministic policy every ``--every`` agent-steps
(normalised score, team return and the task's metrics) within one training run, whose schedules
are those of a plain run of ``--steps``. Every evaluation is appended at once to
``--out`` (JSON lines: one finished piece per line), so an interrupted probe loses nothing; a
probe whose final line is there is skipped when the same command runs again.

Run: ``python -m benchmarks.probe --task pursuit --steps 400000 --every 100000 --seeds 0 1
--hyperparams n_steps:50 --name n_steps50``
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def probe(
    task: str, algo: str, seed: int, steps: int, every: int, overrides: dict, name: str, out: Path, episodes: int
):
    """Train one variant for ``steps`` agent-steps, appending an evaluation row to ``out`` every
    ``every`` agent-steps and at the end; returns the trained model."""
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_hepn.common.evaluation import evaluate
    from sb3_hepn.run.config import default_config, load_config
    from sb3_hepn.run.models import build_model

    torch.set_num_threads(1)
    config = load_config(default_config(task), task, algo, overrides)
    model = build_model(config, seed=seed)
    clock = {"start": time.perf_counter(), "evaluating": 0.0}

    def record() -> None:
        began = time.perf_counter()
        seconds = began - clock["start"] - clock["evaluating"]  # evaluation time is not training time
        summary = evaluate(model, task, config.env_kwargs, episodes=episodes, seed=50_000 + 100 * seed)
        row = {
            "name": name,
            "task": task,
            "algo": algo,
            "seed": seed,
            "agent_steps": model.num_timesteps,
            "train_seconds": round(seconds, 1),
            "final": model.num_timesteps >= steps,
            "overrides": overrides,
            "log_std": round(model.policy.log_std.mean().item(), 3),
            **{k: v for k, v in summary.items() if isinstance(v, (int, float))},
        }
        with out.open("a") as f:
            f.write(json.dumps(row) + "\n")
        print(json.dumps(row), flush=True)
        clock["evaluating"] += time.perf_counter() - began

    class Checkpoints(BaseCallback):
        """Evaluate every ``every`` agent-steps inside one ``learn`` call, so that the schedules
        (``lin_<x>`` decays over the whole budget) are those of a plain run of ``steps``."""

        def __init__(self) -> None:
            super().__init__()
            self.next = every

        def _on_step(self) -> bool:
            if self.num_timesteps >= self.next and self.num_timesteps < steps:
                self.next += every
                record()
            return True

    model.learn(steps, callback=Checkpoints())
    record()
    return model


def cli_overrides(hyperparams: list[str], env_kwargs: list[str]) -> dict[str, Any]:
    """The config overrides of ``--hyperparams`` and ``--env-kwargs`` (``KEY:VALUE`` pairs)."""
    from sb3_hepn.run.config import parse_overrides

    overrides = parse_overrides(hyperparams, "--hyperparams")
    env = parse_overrides(env_kwargs, "--env-kwargs")
    if env:
        overrides["env_kwargs"] = env
    return overrides


def finished_rows(out: Path) -> list[dict[str, Any]]:
    """The rows of ``out`` (JSON lines) that end a run (``final``); none if it does not exist yet.
    Creates ``out``'s folder."""
    out.parent.mkdir(parents=True, exist_ok=True)
    if not out.exists():
        return []
    return [row for row in map(json.loads, out.read_text().splitlines()) if row.get("final")]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", required=True, help="the task")
    parser.add_argument("--algo", default="hepn", help="the method")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="training seeds")
    parser.add_argument("--steps", type=int, required=True, help="budget in agent-steps")
    parser.add_argument("--every", type=int, required=True, help="agent-steps between evaluations")
    parser.add_argument("--episodes", type=int, default=20, help="evaluation episodes")
    parser.add_argument("--hyperparams", nargs="*", default=[], metavar="KEY:VALUE", help="config overrides")
    parser.add_argument("--env-kwargs", nargs="*", default=[], metavar="KEY:VALUE", help="env overrides")
    parser.add_argument("--name", required=True, help="the variant's name in the output")
    parser.add_argument("--out", default=str(ROOT / "results" / "probes" / "probes.jsonl"), help="JSON lines output")
    args = parser.parse_args(argv)
    overrides = cli_overrides(args.hyperparams, args.env_kwargs)
    out = Path(args.out)
    done = {(r["name"], r["task"], r["algo"], r["seed"], r["agent_steps"]) for r in finished_rows(out)}
    for seed in args.seeds:
        if any(key[:4] == (args.name, args.task, args.algo, seed) and key[4] >= args.steps for key in done):
            print(f"skip {args.name} {args.task} seed {seed}: done")
            continue
        probe(args.task, args.algo, seed, args.steps, args.every, overrides, args.name, out, args.episodes)


if __name__ == "__main__":
    main()

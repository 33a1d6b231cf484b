"""Command line: ``python -m sb3_hepn train | eval | export`` (also the ``sb3-hepn`` script)."""

from __future__ import annotations

import argparse
import os
import re
import sys
from pathlib import Path

from envs import TASKS


class UsageError(Exception):
    """A bad command line or config: one line on stderr, exit status 2."""


#: seeds must fit numpy's and torch's seeding (episode k of an evaluation uses seed + k)
MAX_SEED = 2**31 - 1
MAX_EPISODES = 100_000


def _check_count(value: int | None, option: str, high: int, low: int = 1) -> None:
    if value is not None and not low <= value <= high:
        raise UsageError(f"{option} must be an integer in [{low}, {high:,}], got {value}")


def _check_output_file(path: str | None, option: str) -> None:
    """Fail before any work on an output file that could not be written."""
    if path is None:
        return
    target = Path(path)
    if target.is_dir():
        raise UsageError(f"{option} {path}: is a directory")
    parent = next((p for p in target.absolute().parents if p.exists()), None)
    if parent is None or not parent.is_dir() or not os.access(parent, os.W_OK):
        raise UsageError(f"{option} {path}: cannot write there ({parent} is not a writable directory)")


def _check_output_dir(path: str, option: str) -> None:
    target = Path(path)
    existing = next((p for p in (target.absolute(), *target.absolute().parents) if p.exists()), None)
    if existing is None or not existing.is_dir() or not os.access(existing, os.W_OK):
        raise UsageError(
            f"{option} {path}: cannot create run directories there ({existing} is not a writable directory)"
        )


def _parser() -> argparse.ArgumentParser:
    from sb3_hepn.run.algos import ALGOS
    from sb3_hepn.run.config import PRESETS

    parser = argparse.ArgumentParser(prog="sb3_hepn", description="Train, evaluate and export HEPN swarm policies.")
    sub = parser.add_subparsers(dest="command", required=True)

    train = sub.add_parser("train", help="train a policy on a task")
    train.add_argument(
        "--task",
        "--env",
        dest="task",
        required=True,
        help=f"the task: one of {', '.join(TASKS)}, or its env id ({TASKS[0]}_v0, ...)",
    )
    train.add_argument("--algo", default="hepn", help=f"the method: one of {', '.join(ALGOS)} (default: hepn)")
    train.add_argument("--config", help="RL-Zoo-style yaml (default: the shipped zoo_configs/<task>.yml)")
    train.add_argument(
        "-n",
        "--n-timesteps",
        "--steps",
        dest="steps",
        type=int,
        help="the budget in agent-steps (overrides n_timesteps)",
    )
    train.add_argument("--seed", type=int, default=0, help="random seed (default: 0); the run is <algo>_seed<k>")
    train.add_argument(
        "-f", "--log-folder", "--runs", dest="runs", default="runs", help="root of the run directories (default: runs)"
    )
    train.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        help="named settings over the config's: table1 is the supplement's Table 1 (MAPPO) for the "
        "trainer (n_steps 200, 5 epochs, one minibatch, lin_5e-4, ...)",
    )
    train.add_argument(
        "--hyperparams",
        nargs="+",
        default=[],
        metavar="KEY:VALUE",
        help="section keys that override the config's, values in yaml (n_epochs:10 "
        "learning_rate:lin_3e-4 policy_kwargs:{hidden_dim: 128}); validated like the file",
    )
    train.add_argument(
        "--env-kwargs",
        nargs="+",
        default=[],
        metavar="KEY:VALUE",
        help="env constructor arguments that override the config's (n_agents:8 visual_range:1.5)",
    )
    train.add_argument("--tensorboard-log", help="TensorBoard folder (default: tb/ in the run directory)")
    train.add_argument("--resume", action="store_true", help="continue from the newest checkpoint")
    train.add_argument(
        "--checkpoint-every", type=int, help="agent-steps between checkpoints (default: 10%% of the run)"
    )
    train.add_argument("--no-progress", action="store_true", help="no progress bar")

    ev = sub.add_parser("eval", help="evaluate a saved model")
    ev.add_argument("--model", required=True, help="a model.zip (its run's config.yml is read from the same folder)")
    ev.add_argument("--episodes", type=int, default=20, help="team episodes to run (default: 20)")
    ev.add_argument("--stochastic", action="store_true", help="sample actions instead of the mean")
    ev.add_argument("--gif", help="write the first episode as a GIF")
    ev.add_argument(
        "--safe", action="store_true", help="never unpickle the zip: rebuild from config.yml, load tensors only"
    )
    ev.add_argument("--out", help="JSON output (default: eval.json beside the model)")
    ev.add_argument(
        "--seed", type=int, default=10_000, help="episode k starts from reset(seed=SEED + k) (default: 10000)"
    )
    ev.add_argument(
        "--env-kwargs",
        nargs="+",
        default=[],
        metavar="KEY:VALUE",
        help="env arguments over the run's (n_agents:8, spawn_angle:3.14159): a graph policy's weights "
        "act on any team size; the default output is then eval_<key><value>...json",
    )

    ex = sub.add_parser("export", help="export the actor to ONNX")
    ex.add_argument("--model", required=True, help="a model.zip of a run (rebuilt from its config.yml, tensors only)")
    ex.add_argument("--onnx", required=True, help="output .onnx path")
    return parser


def cmd_train(args) -> None:
    from sb3_hepn.run.config import default_config, load_config, parse_overrides
    from sb3_hepn.run.training import train

    task = args.task[:-3] if args.task.endswith("_v0") else args.task
    _check_count(args.seed, "--seed", MAX_SEED, low=0)
    _check_count(args.checkpoint_every, "--checkpoint-every", 10**12)
    _check_output_dir(args.runs, "--log-folder")
    overrides = parse_overrides(args.hyperparams, "--hyperparams")
    env_overrides = parse_overrides(args.env_kwargs, "--env-kwargs")
    if env_overrides:
        overrides["env_kwargs"] = {**(overrides.get("env_kwargs") or {}), **env_overrides}
    path = Path(args.config) if args.config else default_config(task)
    config = load_config(path, task, args.algo, overrides, preset=args.preset)
    if args.steps is not None:
        _check_count(args.steps, "--n-timesteps", 10**12)
        config.n_timesteps = args.steps
    try:
        run_dir = train(
            config,
            seed=args.seed,
            runs_root=args.runs,
            resume=args.resume,
            checkpoint_every=args.checkpoint_every,
            progress_bar=not args.no_progress,
            tensorboard_log=args.tensorboard_log,
        )
    except (FileExistsError, FileNotFoundError) as exc:
        raise UsageError(str(exc)) from None
    print(f"saved {run_dir / 'model.zip'}")


def cmd_eval(args) -> None:
    import torch

    from sb3_hepn.common.evaluation import evaluate, write_json
    from sb3_hepn.run.config import parse_overrides
    from sb3_hepn.run.models import load_model, with_env_kwargs

    torch.set_num_threads(1)  # batches of N rows: extra threads only add synchronisation
    model_path = Path(args.model)
    if not model_path.is_file():
        raise UsageError(f"{model_path}: model not found")
    _check_count(args.episodes, "--episodes", MAX_EPISODES)
    _check_count(args.seed, "--seed", MAX_SEED - args.episodes, low=0)
    _check_output_file(args.gif, "--gif")
    _check_output_file(args.out, "--out")
    changes = parse_overrides(args.env_kwargs, "--env-kwargs")
    model, run = load_model(model_path, safe=args.safe)
    env_kwargs = run.get("env_kwargs")
    if changes:  # the same weights on another team size or start region (zero-shot transfer)
        model, env_kwargs = with_env_kwargs(model, run, changes, model_path.parent)
    summary = evaluate(
        model,
        run["task"],
        env_kwargs,
        episodes=args.episodes,
        deterministic=not args.stochastic,
        seed=args.seed,
        gif=args.gif,
    )
    summary.update(model=str(model_path), algo=run["algo"], safe=args.safe, env_kwargs=env_kwargs)
    default_name = "eval" + "".join(f"_{key}{value}" for key, value in sorted(changes.items())) + ".json"
    out = Path(args.out) if args.out else model_path.parent / re.sub(r"[^A-Za-z0-9_.-]", "-", default_name)
    write_json(summary, out)
    for key, value in summary.items():
        print(f"{key:>32}: {value}")
    print(f"wrote {out}")


def cmd_export(args) -> None:
    from sb3_hepn.deploy.onnx_export import check_onnx, export_actor_onnx, export_gcs_onnx, optional_import
    from sb3_hepn.policies.gcs import GCSPolicy
    from sb3_hepn.run.models import load_model

    model_path = Path(args.model)
    if not model_path.is_file():
        raise UsageError(f"{model_path}: model not found")
    _check_output_file(args.onnx, "--onnx")
    try:  # before any work: export writes with onnx and checks with onnxruntime
        for module in ("onnx", "onnxruntime"):
            optional_import(module, "export")
    except ModuleNotFoundError as exc:
        raise UsageError(str(exc)) from None
    model, run = load_model(model_path, safe=True)
    team_size = model.policy.team_size if isinstance(model.policy, GCSPolicy) else None
    if team_size:  # GCS decides for whole teams: the team decision in one graph
        path = export_gcs_onnx(model, args.onnx)
    else:
        path = export_actor_onnx(model, args.onnx)
    # real observation rows of the run's task, in whole teams
    error = check_onnx(path, model.policy, n=16 * (team_size or 4), task=run["task"], env_kwargs=run["env_kwargs"])
    print(f"wrote {path} (onnxruntime matches torch on real rows: max abs error {error:.2e})")


def main(argv: list[str] | None = None) -> int:
    from sb3_hepn.run.config import ConfigError

    args = _parser().parse_args(argv)
    try:
        {"train": cmd_train, "eval": cmd_eval, "export": cmd_export}[args.command](args)
    except (ConfigError, UsageError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return 0

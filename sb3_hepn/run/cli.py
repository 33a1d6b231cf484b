"""Command line: ``python -m sb3_hepn train | eval | export`` (also the ``sb3-hepn`` script)."""

from __future__ import annotations

import argparse
import os
import re
import sys
from pathlib import Path

from envs import REGISTRY, TASKS, env_id, task_of
from sb3_hepn.run.config import MAX_SEED, ConfigError, shorten


class UsageError(Exception):
    """A bad command line or config: one line on stderr, exit status 2."""


MAX_EPISODES = 100_000
#: the most frames ``eval --gif`` records (a 400 x 400 frame holds 160 kB until the GIF is written)
MAX_GIF_FRAMES = 1_000


def _check_count(value: int | None, option: str, high: int, low: int = 1) -> None:
    if value is not None and not low <= value <= high:
        raise UsageError(f"{option} must be an integer in [{low}, {high:,}], got {value}")


def _check_output_dir(path: str | Path, option: str) -> None:
    """Fail before any work on a folder that could not be created or written: a part of its path
    that is a file, a name over 255 bytes, or a nearest existing folder that cannot be written."""
    from sb3_hepn.run.run_files import MAX_NAME_BYTES

    target = Path(path).absolute()
    too_long = [part for part in target.parts if len(part.encode()) > MAX_NAME_BYTES]
    if too_long:
        raise UsageError(f"{option} {path}: a name of {len(too_long[0].encode())} bytes, more than {MAX_NAME_BYTES}")
    existing = next(p for p in (target, *target.parents) if p.exists())
    if not existing.is_dir():
        raise UsageError(f"{option} {path}: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise UsageError(f"{option} {path}: cannot create folders there ({existing} cannot be written)")


def _os_error(exc: OSError, advice: str = "") -> UsageError:
    """A failed read or write (a full disk, a read-only folder) as one line."""
    where = f"{exc.filename}: " if exc.filename else ""
    return UsageError(f"{where}{exc.strerror or type(exc).__name__}{advice}")


def _run_inputs(model_path: Path) -> tuple[Path, ...]:
    """The files a command that reads ``model_path`` reads: the zip and its run's ``config.yml``."""
    run_dir = model_path.parent
    if run_dir.name == "checkpoints" and not (run_dir / "config.yml").is_file():
        run_dir = run_dir.parent
    return model_path, run_dir / "config.yml"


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
        help=f"the task: one of {', '.join(REGISTRY)}, or its env id ({env_id(TASKS[0])}, ...)",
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
        "trainer (n_steps 200, 5 epochs, one minibatch, lin_5e-4, ...); reward_only the team reward "
        "with the trainer's own settings (the learning grid's); teacher Resource Collection's scripted "
        "teacher. For the off-policy (SAC) methods table1 and teacher are refused and reward_only "
        "changes nothing",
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
        "--gif-clusters",
        action="store_true",
        help="with --gif: colour each agent by its cluster in the HEPN policy's team assignment",
    )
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

    task = task_of(args.task) or args.task  # an unknown name: load_config's error names it
    _check_count(args.seed, "--seed", MAX_SEED, low=0)
    _check_count(args.checkpoint_every, "--checkpoint-every", 10**12)
    _check_output_dir(args.runs, "--log-folder")
    if args.tensorboard_log is not None:
        _check_output_dir(args.tensorboard_log, "--tensorboard-log")
    overrides = parse_overrides(args.hyperparams, "--hyperparams")
    env_overrides = parse_overrides(args.env_kwargs, "--env-kwargs")
    if env_overrides:
        overrides["env_kwargs"] = {**(overrides.get("env_kwargs") or {}), **env_overrides}
    path = Path(args.config) if args.config else default_config(task)
    config = load_config(path, task, args.algo, overrides, preset=args.preset)
    if args.steps is not None:
        _check_count(args.steps, "--n-timesteps", 10**12)
        config.n_timesteps = args.steps
    _check_output_dir(Path(args.runs) / task / f"{args.algo}_seed{args.seed}", "the run directory")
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
    except OSError as exc:  # a full disk, a folder that cannot be written: the checkpoints so far are kept
        raise _os_error(exc, "; the run keeps its newest checkpoint: fix this, then pass --resume") from None
    _say(f"saved {run_dir / 'model.zip'}")


def _default_eval_name(changes: dict) -> str:
    """``eval.json``, or ``eval_<key><value>...json`` for ``--env-kwargs`` (shortened with a digest
    to fit one file name)."""
    import hashlib

    from sb3_hepn.run.run_files import MAX_NAME_BYTES

    name = re.sub(r"[^A-Za-z0-9_.-]", "-", "eval" + "".join(f"_{k}{v}" for k, v in sorted(changes.items())))
    if len(name) + len(".json") > MAX_NAME_BYTES:
        name = f"{name[:200]}_{hashlib.sha256(name.encode()).hexdigest()[:16]}"
    return name + ".json"


def cmd_eval(args) -> None:
    import torch

    from envs import make_parallel_env
    from sb3_hepn.common.evaluation import evaluate, write_json
    from sb3_hepn.run.config import parse_overrides
    from sb3_hepn.run.models import load_model, with_env_kwargs
    from sb3_hepn.run.run_files import check_output

    torch.set_num_threads(1)  # batches of N rows: extra threads only add synchronisation
    model_path = Path(args.model)
    if not model_path.is_file():
        raise UsageError(f"{model_path}: model not found")
    _check_count(args.episodes, "--episodes", MAX_EPISODES)
    _check_count(args.seed, "--seed", MAX_SEED - args.episodes, low=0)
    changes = parse_overrides(args.env_kwargs, "--env-kwargs")
    # every output is checked before the work, the default one too
    inputs = _run_inputs(model_path)
    out = Path(args.out) if args.out else model_path.parent / _default_eval_name(changes)
    check_output(out, "--out", "json", inputs)
    if args.gif is not None:
        check_output(args.gif, "--gif", "gif", inputs)
        if _same_output(args.gif, out):
            raise UsageError(f"--gif {args.gif}: the same file as --out")
    if args.gif_clusters and args.gif is None:
        raise UsageError("--gif-clusters colours the agents of --gif: give --gif too")
    model, run = load_model(model_path, safe=args.safe)
    if args.gif_clusters and not (hasattr(model.policy, "team_clusters") and model.policy.team_critic):
        raise UsageError(f"--gif-clusters: {type(model.policy).__name__} has no team clusters (HEPN's team critic has)")
    env_kwargs = run.get("env_kwargs")
    if changes:  # the same weights on another team size or start region (zero-shot transfer)
        model, env_kwargs = with_env_kwargs(model, run, changes, model_path.parent)
    env = make_parallel_env(run["task"], **(env_kwargs or {}))
    if args.gif is not None and env.max_cycles > MAX_GIF_FRAMES:
        raise UsageError(
            f"--gif records at most {MAX_GIF_FRAMES:,} frames, and an episode has up to "
            f"{env.max_cycles:,} steps: pass --env-kwargs max_cycles:{MAX_GIF_FRAMES} or drop --gif"
        )
    _say(f"evaluating {args.episodes} episodes of up to {env.max_cycles} steps, {env.n_agents} agents")
    summary = evaluate(
        model,
        run["task"],
        env_kwargs,
        episodes=args.episodes,
        deterministic=not args.stochastic,
        seed=args.seed,
        gif=args.gif,
        gif_clusters=args.gif_clusters,
    )
    summary.update(model=str(model_path), algo=run["algo"], safe=args.safe, env_kwargs=env_kwargs)
    write_json(summary, out)
    for key, value in summary.items():
        _say(f"{key:>32}: {value}")
    _say(f"wrote {out}")


def _same_output(a: str | Path, b: str | Path) -> bool:
    return Path(a).absolute().resolve() == Path(b).absolute().resolve()


def cmd_export(args) -> None:
    from sb3_hepn.deploy.onnx_export import check_onnx, export_actor_onnx, export_gcs_onnx, optional_import
    from sb3_hepn.policies.gcs import GCSPolicy
    from sb3_hepn.run.models import load_model
    from sb3_hepn.run.run_files import check_output

    model_path = Path(args.model)
    if not model_path.is_file():
        raise UsageError(f"{model_path}: model not found")
    check_output(args.onnx, "--onnx", "onnx", _run_inputs(model_path))
    try:  # before any work: export writes with onnx and checks with onnxruntime
        for module in ("onnx", "onnxruntime"):
            optional_import(module, "export")
    except ModuleNotFoundError as exc:
        raise UsageError(str(exc)) from None
    model, run = load_model(model_path, safe=True)
    team_size = model.policy.team_size if isinstance(model.policy, GCSPolicy) else None
    identity = dict(task=run["task"], env_kwargs=run["env_kwargs"], method=run["algo"])
    errors: list[float] = []

    def check(tmp: Path) -> None:  # real rows of the run's task, in whole teams, before the rename
        rows = 16 * (team_size or 4)
        errors.append(check_onnx(tmp, model.policy, n=rows, task=run["task"], env_kwargs=run["env_kwargs"]))

    if team_size:  # GCS decides for whole teams: the team decision in one graph
        path = export_gcs_onnx(model, args.onnx, check=check, **identity)
    else:
        path = export_actor_onnx(model, args.onnx, check=check, **identity)
    _say(f"wrote {path} (onnxruntime matches torch on real rows: max abs error {errors[0]:.2e})")


COMMANDS = {"train": cmd_train, "eval": cmd_eval, "export": cmd_export}


def main(argv: list[str] | None = None) -> int:
    """Run a command: 0 on success; a bad command line, config or file is one line on stderr and
    exit status 2; Ctrl-C (at any moment, start-up included) is 130; a closed output pipe
    (``| head``) is not an error: the command finishes its work quietly."""
    try:
        return _run(argv)
    except KeyboardInterrupt:
        return 130


def _run(argv: list[str] | None) -> int:
    try:
        args = _parser().parse_args(argv)
        COMMANDS[args.command](args)
    except (ConfigError, UsageError) as exc:
        print(f"error: {shorten(str(exc))}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        _quiet_stdout()
        return 141
    except OSError as exc:  # a read or write that failed outside the commands' own checks
        print(f"error: {shorten(str(_os_error(exc)))}", file=sys.stderr)
        return 2
    return 0


def _say(text: str) -> None:
    """Print a line of a command's report; if stdout is a closed pipe (``| head``), go on quietly:
    the command's files are its output, and they are still written."""
    try:
        print(text, flush=True)
    except BrokenPipeError:
        _quiet_stdout()


def _quiet_stdout() -> None:
    """Point stdout at /dev/null, so that the interpreter's final flush into a closed pipe says nothing."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())

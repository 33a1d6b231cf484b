"""Imitation probe: can a method's policy represent a decentralised scripted policy?

Reinforcement learning from the team reward leaves Resource Collection at about half the
reference's score, while a scripted policy that uses only what each agent sees
(:class:`envs.scripted.ReactiveAssignAndGo`) scores as well as the true-state reference. This
probe separates what the policy can represent from what PPO finds: it fits the actor's mean to
that scripted policy's commands (the task's teacher, :data:`envs.scripted.TEACHERS`) by DAgger
(Ross et al., 2011) and scores the result.

Each iteration plays ``--episodes`` episodes, labels every row it visits with the scripted
policy's command at that state, fits the actor's mean to all labels so far (squared error, Adam,
shuffled minibatches; the critic and ``log_std`` are not touched) and evaluates the deterministic
policy (normalised score and the task's metrics, the same episodes as ``benchmarks.probe``). The
first iteration's episodes follow the scripted commands; later ones follow the policy's own
deterministic commands, each step the scripted one with probability ``--beta``. Every iteration is
appended at once to ``--out`` as one JSON line; a seed whose last row is there is skipped, and an
interrupted one starts again from its first iteration.

With ``--finetune-steps``, PPO then trains the imitated policy on the team reward for that many
agent-steps (the shipped config's settings, except: the critic alone learns for the first
``--finetune-warmup`` of them, the actor's learning rate then decays linearly from
``--finetune-lr``, ``log_std`` starts at ``--finetune-log-std`` and the entropy bonus is
``--finetune-ent-coef``), evaluated at every quarter: does PPO keep what imitation reached?

Run: ``python -m benchmarks.imitation --task resource_collection --algo hepn --iterations 8 --seeds 0 1 2``
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.probe import cli_overrides, finished_rows
from envs.scripted import TEACHERS

ROOT = Path(__file__).resolve().parents[1]


def play(
    env: Any, model: Any, expert: Any, beta: float, rng: np.random.Generator, seed: int
) -> tuple[np.ndarray, np.ndarray, float]:
    """One episode of ``env`` (a :class:`~sb3_hepn.CentralisedCriticWrapper`): each step the expert's
    commands with probability ``beta``, else the policy's deterministic ones.

    :return: the ``(T * N, obs)`` rows visited, the expert's ``(T * N, 2)`` command for each, the team return
    """
    base = env.unwrapped
    obs, _ = env.reset(seed=seed)
    expert.reset(base)
    rows, labels, total, done = [], [], 0.0, False
    while not done:
        agents = list(obs)
        row = np.stack([obs[a] for a in agents])
        command = expert.act(base)
        rows.append(row)
        labels.append(command)
        action = command if rng.random() < beta else model.predict(row, deterministic=True)[0]
        obs, rewards, terms, truncs, _ = env.step(dict(zip(agents, action)))
        total += float(np.mean(list(rewards.values())))
        done = all(terms.values()) or all(truncs.values())
    return np.concatenate(rows), np.concatenate(labels).astype(np.float32), total


def fit(
    policy: Any, optimizer: Any, rows: np.ndarray, labels: np.ndarray, epochs: int, batch_size: int, generator: Any
) -> float:
    """``epochs`` passes of squared-error regression of the actor's mean onto ``labels``.

    :return: the mean squared error (summed over action axes) of the last pass
    """
    import torch as th

    inputs = th.as_tensor(rows, dtype=th.float32)
    targets = th.as_tensor(labels, dtype=th.float32)
    loss_sum = 0.0
    for _ in range(epochs):
        loss_sum = 0.0
        for batch in th.randperm(len(inputs), generator=generator).split(batch_size):
            mean = policy.get_distribution(inputs[batch]).distribution.mean
            loss = ((mean - targets[batch]) ** 2).sum(-1).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            loss_sum += loss.item() * len(batch)
    return loss_sum / len(inputs)


@dataclass
class FineTune:
    """PPO after imitation (see the module docstring); ``steps`` 0: none."""

    steps: int = 0
    lr: float = 1e-4
    warmup: float = 0.25
    log_std: float = -1.0
    ent_coef: float = 0.0


def imitate(
    task: str,
    algo: str,
    seed: int,
    overrides: dict[str, Any],
    iterations: int,
    episodes: int,
    epochs: int,
    beta: float,
    lr: float,
    batch_size: int,
    eval_episodes: int,
    out: Path,
    name: str,
    finetune: FineTune | None = None,
):
    """DAgger for ``iterations`` iterations on the shipped config with ``overrides`` (as
    ``benchmarks.probe`` takes them), then ``finetune``, appending one evaluation row per iteration
    (and per quarter of the fine-tuning) to ``out``; returns the model."""
    import torch as th

    from envs import make_parallel_env
    from sb3_hepn.common.evaluation import evaluate
    from sb3_hepn.common.wrappers import CentralisedCriticWrapper
    from sb3_hepn.run.config import default_config, load_config
    from sb3_hepn.run.models import build_model

    if task not in TEACHERS:
        raise ValueError(f"--task: no decentralised scripted policy to imitate on {task!r}; one of {list(TEACHERS)}")
    if algo == "gcs":
        raise ValueError("--algo gcs: its actor acts after its parents in a sampled DAG, not from one row")
    th.set_num_threads(1)
    config = load_config(default_config(task), task, algo, overrides)
    model = build_model(config, seed=seed)
    policy = model.policy
    actor = [p for p in policy.actor_parameters() if p is not policy.log_std]
    optimizer = th.optim.Adam(actor, lr=lr)
    generator = th.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    env = CentralisedCriticWrapper(make_parallel_env(task, **config.env_kwargs))
    expert = TEACHERS[task]()
    finetune = finetune or FineTune()
    rows, labels = [], []
    start, evaluating = time.perf_counter(), 0.0

    def record(fields: dict[str, Any]) -> None:
        nonlocal evaluating
        seconds = time.perf_counter() - start - evaluating  # evaluation time is not training time
        began = time.perf_counter()
        summary = evaluate(model, task, config.env_kwargs, episodes=eval_episodes, seed=50_000 + 100 * seed)
        evaluating += time.perf_counter() - began
        row = {
            "name": name,
            "task": task,
            "algo": algo,
            "seed": seed,
            **fields,
            "overrides": overrides,
            "train_seconds": round(seconds, 1),
            "epochs": epochs,
            "beta": beta,
            **{k: v for k, v in summary.items() if isinstance(v, (int, float))},
        }
        with out.open("a") as f:
            f.write(json.dumps(row) + "\n")
        print(json.dumps(row), flush=True)

    for iteration in range(iterations):
        mix = 1.0 if iteration == 0 else beta
        for k in range(episodes):  # training episodes: seeds apart from the evaluation's
            visited, commands, _ = play(env, model, expert, mix, rng, 1_000_000 * (seed + 1) + 1000 * iteration + k)
            rows.append(visited)
            labels.append(commands)
        loss = fit(policy, optimizer, np.concatenate(rows), np.concatenate(labels), epochs, batch_size, generator)
        record(
            {
                "iteration": iteration,
                "final": iteration == iterations - 1 and not finetune.steps,
                "agent_steps": int(sum(len(r) for r in rows)),
                "fit_mse": round(loss, 5),
            }
        )
    if finetune.steps:
        imitated = int(sum(len(r) for r in rows))

        def record_ppo() -> None:
            settings = {f"finetune_{key}": value for key, value in asdict(finetune).items()}
            record(
                {
                    "iteration": "ppo",
                    "final": model.num_timesteps >= finetune.steps,
                    "agent_steps": imitated,
                    "ppo_agent_steps": model.num_timesteps,
                    **settings,
                }
            )

        finetune_ppo(model, finetune, record_ppo)
    return model


def finetune_ppo(model: Any, finetune: FineTune, record: Any) -> None:
    """PPO on the team reward from the imitated weights, calling ``record()`` at every quarter."""
    from stable_baselines3.common.callbacks import BaseCallback

    model.policy.log_std.data.fill_(finetune.log_std)
    model.ent_coef = finetune.ent_coef
    # Deviation from a plain run: the critic learns alone first (the imitated actor has no critic yet)
    model.lr_schedule = lambda progress: 0.0 if progress > 1 - finetune.warmup else finetune.lr * progress
    quarter = max(1, finetune.steps // 4)

    class Quarters(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.next = quarter

        def _on_step(self) -> bool:
            if self.num_timesteps >= self.next and self.num_timesteps < finetune.steps:
                self.next += quarter
                record()
            return True

    model.learn(finetune.steps, callback=Quarters())
    record()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="resource_collection", choices=sorted(TEACHERS), help="the task")
    parser.add_argument("--algo", default="hepn", help="the method whose policy imitates")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="seeds")
    parser.add_argument("--iterations", type=int, default=8, help="DAgger iterations")
    parser.add_argument("--episodes", type=int, default=10, help="episodes played per iteration")
    parser.add_argument("--epochs", type=int, default=10, help="passes over all labels per iteration")
    parser.add_argument(
        "--beta",
        type=float,
        default=0.3,
        help="after the first iteration: the chance of following the scripted command at a step",
    )
    parser.add_argument("--lr", type=float, default=1e-3, help="Adam's learning rate")
    parser.add_argument("--batch-size", type=int, default=2048, help="rows per minibatch")
    parser.add_argument("--eval-episodes", type=int, default=20, help="evaluation episodes per iteration")
    parser.add_argument("--finetune-steps", type=int, default=0, help="PPO agent-steps after imitation (0: none)")
    parser.add_argument("--finetune-lr", type=float, default=1e-4, help="the actor's peak learning rate in PPO")
    parser.add_argument(
        "--finetune-warmup",
        type=float,
        default=0.25,
        help="share of the PPO steps with the actor frozen (the critic learns)",
    )
    parser.add_argument("--finetune-log-std", type=float, default=-1.0, help="log_std at the start of PPO")
    parser.add_argument("--finetune-ent-coef", type=float, default=0.0, help="entropy bonus in PPO")
    parser.add_argument("--hyperparams", nargs="*", default=[], metavar="KEY:VALUE", help="config overrides")
    parser.add_argument("--env-kwargs", nargs="*", default=[], metavar="KEY:VALUE", help="env overrides")
    parser.add_argument("--name", default="dagger", help="the variant's name in the output")
    parser.add_argument("--out", default=str(ROOT / "results" / "probes" / "imitation.jsonl"), help="JSON lines")
    args = parser.parse_args(argv)
    for option in ("iterations", "episodes", "epochs", "batch_size", "eval_episodes"):
        if getattr(args, option) < 1:
            parser.error(f"--{option.replace('_', '-')} must be at least 1")
    if not 0.0 <= args.beta <= 1.0 or not args.lr > 0:
        parser.error("--beta must be in [0, 1] and --lr positive")
    if args.finetune_steps < 0 or not args.finetune_lr > 0 or not 0.0 <= args.finetune_warmup < 1.0:
        parser.error("--finetune-steps must be at least 0, --finetune-lr positive, --finetune-warmup in [0, 1)")
    if not -20.0 <= args.finetune_log_std <= 2.0 or not 0.0 <= args.finetune_ent_coef <= 1.0:
        parser.error("--finetune-log-std must be in [-20, 2] and --finetune-ent-coef in [0, 1]")
    finetune = FineTune(
        args.finetune_steps, args.finetune_lr, args.finetune_warmup, args.finetune_log_std, args.finetune_ent_coef
    )
    overrides = cli_overrides(args.hyperparams, args.env_kwargs)
    out = Path(args.out)
    done = {(r["name"], r["task"], r["algo"], r["seed"]) for r in finished_rows(out)}
    for seed in args.seeds:
        if (args.name, args.task, args.algo, seed) in done:
            print(f"skip {args.name} {args.task} {args.algo} seed {seed}: done")
            continue
        imitate(
            args.task,
            args.algo,
            seed,
            overrides,
            args.iterations,
            args.episodes,
            args.epochs,
            args.beta,
            args.lr,
            args.batch_size,
            args.eval_episodes,
            out,
            args.name,
            finetune,
        )


if __name__ == "__main__":
    main()

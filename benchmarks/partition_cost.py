"""The cost per update of each partition option of HEPN, side by side in one run.

One HEPN model per option (``HEPNPolicy(partition=...)``, the policy's defaults otherwise) on one
Pursuit VecEnv (``--copies`` env copies of ``--agents`` agents, the shipped rollout: ``n_steps``
50, one full-batch minibatch, 5 epochs, ``gradient_chunk_size`` 4096). Each model collects one
rollout (the same one: the options share their initial parameters and differ only in the loss),
then ``model.train()`` is timed ``--repeats`` times on it, the options interleaved so that drift
of the machine spreads over all of them. ``train()`` includes the update log's partition
diagnostics; ``gaussian-today`` is the original loss without them, today's update exactly.
Prints one JSON line per option: median and spread of the seconds per update, and the ratios of
its median and of its fastest update to ``gaussian-today``'s (on a busy machine the fastest are
the steadier); one torch thread by default.

Run: ``python -m benchmarks.partition_cost [--agents 8] [--repeats 7] [--threads 1]``
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

#: the timed variants: (name, partition, whether the update logs the diagnostics)
VARIANTS: tuple[tuple[str, str, bool], ...] = (
    ("gaussian-today", "gaussian", False),
    ("gaussian", "gaussian", True),
    ("knn_mincut", "knn_mincut", True),
    ("task", "task", True),
    ("none", "none", True),
)


def build(partition: str, diagnostics: bool, agents: int, copies: int, seed: int):
    """A HEPN model with ``partition`` that has collected one rollout (and trained once on it)."""
    from sb3_hepn import HEPNPPO, make_vec_env

    venv = make_vec_env("pursuit", copies, dict(n_agents=agents, visual_range=1.0), seed=seed)
    model = HEPNPPO(
        "HEPNPolicy",
        venv,
        n_steps=50,
        gradient_chunk_size=4096,
        seed=seed,
        policy_kwargs=dict(layout=venv.layout, partition=partition),
    )
    if not diagnostics:
        model.policy.partition_diagnostics = None  # the update log skips them, as it did before
    model.learn(model.n_steps * venv.num_envs)  # one rollout, and a warm-up update
    return model


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=8)
    parser.add_argument("--copies", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    models = {name: build(part, diag, args.agents, args.copies, args.seed) for name, part, diag in VARIANTS}
    times: dict[str, list[float]] = {name: [] for name in models}
    for _ in range(args.repeats):
        for name, model in models.items():
            start = time.perf_counter()
            model.train()
            times[name].append(time.perf_counter() - start)
    reference, fastest = statistics.median(times["gaussian-today"]), min(times["gaussian-today"])
    for name, seconds in times.items():
        model = models[name]
        rows = model.n_steps * model.env.num_envs
        median = statistics.median(seconds)
        print(
            json.dumps(
                dict(
                    option=name,
                    agents=args.agents,
                    rows=rows,
                    threads=args.threads,
                    median_s=round(median, 4),
                    min_s=round(min(seconds), 4),
                    max_s=round(max(seconds), 4),
                    vs_today=round(median / reference, 3),
                    min_vs_today=round(min(seconds) / fastest, 3),
                )
            )
        )


if __name__ == "__main__":
    main()

"""The cost per update of each partition option of HEPN, side by side in one run.

One HEPN model per option (``HEPNPolicy(partition=...)``, and the neighbour readout with and
without the residual hierarchy, with and without its cluster scalars; the policy's defaults
otherwise), and the flat EGNN, on one Pursuit VecEnv (``--copies`` env copies of ``--agents``
agents, the shipped rollout: ``n_steps`` 50, one full-batch minibatch, 5 epochs,
``gradient_chunk_size`` 4096). Each model collects one rollout (the HEPN options share their
initial parameters and differ in the loss or the readout), then ``model.train()`` is timed
``--repeats`` times on it, the options interleaved so that drift of the machine spreads over all of
them. ``train()`` includes the update log's partition diagnostics; ``gaussian-today`` is the
original loss without them, today's update exactly. Prints one JSON line per option: median and
spread of the seconds per update, and the ratios of its median and of its fastest update to
``gaussian-today``'s (on a busy machine the fastest are the steadier); one torch thread by default.

Run: ``python -m benchmarks.partition_cost [--agents 8] [--repeats 7] [--threads 1]``
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

#: the timed variants: (name, policy, its arguments, whether the update logs the diagnostics); the
#: flat EGNN last, for the cost of the hierarchy itself
VARIANTS: tuple[tuple[str, str, dict, bool], ...] = (
    ("gaussian-today", "HEPNPolicy", {"partition": "gaussian"}, False),
    ("gaussian", "HEPNPolicy", {"partition": "gaussian"}, True),
    ("knn_mincut", "HEPNPolicy", {"partition": "knn_mincut"}, True),
    ("task", "HEPNPolicy", {"partition": "task"}, True),
    ("none", "HEPNPolicy", {"partition": "none"}, True),
    ("knn_mincut-neighbours", "HEPNPolicy", {"partition": "knn_mincut", "readout": "neighbours"}, True),
    (
        "knn_mincut-residual",
        "HEPNPolicy",
        {"partition": "knn_mincut", "readout": "neighbours", "residual_hierarchy": True},
        True,
    ),
    (
        "knn_mincut-residual-vectors",
        "HEPNPolicy",
        {"partition": "knn_mincut", "readout": "neighbours", "residual_hierarchy": True, "cluster_scalars": False},
        True,
    ),
    ("egnn", "EGNNPolicy", {}, True),
)


def build(policy: str, policy_kwargs: dict, diagnostics: bool, agents: int, copies: int, seed: int):
    """A model of ``policy`` that has collected one rollout (and trained once on it)."""
    from sb3_hepn import HEPNPPO, make_vec_env

    venv = make_vec_env("pursuit", copies, dict(n_agents=agents, visual_range=1.0), seed=seed)
    model = HEPNPPO(
        policy,
        venv,
        n_steps=50,
        gradient_chunk_size=4096,
        seed=seed,
        policy_kwargs=dict(layout=venv.layout, **policy_kwargs),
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
    models = {
        name: build(policy, kwargs, diag, args.agents, args.copies, args.seed)
        for name, policy, kwargs, diag in VARIANTS
    }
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

"""The yardstick of the normalised score: scripted references and random commands at N = 4, 8, 16.

Run: ``python -m benchmarks.references [--episodes 20] [--out results/references.md]``. Each cell
plays the same seeded episodes (``reset(seed=10_000 + k)``) at the task's default settings.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from envs import TASKS, make_parallel_env
from envs.scoring import run_episode
from envs.scripted import SCRIPTED, UniformRandom

ROOT = Path(__file__).resolve().parents[1]
#: the scripted policies shown per task (names in :data:`envs.scripted.SCRIPTED`), the reference
#: first, each with the env arguments it is played at (the decentralised ones depend on the visual
#: range: they are shown at 1.0 and 2.0)
POLICIES = {
    "rendezvous": {
        "centroid (reference)": ("centroid", {}),
        "local centroid (decentralised)": ("local_centroid", {}),
        "local centroid (decentralised), visual range 2.0": ("local_centroid", {"visual_range": 2.0}),
    },
    "pursuit": {"chase (reference)": ("chase", {})},
    "resource_collection": {
        "assign and go (reference)": ("assign_and_go", {}),
        "nearest pool (no agreement)": ("nearest_pool", {}),
        "local assign and go (decentralised)": ("local_assign_and_go", {}),
        "local assign and go (decentralised), visual range 2.0": ("local_assign_and_go", {"visual_range": 2.0}),
        "reactive assign and go (decentralised, replanned every step)": ("reactive_assign_and_go", {}),
    },
}


def table(agents: list[int], episodes: int) -> str:
    lines = [
        "# Scripted references",
        "",
        f"Team return per episode, mean ± std over {episodes} episodes (seeds 10000 + k), each task at its "
        f"default settings (visual range 1.0, 200 steps) unless the row says otherwise. Command: "
        f"`python -m benchmarks.references --episodes {episodes}`.",
        "",
        "| task | policy | " + " | ".join(f"N = {n}" for n in agents) + " |",
        "|---|---|" + "---|" * len(agents),
    ]
    for task in TASKS:
        rows = {**POLICIES[task], "uniformly random": (None, {})}
        for label, (name, env_kwargs) in rows.items():
            cells = []
            for n in agents:
                env = make_parallel_env(task, n_agents=n, **env_kwargs)
                seeds = range(10_000, 10_000 + episodes)
                returns = [run_episode(env, SCRIPTED[name]() if name else UniformRandom(s), s) for s in seeds]
                cells.append(f"{np.mean(returns):.1f} ± {np.std(returns):.1f}")
            lines.append(f"| {task} | {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agents", type=int, nargs="+", default=[4, 8, 16], help="team sizes")
    parser.add_argument("--episodes", type=int, default=20, help="episodes per cell")
    parser.add_argument("--out", default=str(ROOT / "results" / "references.md"), help="markdown output")
    args = parser.parse_args(argv)
    text = table(args.agents, args.episodes)
    Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()

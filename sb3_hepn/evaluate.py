"""Evaluate a trained model: team return and each task's own success metrics, optional GIF."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from envs import make_parallel_env
from envs.kernels import sum_pairwise_distances
from sb3_hepn.wrappers import CentralisedCriticWrapper


def _episode_metrics(task: str, env, trace: dict[str, list]) -> dict[str, float]:
    base = env.unwrapped
    if task == "rendezvous":
        n = base.n_agents
        pairs = max(n * (n - 1) / 2, 1)
        return {"final_mean_pairwise_distance": sum_pairwise_distances(base.agent_positions) / pairs}
    if task == "pursuit":
        distances = np.array(trace["prey_distance"])
        return {"final_prey_distance": float(distances[-1]), "min_prey_distance": float(distances.min()),
                "captured": float(distances.min() < base.capture_radius)}
    return {"final_balance": float(trace["balance"][-1]), "collisions": float(np.sum(trace["collisions"])),
            "final_mean_pool_distance": float(trace["pool_distance"][-1])}


def _record(task: str, env, trace: dict[str, list]) -> None:
    base = env.unwrapped
    if task == "pursuit":
        trace.setdefault("prey_distance", []).append(
            float(np.linalg.norm(base.agent_positions - base.prey_position, axis=1).min()))
    elif task == "resource_collection":
        nearest, collisions, counts = base.reward_terms()
        trace.setdefault("balance", []).append(float(np.abs(counts - counts.mean()).sum()))
        trace.setdefault("collisions", []).append(collisions)
        trace.setdefault("pool_distance", []).append(nearest / base.n_agents)


def evaluate(
    model,
    task: str,
    env_kwargs: dict[str, Any] | None = None,
    episodes: int = 20,
    deterministic: bool = True,
    seed: int = 10_000,
    gif: str | Path | None = None,
) -> dict[str, Any]:
    """Run ``episodes`` episodes of ``task`` with ``model`` and summarise them.

    :param model: anything with SB3's ``predict`` (a loaded ``HEPNPPO``)
    :param task: task name
    :param env_kwargs: the task's constructor arguments (the run's)
    :param episodes: number of episodes
    :param deterministic: use the policy's mean action (else sample)
    :param seed: episode ``k`` starts from ``reset(seed=seed + k)``
    :param gif: write the first episode as an animated GIF here
    :return: team return mean/std and the mean of each task metric (see the README)
    """
    kwargs = dict(env_kwargs or {})
    kwargs["render_mode"] = "rgb_array" if gif else None
    env = CentralisedCriticWrapper(make_parallel_env(task, **kwargs))
    returns, lengths, per_episode, frames = [], [], [], []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        trace: dict[str, list] = {}
        total, steps, done = 0.0, 0, False
        while not done:
            if gif and k == 0:
                frames.append(env.render())
            agents = list(obs)
            actions, _ = model.predict(np.stack([obs[a] for a in agents]), deterministic=deterministic)
            obs, rewards, terms, truncs, _ = env.step(dict(zip(agents, actions)))
            total += float(np.mean(list(rewards.values())))
            steps += 1
            _record(task, env, trace)
            done = all(terms.values()) or all(truncs.values())
        returns.append(total)
        lengths.append(steps)
        per_episode.append(_episode_metrics(task, env, trace))
    summary: dict[str, Any] = {
        "task": task, "episodes": episodes, "deterministic": deterministic,
        "team_return_mean": float(np.mean(returns)), "team_return_std": float(np.std(returns)),
        "episode_length_mean": float(np.mean(lengths)),
    }
    for key in per_episode[0]:
        values = [m[key] for m in per_episode]
        name = "capture_rate" if key == "captured" else f"{key}_mean"
        summary[name] = float(np.mean(values))
    if gif:
        write_gif(frames, gif)
        summary["gif"] = str(gif)
    return summary


def write_gif(frames: list[np.ndarray], path: str | Path, fps: int = 20) -> None:
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)


def write_json(summary: dict[str, Any], path: str | Path) -> None:
    Path(path).write_text(json.dumps(summary, indent=2) + "\n")

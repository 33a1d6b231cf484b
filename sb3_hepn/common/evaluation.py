"""Evaluate a trained model: team episodes, each task's own success metrics, optional GIF.

- :func:`evaluate`: episodes of a task from seeded resets, with the task's metrics (``eval``);
- :func:`evaluate_policy`: SB3's ``evaluate_policy`` with the same signature and return values,
  counting **team** episodes on a :func:`~sb3_hepn.make_vec_env` VecEnv (SB3's own counts every
  agent row as an episode: with 4 agents one team episode four times, and a fake std).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from envs import make_parallel_env
from envs.render import CLUSTER_COLOURS
from envs.scoring import normalised_score, yardstick
from sb3_hepn.common.files import atomic_write, write_text
from sb3_hepn.common.wrappers import CentralisedCriticWrapper


def _stack(records: list[dict[str, float]]) -> dict[str, np.ndarray]:
    """Turn one ``step_metrics()`` dict per step (an episode has at least one) into one ``(steps,)`` array per key."""
    return {key: np.array([r[key] for r in records]) for key in records[0]}


def evaluate(
    model,
    task: str,
    env_kwargs: dict[str, Any] | None = None,
    episodes: int = 20,
    deterministic: bool = True,
    seed: int = 10_000,
    gif: str | Path | None = None,
    normalise: bool = True,
    gif_clusters: bool = False,
) -> dict[str, Any]:
    """Run ``episodes`` episodes of ``task`` with ``model`` and summarise them.

    The task reports its own metrics: its ``step_metrics()`` after every step, and its
    ``episode_metrics(trace)`` at the end of each episode, whose means over the episodes are
    named ``<key>_mean`` unless the task's ``metric_summaries`` names them otherwise.

    :param model: anything with SB3's ``predict`` (a loaded ``HEPNPPO``)
    :param task: task name
    :param env_kwargs: the task's constructor arguments (the run's)
    :param episodes: number of episodes
    :param deterministic: use the policy's mean action (else sample)
    :param seed: episode ``k`` starts from ``reset(seed=seed + k)``
    :param gif: write the first episode as an animated GIF here
    :param gif_clusters: colour each agent in the GIF by its cluster in the policy's team
        assignment (a HEPN policy's ``team_clusters``; the labels of one frame are shared by the team)
    :param normalise: also play the task's scripted reference and uniformly random commands on the
        same episodes and report ``normalised_score = (R - R_random) / (R_reference - R_random)``
        (:mod:`envs.scoring`)
    :return: team return mean/std and the mean of each task metric (docs/tasks.md)
    """
    kwargs = dict(env_kwargs or {})
    kwargs["render_mode"] = "rgb_array" if gif else None
    env = CentralisedCriticWrapper(make_parallel_env(task, **kwargs))
    base = env.env  # the task: a swarm env, or an outside env's DeclaredEnv (its metrics and colours)
    # a model of local rows alone (SB3's own PPO) is given the actor part of each row
    space = getattr(model, "observation_space", None)
    local_only = space is not None and space.shape == (env.layout.actor.size,)
    returns, lengths, per_episode, frames = [], [], [], []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        records: list[dict[str, float]] = []
        total, done = 0.0, False
        while not done:
            agents = list(obs)
            rows = np.stack([obs[a] for a in agents])
            if gif and k == 0:
                if gif_clusters:
                    labels = model.policy.team_clusters(model.policy.obs_to_tensor(rows)[0])[0].cpu().numpy()
                    base.agent_colours = CLUSTER_COLOURS[labels % len(CLUSTER_COLOURS)]
                frame = annotate_frame(env.render(), len(records), total, ("agent", *base.entity_types))
                frames.append(gif_frame(frame))
            if local_only:
                rows = rows[:, : env.layout.actor.size]
            actions, _ = model.predict(rows, deterministic=deterministic)
            obs, rewards, terms, truncs, _ = env.step(dict(zip(agents, actions)))
            total += float(np.mean(list(rewards.values())))
            records.append(base.step_metrics())
            done = all(terms.values()) or all(truncs.values())
        returns.append(total)
        lengths.append(len(records))
        per_episode.append(base.episode_metrics(_stack(records)))
    summary: dict[str, Any] = {
        "task": task,
        "episodes": episodes,
        "deterministic": deterministic,
        "team_return_mean": float(np.mean(returns)),
        "team_return_std": float(np.std(returns)),
        "episode_length_mean": float(np.mean(lengths)),
    }
    for key in per_episode[0]:
        name = base.metric_summaries.get(key, f"{key}_mean")
        summary[name] = float(np.mean([m[key] for m in per_episode]))
    if normalise:
        reference, random = yardstick(task, env_kwargs, [seed + k for k in range(episodes)])
        summary.update(
            reference_return_mean=reference,
            random_return_mean=random,
            normalised_score=normalised_score(summary["team_return_mean"], reference, random),
        )
    if gif:
        write_gif(frames, gif)
        summary["gif"] = str(gif)
    return summary


def evaluate_policy(
    model: Any,
    env: Any,
    n_eval_episodes: int = 10,
    deterministic: bool = True,
    render: bool = False,
    callback: Callable[[dict[str, Any], dict[str, Any]], None] | None = None,
    reward_threshold: float | None = None,
    return_episode_rewards: bool = False,
    warn: bool = True,
) -> tuple[float, float] | tuple[list[float], list[int]]:
    """SB3's ``evaluate_policy`` for a VecEnv of teams: one episode per team episode.

    ``env`` is a :func:`~sb3_hepn.make_vec_env` VecEnv (or a VecEnv wrapper around one): rows
    ``k * N .. k * N + N - 1`` are the agents of team copy ``k``. The episodes are divided over
    the copies as SB3 divides them over its envs. A team's return is what the VecEnv reports in
    ``info["episode"]`` (the sum over steps of the agents' mean reward, unnormalised), else the
    same sum of the rewards seen here. Any other VecEnv goes to SB3's own ``evaluate_policy``.

    :param model: anything with SB3's ``predict`` (a ``HEPNPPO`` or its policy)
    :param env: the VecEnv of teams
    :param n_eval_episodes: team episodes to run
    :param deterministic: use the policy's mean action
    :param render: render the env at every step
    :param callback: called with ``(locals(), globals())`` for every team after each step
    :param reward_threshold: raise ``AssertionError`` if the mean team return is not above it
    :param return_episode_rewards: return the lists of team returns and lengths
    :param warn: passed to SB3's ``evaluate_policy`` for a VecEnv that is not of teams
    :return: mean and std of the team returns, or the lists ``(returns, lengths)``
    """
    n_agents = getattr(env, "n_agents", None)
    if not isinstance(n_agents, int) or env.num_envs % n_agents:
        from stable_baselines3.common.evaluation import evaluate_policy as sb3_evaluate_policy

        return sb3_evaluate_policy(
            model, env, n_eval_episodes, deterministic, render, callback, reward_threshold, return_episode_rewards, warn
        )
    n_copies = env.num_envs // n_agents
    targets = np.array([(n_eval_episodes + k) // n_copies for k in range(n_copies)])
    counts = np.zeros(n_copies, dtype=int)
    team_returns, team_lengths = np.zeros(n_copies), np.zeros(n_copies, dtype=int)
    episode_rewards: list[float] = []
    episode_lengths: list[int] = []
    observations, states = env.reset(), None
    episode_starts = np.ones(env.num_envs, dtype=bool)
    while (counts < targets).any():
        actions, states = model.predict(
            observations, state=states, episode_start=episode_starts, deterministic=deterministic
        )
        observations, rewards, dones, infos = env.step(actions)
        team_returns += np.asarray(rewards, dtype=np.float64).reshape(n_copies, n_agents).mean(axis=1)
        team_lengths += 1
        team_done = np.asarray(dones).reshape(n_copies, n_agents).any(axis=1)
        for copy in np.flatnonzero(counts < targets):  # copies, not agents: bookkeeping only
            info = infos[copy * n_agents]
            if callback is not None:
                callback(locals(), globals())
            if team_done[copy]:
                episode = info.get("episode", {"r": team_returns[copy], "l": team_lengths[copy]})
                episode_rewards.append(float(episode["r"]))
                episode_lengths.append(int(episode["l"]))
                counts[copy] += 1
        team_returns[team_done], team_lengths[team_done] = 0.0, 0
        episode_starts = np.asarray(dones, dtype=bool)
        if render:
            env.render()
    mean_reward, std_reward = float(np.mean(episode_rewards)), float(np.std(episode_rewards))
    if reward_threshold is not None:
        assert mean_reward > reward_threshold, f"mean team return {mean_reward:.2f} < threshold {reward_threshold:.2f}"
    if return_episode_rewards:
        return episode_rewards, episode_lengths
    return mean_reward, std_reward


def annotate_frame(frame: np.ndarray, step: int, team_return: float, node_types: tuple[str, ...]) -> np.ndarray:
    """``frame`` with a band below it: the step counter, the team return so far, and a legend of
    the colours of ``node_types`` (agents, prey, pools, obstacles).

    :param frame: an ``rgb_array`` frame (H, W, 3)
    :param step: steps done in the episode
    :param team_return: the team return so far
    :param node_types: the kinds of bodies in the frame, for the legend
    :return: the (H + 40, W, 3) annotated frame
    """
    from PIL import Image, ImageDraw

    from envs.render import COLOURS

    height, width = frame.shape[:2]
    image = Image.new("RGB", (width, height + 40), COLOURS["background"])
    image.paste(Image.fromarray(frame), (0, 0))
    draw = ImageDraw.Draw(image)
    draw.line([(0, height), (width, height)], fill=COLOURS["range"])
    draw.text((6, height + 4), f"step {step}   team return {team_return:.1f}", fill=(0, 0, 0))
    x = 6
    for node_type in dict.fromkeys(node_types):
        draw.rectangle([x, height + 24, x + 9, height + 33], fill=COLOURS[node_type])
        draw.text((x + 13, height + 22), node_type, fill=(0, 0, 0))
        x += 19 + int(draw.textlength(node_type))
    return np.asarray(image)


def gif_frame(frame: np.ndarray):
    """One RGB frame as the 256-colour image a GIF stores (a byte per pixel, not three: an episode's
    frames stay small in memory until :func:`write_gif`)."""
    from PIL import Image

    return Image.fromarray(frame).quantize(colors=256, method=Image.Quantize.MEDIANCUT)


def write_gif(frames: list, path: str | Path, fps: int = 20) -> None:
    """Write frames (RGB arrays or :func:`gif_frame` images) as a looping GIF, atomically."""
    from PIL import Image

    images = [f if isinstance(f, Image.Image) else gif_frame(f) for f in frames]
    atomic_write(
        Path(path),
        lambda tmp: images[0].save(
            tmp, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0
        ),
    )


def write_json(summary: dict[str, Any], path: str | Path) -> None:
    """Write an evaluation summary as JSON, atomically."""
    write_text(Path(path), json.dumps(summary, indent=2) + "\n")

"""Scoring against the scripted policies: episodes, the yardstick and the normalised score.

The normalised score is ``(R - R_random) / (R_reference - R_random)``: 1.0 for the task's
reference (:data:`envs.scripted.REFERENCES`), 0.0 for uniformly random commands.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from envs import make_parallel_env
from envs.scripted import REFERENCES, Reference, UniformRandom


def run_episode(env: Any, policy: Reference, seed: int) -> float:
    """Play one episode of ``env`` with ``policy``; return the team return.

    :param env: a swarm ``ParallelEnv``
    :param policy: a scripted policy (:class:`~envs.scripted.Reference`)
    :param seed: the episode's ``reset`` seed
    """
    env.reset(seed=seed)
    policy.reset(env)
    total = 0.0
    while env.agents:
        _, rewards, *_ = env.step(dict(zip(env.agents, policy.act(env))))
        total += float(np.mean(list(rewards.values())))
    return total


def yardstick(task: str, env_kwargs: dict[str, Any] | None, seeds: list[int]) -> tuple[float, float]:
    """Mean team returns of the task's reference and of uniformly random commands, on the episodes
    ``reset(seed=s)`` for ``s`` in ``seeds`` (the same starts as an evaluation on those seeds).

    :param task: task name
    :param env_kwargs: the task's constructor arguments (``render_mode`` is ignored)
    :param seeds: the episodes' ``reset`` seeds
    :return: ``(R_reference, R_random)``, the 1.0 and the 0.0 of :func:`normalised_score`
    """
    kwargs = {k: v for k, v in dict(env_kwargs or {}).items() if k != "render_mode"}
    env = make_parallel_env(task, **kwargs)
    reference = float(np.mean([run_episode(env, REFERENCES[task](), s) for s in seeds]))
    random = float(np.mean([run_episode(env, UniformRandom(s), s) for s in seeds]))
    return reference, random


def normalised_score(team_return: float, reference: float, random: float) -> float:
    """``(R - R_random) / (R_reference - R_random)``: 0 for random commands, 1 for the reference.

    :param team_return: the team return ``R``
    :param reference: ``R_reference``
    :param random: ``R_random``
    """
    return (team_return - random) / (reference - random)

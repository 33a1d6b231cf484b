"""Rendezvous: the agents gather at one point (supplement 4.4).

Team reward, shared by every agent at every step::

    R = - sum_{i<j} d_ij - lambda * sum_i ||a_i||_2

with distances after the move and ``a_i`` the applied (clipped) velocity command. There are
no task entities: each agent observes the other agents inside its ``visual_range``.
"""

from __future__ import annotations

import numpy as np
from pettingzoo.utils.conversions import parallel_to_aec

from envs.engine import SwarmEnv
from envs.kernels import sum_of_norms, sum_pairwise_distances
from envs.validation import NON_NEGATIVE, REWARD_LIMIT, check_limit, check_real


class RendezvousEnv(SwarmEnv):
    """Rendezvous task.

    :param action_penalty: ``lambda``, the weight of the action-magnitude penalty, a real in
        ``[0, 1e6]``; the reward bound ``N (N - 1) P + lambda N |v_max|`` (``P`` the agents'
        position bound) must not exceed 1e9
    :param kwargs: the engine's arguments (see :class:`envs.engine.SwarmEnv`)
    """

    metadata = {**SwarmEnv.metadata, "name": "rendezvous_v0"}

    def __init__(self, action_penalty: float = 0.1, **kwargs) -> None:
        self.action_penalty = check_real("action_penalty", action_penalty, NON_NEGATIVE)
        super().__init__(**kwargs)

    def reward_bound(self) -> float:
        """``N (N - 1) P + lambda N |v_max|``: every pair at most ``2 P`` apart, every action at most ``|v_max|``."""
        n = self.n_agents
        return n * (n - 1) * self.position_bound("agent") + self.action_penalty * n * float(np.linalg.norm(self.v_max))

    def _check_limits(self) -> None:
        super()._check_limits()
        check_limit(
            "n_agents, action_penalty, spawn_radius, max_cycles, dt, v_max",
            "the reward bound N (N - 1) P + action_penalty N |v_max|",
            self.reward_bound(),
            REWARD_LIMIT,
        )

    def _reward(self, action: np.ndarray) -> float:
        pair_sum = sum_pairwise_distances(self.agent_positions)
        return -pair_sum - self.action_penalty * sum_of_norms(action)

    def episode_metrics(self, trace: dict[str, np.ndarray]) -> dict[str, float]:
        """``final_mean_pairwise_distance``: the mean of ``d_ij`` over the pairs at the end.

        :param trace: the episode's per-step values (unused: this task records none)
        :return: the metric (0 for a single agent)
        """
        pairs = max(self.n_agents * (self.n_agents - 1) / 2, 1)
        return {"final_mean_pairwise_distance": sum_pairwise_distances(self.agent_positions) / pairs}


def parallel_env(**kwargs) -> RendezvousEnv:
    """The Rendezvous task as a PettingZoo ``ParallelEnv``."""
    return RendezvousEnv(**kwargs)


def env(**kwargs):
    """The Rendezvous task as a PettingZoo ``AECEnv``."""
    return parallel_to_aec(parallel_env(**kwargs))

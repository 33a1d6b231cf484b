"""Resource Collection: the agents spread over resource pools and avoid collisions.

Team reward (supplement 4.4)::

    R = - sum_i min_r d_ir - alpha * C - beta * sum_r |n_r - n_bar|

- ``C``: the number of collisions, i.e. agent pairs closer than ``collision_radius`` plus
  agent-obstacle pairs closer than ``collision_radius``;
- ``n_r``: agents within ``pool_radius`` of pool ``r``; ``n_bar``: the mean of ``n_r`` over
  the pools (the supplement's "average number of agents per resource pool").

Pools and obstacles are static points placed uniformly in the start disc. Each slot carries
one extra invariant scalar, ``nearest_pool`` (1 on the slot of the ego's nearest pool),
which with the slot's ``(d, cos, sin)`` gives the supplement's nearest-pool terms. Pools are
observed at any distance by default (``pool_visual_range=inf``); obstacles and other agents
only within ``visual_range``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pettingzoo.utils.conversions import parallel_to_aec

from envs.engine import SwarmEnv, sample_spawn
from envs.kernels import resource_terms
from envs.validation import MAX_ENTITIES, NON_NEGATIVE, REWARD_LIMIT, check_int, check_limit, check_real


class ResourceCollectionEnv(SwarmEnv):
    """Resource Collection task.

    :param n_pools: number of resource pools, an integer in ``[1, 1024]``
    :param n_obstacles: number of obstacles, an integer in ``[0, 1024]``
    :param pool_radius: an agent within this distance of a pool is at that pool; positive
    :param collision_radius: bodies closer than this collide; positive
    :param collision_penalty: ``alpha``, a real in ``[0, 1e6]``
    :param balance_penalty: ``beta``, a real in ``[0, 1e6]``; the reward bound
        ``N (P + R) + alpha (N (N - 1) / 2 + N n_obstacles) + beta n_pools N`` (``P`` the
        agents' position bound, ``R`` the start bound, within which pools and obstacles lie)
        must not exceed 1e9
    :param pool_visual_range: range at which agents observe pools; positive or ``inf``
    :param kwargs: the engine's arguments (see :class:`envs.engine.SwarmEnv`)
    """

    metadata = {**SwarmEnv.metadata, "name": "resource_collection_v0"}
    extra_names = ("nearest_pool",)
    option_keys = ("pool_positions", "obstacle_positions")

    def __init__(
        self,
        n_pools: int = 2,
        n_obstacles: int = 2,
        pool_radius: float = 0.2,
        collision_radius: float = 0.1,
        collision_penalty: float = 1.0,
        balance_penalty: float = 1.0,
        pool_visual_range: float = np.inf,
        **kwargs,
    ) -> None:
        self.n_pools = check_int("n_pools", n_pools, 1, MAX_ENTITIES)
        self.n_obstacles = check_int("n_obstacles", n_obstacles, 0, MAX_ENTITIES)
        self.pool_radius = check_real("pool_radius", pool_radius)
        self.collision_radius = check_real("collision_radius", collision_radius)
        self.collision_penalty = check_real("collision_penalty", collision_penalty, NON_NEGATIVE)
        self.balance_penalty = check_real("balance_penalty", balance_penalty, NON_NEGATIVE)
        self.pool_visual_range = check_real("pool_visual_range", pool_visual_range, allow_inf=True)
        self.entity_types = ("pool",) * self.n_pools + ("obstacle",) * self.n_obstacles
        super().__init__(**kwargs)

    def reward_bound(self) -> float:
        """``N (P + R) + alpha C_max + beta n_pools N``: each agent at most ``P + R`` from a pool,
        at most ``C_max = N (N - 1) / 2 + N n_obstacles`` collisions, each ``|n_r - n_bar| <= N``."""
        n = self.n_agents
        collisions = n * (n - 1) / 2 + n * self.n_obstacles
        return (
            n * (self.position_bound("agent") + self.start_bound)
            + self.collision_penalty * collisions
            + self.balance_penalty * self.n_pools * n
        )

    def _check_limits(self) -> None:
        super()._check_limits()
        check_limit(
            "n_agents, n_pools, n_obstacles, collision_penalty, balance_penalty, spawn_radius, max_cycles, dt, v_max",
            "the reward bound N (P + R) + alpha C_max + beta n_pools N",
            self.reward_bound(),
            REWARD_LIMIT,
        )

    @property
    def pool_positions(self) -> np.ndarray:
        """``(n_pools, 2)`` pool positions."""
        return self.entity_positions[: self.n_pools]

    @property
    def obstacle_positions(self) -> np.ndarray:
        """``(n_obstacles, 2)`` obstacle positions."""
        return self.entity_positions[self.n_pools :]

    @property
    def required_state(self) -> tuple[str, ...]:
        """The pools' and, if any, the obstacles' positions (see :attr:`envs.engine.SwarmEnv.required_state`)."""
        return ("pool_positions", "obstacle_positions") if self.n_obstacles else ("pool_positions",)

    def _range_of(self, node_type: str) -> float:
        return self.pool_visual_range if node_type == "pool" else self.visual_range

    def _spawn_entities(self, options: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        def place(key: str, count: int) -> np.ndarray:
            default = sample_spawn(self._rng, count, self.spawn_radius, "disc", 0.0)
            return self._option_positions(options, key, (count, 2), default)

        positions = np.concatenate(
            [place("pool_positions", self.n_pools), place("obstacle_positions", self.n_obstacles)]
        )
        return positions, np.zeros_like(positions)

    def reward_terms(self, agent_positions: np.ndarray | None = None) -> tuple[float, int, np.ndarray]:
        """``(sum_i min_r d_ir, C, n_r)`` at the current state, or with the agents at
        ``agent_positions`` (``(N', 2)``, any number of agents) and the pools and obstacles where they are."""
        agents = self.agent_positions if agent_positions is None else agent_positions
        pools, obstacles = self.pool_positions, self.obstacle_positions
        return resource_terms(agents, pools, obstacles, self.pool_radius, self.collision_radius)

    @staticmethod
    def _imbalance(counts: np.ndarray) -> float:
        """``sum_r |n_r - n_bar|`` from the per-pool counts ``n_r``."""
        return float(np.abs(counts - counts.mean()).sum())

    def team_reward(self, agent_positions: np.ndarray | None = None) -> float:
        """``R`` at the current state, or with the agents at ``agent_positions`` (see :meth:`reward_terms`)."""
        nearest, collisions, counts = self.reward_terms(agent_positions)
        return -nearest - self.collision_penalty * collisions - self.balance_penalty * self._imbalance(counts)

    def _reward(self, action: np.ndarray) -> float:
        return self.team_reward()

    def difference_rewards(self) -> np.ndarray:
        """Each agent's difference reward at the current state, in ``possible_agents`` order::

            D_i = R(z) - R(z without agent i)

        the team reward minus the one the same state would give without agent ``i`` (its distance
        to its pool, its collisions, and what it adds to or takes from the pools' imbalance, with
        ``n_bar`` over the other agents). Not a reward of the task: a learner may train each agent
        on its ``D_i`` (``make_vec_env(..., reward_credit="difference")``), which moves with that
        agent's own actions where ``R`` moves with everyone's. Invariant under rotations,
        reflections and translations of the whole state; permuting the agents permutes it.

        :return: ``(N,)`` float64
        """
        team = self.team_reward()
        without = ~np.eye(self.n_agents, dtype=bool)  # row i: every agent but i
        return np.array([team - self.team_reward(self.agent_positions[keep]) for keep in without])

    def step_metrics(self) -> dict[str, float]:
        """``balance`` (``sum_r |n_r - n_bar|``), ``collisions`` (``C``) and ``pool_distance``
        (``mean_i min_r d_ir``) at the current state.

        :return: the per-step values
        """
        nearest, collisions, counts = self.reward_terms()
        return {
            "balance": self._imbalance(counts),
            "collisions": float(collisions),
            "pool_distance": nearest / self.n_agents,
        }

    def episode_metrics(self, trace: dict[str, np.ndarray]) -> dict[str, float]:
        """``final_balance``, ``collisions`` summed over the steps and ``final_mean_pool_distance``.

        :param trace: the episode's ``balance``, ``collisions`` and ``pool_distance`` values
        :return: the three metrics
        """
        return {
            "final_balance": float(trace["balance"][-1]),
            "collisions": float(trace["collisions"].sum()),
            "final_mean_pool_distance": float(trace["pool_distance"][-1]),
        }

    def _slot_extras(self, dist: np.ndarray) -> np.ndarray:
        extras = np.zeros((*dist.shape, 1))
        first_pool = dist.shape[1] - len(self.entity_types)  # the entity slots come last, pools first
        nearest = first_pool + np.argmin(dist[:, first_pool : first_pool + self.n_pools], axis=1)
        extras[np.arange(dist.shape[0]), nearest, 0] = 1.0
        return extras


def parallel_env(**kwargs) -> ResourceCollectionEnv:
    """The Resource Collection task as a PettingZoo ``ParallelEnv``."""
    return ResourceCollectionEnv(**kwargs)


def env(**kwargs):
    """The Resource Collection task as a PettingZoo ``AECEnv``."""
    return parallel_to_aec(parallel_env(**kwargs))

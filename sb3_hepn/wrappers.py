"""Centralised critic: every agent's observation also carries the global state."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo.utils.wrappers import BaseParallelWrapper

from envs.layout import ObservationLayout


class CentralisedCriticWrapper(BaseParallelWrapper):
    """Append the agent-specific global state to each agent's local observation.

    Agent ``i`` observes ``[local_i | global_i]``, where ``global_i`` lists every agent and
    entity in the local slot format with agent ``i`` first (see :mod:`envs.layout`). Each
    row of SB3's shuffled rollout buffer then carries both what the decentralised actor may
    see and what the centralised critic needs. The wrapped env must provide
    ``observation_layout``, ``global_layout`` and ``global_observations()``, as every
    :class:`envs.engine.SwarmEnv` does. Usable without SB3.

    :param env: a swarm ``ParallelEnv``
    """

    def __init__(self, env) -> None:
        super().__init__(env)
        base = env.unwrapped
        for required in ("observation_layout", "global_layout", "global_observations"):
            if not hasattr(base, required):
                raise ValueError(f"env: {type(base).__name__} has no {required!r}; expected a swarm env")
        self.layout = ObservationLayout(actor=base.observation_layout, critic=base.global_layout)
        self.possible_agents = env.possible_agents
        space = spaces.Box(-np.inf, np.inf, (self.layout.size,), np.float32)
        self._observation_spaces = {agent: space for agent in env.possible_agents}

    @property
    def agents(self) -> list[str]:
        return self.env.agents

    @agents.setter
    def agents(self, value: list[str]) -> None:
        self.env.agents = value

    def observation_space(self, agent: str) -> spaces.Space:
        return self._observation_spaces[agent]

    def _with_global(self, local: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if not local:
            return local
        base = self.env.unwrapped
        rows = np.concatenate([base.observation_rows, base.global_observations()], axis=1)
        return dict(zip(local.keys(), rows))

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        return self._with_global(obs), infos

    def step(self, actions: dict[str, np.ndarray]):
        obs, rewards, terminations, truncations, infos = self.env.step(actions)
        return self._with_global(obs), rewards, terminations, truncations, infos

"""The learner's env wrappers: the centralised critic's global state on every agent's row, and
how each agent is credited for the team's reward."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo.utils.wrappers import BaseParallelWrapper

from envs.declared import ForwardsAgents
from envs.layout import ObservationLayout


class CentralisedCriticWrapper(ForwardsAgents, BaseParallelWrapper):
    """Append the agent-specific global state to each agent's local observation.

    Agent ``i`` observes ``[local_i | global_i]``, where ``global_i`` lists every agent and
    entity in the local slot format with agent ``i`` first (see :mod:`envs.layout`). Each
    row of SB3's shuffled rollout buffer then carries both what the decentralised actor may
    see and what the centralised critic needs. The wrapped env must provide
    ``observation_layout``, ``global_layout``, ``global_observations()`` and
    ``observation_bounds(global_view)`` (itself or through its wrappers), as every
    :class:`envs.engine.SwarmEnv` and every :class:`envs.declared.DeclaredEnv` does. The
    observation space is the box of the local bounds followed by the global ones. Usable
    without SB3.

    :param env: a swarm ``ParallelEnv``
    """

    def __init__(self, env) -> None:
        super().__init__(env)
        for required in ("observation_layout", "global_layout", "global_observations", "observation_bounds"):
            if not hasattr(env, required):
                raise ValueError(
                    f"env: {type(env.unwrapped).__name__} has no {required!r}; expected a swarm env "
                    "(an outside env needs envs.declared.DeclaredEnv and its declared layout)"
                )
        if env.global_layout is None:
            raise ValueError(
                "env: its declared layout has no position columns, so there is no global state for a "
                "centralised critic: declare position, or pass centralised_critic=False"
            )
        self.layout = ObservationLayout(env.observation_layout, env.global_layout, getattr(env, "declared", None))
        self.possible_agents = env.possible_agents
        self._local_space: spaces.Space | None = None
        self._space: spaces.Box | None = None

    def observation_space(self, agent: str) -> spaces.Space:
        """The box of ``[local | global]`` rows (the same object for every agent)."""
        local = self.env.observation_space(agent)
        if local is not self._local_space:  # first call, or the base rebuilt its spaces (max_cycles set)
            (low, high), (global_low, global_high) = self.env.observation_bounds(), self.env.observation_bounds(True)
            self._space = spaces.Box(
                np.concatenate([low, global_low]), np.concatenate([high, global_high]), dtype=np.float32
            )
            self._local_space = local
        return self._space

    @property
    def observation_spaces(self) -> dict[str, spaces.Space]:
        """:meth:`observation_space` of every possible agent."""
        return {agent: self.observation_space(agent) for agent in self.possible_agents}

    def _with_global(self, local: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if not local:
            return local
        rows = np.concatenate([self.env.observation_rows, self.env.global_observations()], axis=1)
        return dict(zip(local.keys(), rows))

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        return self._with_global(obs), infos

    def step(self, actions: dict[str, np.ndarray]):
        obs, rewards, terminations, truncations, infos = self.env.step(actions)
        return self._with_global(obs), rewards, terminations, truncations, infos


#: how the learner credits each agent (:func:`~sb3_hepn.make_vec_env`'s ``reward_credit``): every
#: agent gets the team reward (the task's own), or its difference reward (:class:`DifferenceRewardWrapper`)
REWARD_CREDITS = ("team", "difference")


class DifferenceRewardWrapper(ForwardsAgents, BaseParallelWrapper):
    """Each agent's reward is its difference reward ``D_i = R(z) - R(z without agent i)``, and the
    team reward ``R`` goes to ``infos[agent]["team_reward"]``.

    The team reward moves with every agent's actions, so in a team of N one agent's advantage is
    mostly the others' noise; ``D_i`` moves with its own (Wolpert and Tumer's difference rewards).
    The task, its reward and its scores stay the team's: :class:`~sb3_hepn.common.vec_env.SwarmVecEnv`
    records the team return of each episode from ``team_reward``, and evaluation plays the task
    itself. The env must provide ``difference_rewards()`` (``(N,)`` in ``possible_agents`` order,
    as :meth:`envs.resource_collection_v0.ResourceCollectionEnv.difference_rewards` does), and its
    agents must all share one team reward.

    :param env: a swarm ``ParallelEnv``
    """

    def __init__(self, env) -> None:
        super().__init__(env)
        if not callable(getattr(env.unwrapped, "difference_rewards", None)):
            raise ValueError(
                f"env: {type(env.unwrapped).__name__} has no difference_rewards(), so reward_credit "
                "'difference' is not defined for it; use reward_credit 'team'"
            )
        self.possible_agents = env.possible_agents

    def step(self, actions: dict[str, np.ndarray]):
        obs, rewards, terminations, truncations, infos = self.env.step(actions)
        team = set(rewards.values())
        if len(team) > 1:
            raise RuntimeError(f"difference rewards need one team reward shared by every agent, got {sorted(team)}")
        credit = dict(zip(self.possible_agents, self.env.unwrapped.difference_rewards().tolist()))
        for agent in rewards:
            infos[agent] = {**infos[agent], "team_reward": rewards[agent]}
            rewards[agent] = credit[agent]
        return obs, rewards, terminations, truncations, infos

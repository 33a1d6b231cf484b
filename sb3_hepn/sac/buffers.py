"""The replay buffer of :class:`~sb3_hepn.sac.HEPNSAC`: transitions of whole teams.

A team critic evaluates one graph per team state, and the action-graph critic reads every
agent's action of a team (:mod:`sb3_hepn.sac.critics`): its rows must come in whole teams.
:class:`TeamReplayBuffer` stores SB3's ``(buffer_size, n_envs, ...)`` arrays, whose ``n_envs``
rows are ``n_copies`` teams of ``team_size`` agents (row ``k * N + a``: agent ``a`` of env copy
``k``, the order of :func:`~sb3_hepn.make_vec_env`), and samples whole teams: one env step and
one env copy per team, every agent of it, in agent order.
"""

from __future__ import annotations

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

__all__ = ["TeamReplayBuffer"]


class TeamReplayBuffer(ReplayBuffer):
    """SB3's ``ReplayBuffer`` whose samples are whole teams.

    - **Storage.** SB3's arrays, ``(buffer_size, n_envs, ...)`` with ``n_envs = n_copies *
      team_size``: :meth:`team_view` reshapes one to ``(buffer_size, n_copies, team_size, ...)``
      without a copy. :meth:`add` is SB3's: each env step adds the rows of every agent together.
    - **Sampling.** :meth:`sample` draws ``batch_size`` *teams*, each an (env step, env copy)
      pair, and returns ``batch_size * team_size`` rows: row ``t * N + a`` is agent ``a`` of
      team ``t``. With ``team_size=1`` it draws the same random numbers as SB3's
      ``ReplayBuffer.sample`` (step indices, then env indices) and returns the same samples.
    - **Time limits.** As SB3's ``handle_timeout_termination=True``: :meth:`add` stores
      ``info["TimeLimit.truncated"]`` as the timeout, and the sampled ``dones`` are ``done * (1 -
      timeout)``, so truncated episodes are bootstrapped. The next observation of a finished
      episode is ``info["terminal_observation"]``, which SB3's ``OffPolicyAlgorithm._store_transition``
      puts in place before :meth:`add` (:class:`~sb3_hepn.SwarmVecEnv` provides both keys on
      every row of a finished team episode).

    :param buffer_size: maximum number of rows (transitions of single agents), as SB3's; it
        keeps ``buffer_size // n_envs`` env steps
    :param observation_space: observation space
    :param action_space: action space
    :param device: PyTorch device
    :param n_envs: rows per env step (``n_copies * team_size``)
    :param optimize_memory_usage: must be False (SB3's memory-efficient variant is not supported)
    :param handle_timeout_termination: bootstrap at time limits (SB3's default, True)
    :param team_size: N, agents per team (1: single rows, SB3's sampling)
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        team_size: int = 1,
    ) -> None:
        # Deviation from ReplayBuffer: no memory-efficient variant (next observations of a team
        # at a reset come from infos, which the shared array would overwrite)
        if optimize_memory_usage:
            raise ValueError("TeamReplayBuffer does not support optimize_memory_usage=True; pass False")
        if isinstance(team_size, bool) or not isinstance(team_size, (int, np.integer)) or team_size < 1:
            raise ValueError(f"team_size must be an integer >= 1, got {team_size!r}")
        if n_envs % team_size:
            raise ValueError(f"n_envs={n_envs} rows are not whole teams of team_size={team_size} agents")
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=False,
            handle_timeout_termination=handle_timeout_termination,
        )
        self.team_size = int(team_size)
        self.n_copies = n_envs // self.team_size

    def team_view(self, array: np.ndarray) -> np.ndarray:
        """``array`` ``(buffer_size, n_envs, ...)`` as ``(buffer_size, n_copies, team_size, ...)`` (a view)."""
        return array.reshape(self.buffer_size, self.n_copies, self.team_size, *array.shape[2:])

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        """``batch_size`` whole teams: ``batch_size * team_size`` rows in team order.

        :param batch_size: number of teams
        :param env: the ``VecNormalize`` to normalise observations and rewards with, or ``None``
        """
        upper_bound = self.buffer_size if self.full else self.pos
        if upper_bound == 0:
            raise ValueError("the replay buffer is empty")
        batch_inds = np.random.randint(0, upper_bound, size=batch_size)  # as BaseBuffer.sample
        return self._get_samples(batch_inds, env=env)

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> ReplayBufferSamples:
        """The whole teams at env steps ``batch_inds``, each from a random env copy."""
        # Deviation from ReplayBuffer._get_samples: an env copy per sample, then all its agents
        copies = np.random.randint(0, high=self.n_copies, size=(len(batch_inds),))
        steps = np.repeat(batch_inds, self.team_size)
        rows = (copies[:, None] * self.team_size + np.arange(self.team_size)).reshape(-1)
        return self.samples_at(steps, rows, env)

    def samples_at(self, steps: np.ndarray, rows: np.ndarray, env: VecNormalize | None = None) -> ReplayBufferSamples:
        """The samples at env steps ``steps`` and env rows ``rows`` (equal lengths), computed as
        SB3's ``ReplayBuffer._get_samples`` does (``dones`` without the timeouts)."""
        data = (
            self._normalize_obs(self.observations[steps, rows, :], env),
            self.actions[steps, rows, :],
            self._normalize_obs(self.next_observations[steps, rows, :], env),
            # Only use dones that are not due to timeouts
            (self.dones[steps, rows] * (1 - self.timeouts[steps, rows])).reshape(-1, 1),
            self._normalize_reward(self.rewards[steps, rows].reshape(-1, 1), env),
        )
        return ReplayBufferSamples(*tuple(map(self.to_torch, data)))

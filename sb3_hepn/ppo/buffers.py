"""The rollout buffer of :class:`~sb3_hepn.HEPNPPO`: deferred critic values and whole-team minibatches."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any, NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.buffers import RolloutBuffer

#: ``(observation rows, team_size) -> de-normalised values (rows,)``
ValueFunction = Callable[[np.ndarray, "int | None"], np.ndarray]


class TeamRolloutSamples(NamedTuple):
    """SB3's ``RolloutBufferSamples`` plus the expert's command of each row (zeros without an expert)
    and the pre-squash Gaussian sample of each action."""

    observations: th.Tensor
    actions: th.Tensor
    old_values: th.Tensor
    old_log_prob: th.Tensor
    advantages: th.Tensor
    returns: th.Tensor
    expert_actions: th.Tensor
    gaussian_actions: th.Tensor  # the pre-squash sample of each action (the action itself without a squash)

    def chunk(self, rows: slice) -> TeamRolloutSamples:
        """The same samples at rows ``rows`` only."""
        return TeamRolloutSamples(*(samples[rows] for samples in self))


def whole_teams(rows: int, team_size: int | None) -> int:
    """``rows`` rounded down to whole teams of ``team_size`` (at least one team; ``None``: rows)."""
    return rows if team_size is None else max(team_size, rows - rows % team_size)


class TeamRolloutBuffer(RolloutBuffer):
    """SB3's ``RolloutBuffer`` for parameter-sharing agents that come in teams.

    - **Deferred values.** The rollout stores no values while it runs (the actor alone acts);
      :meth:`compute_values` then evaluates the critic on every stored observation, on the last
      one and on the final observations of truncated episodes (:meth:`add_truncation`) in
      large batches. The critic does not change during a rollout, so these are the values that
      SB3 computes step by step, bootstrap at time limits included.
    - **Expert labels.** :meth:`add` takes a scripted expert's commands for the rows it adds
      (``expert_actions=``, as sb3-contrib's masks), the targets of HEPNPPO's imitation term.
    - **Pre-squash samples.** With a squashed action distribution, :meth:`add` also takes the
      Gaussian sample ``u`` behind each action (``gaussian_actions=``), so the training
      log-probability is evaluated at the ``u`` that was drawn.
    - **Whole-team minibatches.** With ``team_size``, :meth:`get` shuffles whole team states:
      each minibatch holds teams with their rows in agent order (row ``k * N + a`` is agent
      ``a`` of team ``k``), so a team critic evaluates one graph per team. Without it, the
      minibatches are SB3's (the same rows for the same random state).

    Arrays keep SB3's ``(n_steps, n_envs, ...)`` layout; nothing is flattened in place.
    """

    def reset(self) -> None:
        super().reset()
        self.truncations: list[tuple[int, int, np.ndarray]] = []  # (step, row, final observation)
        self.expert_actions = np.zeros_like(self.actions, dtype=np.float32)
        self.gaussian_actions = np.zeros_like(self.actions, dtype=np.float32)

    def add(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        *args: Any,
        expert_actions: np.ndarray | None = None,
        gaussian_actions: np.ndarray | None = None,
        **kwargs: Any,
    ) -> None:
        """SB3's ``RolloutBuffer.add``, plus the expert's ``(n_envs, action_dim)`` commands at these
        rows (``None``: no expert, zeros) and the pre-squash samples of the actions (``None``: the
        actions themselves, as for an unsquashed Gaussian)."""
        shape = self.expert_actions.shape[1:]
        if expert_actions is not None:
            self.expert_actions[self.pos] = np.asarray(expert_actions, dtype=np.float32).reshape(shape)
        u = action if gaussian_actions is None else gaussian_actions
        self.gaussian_actions[self.pos] = np.asarray(u, dtype=np.float32).reshape(shape)
        super().add(obs, action, *args, **kwargs)

    def add_truncation(self, row: int, final_observation: np.ndarray) -> None:
        """Record that row ``row``'s episode was truncated at the step about to be added.

        :param row: the env row (agent)
        :param final_observation: its final observation (``info["terminal_observation"]``)
        """
        self.truncations.append((self.pos, int(row), final_observation))

    def compute_values(self, values_of: ValueFunction, last_obs: np.ndarray, team_size: int | None) -> th.Tensor:
        """Fill ``values``, add ``gamma * V(final observation)`` to the rewards of truncated steps,
        and return the values of ``last_obs`` (for GAE).

        :param values_of: the critic, in reward units
        :param last_obs: ``(n_envs, D)`` the observations after the last step
        :param team_size: the rows come in whole teams of this many agents (``None``: row by row)
        """
        rows = np.concatenate([self.observations.reshape(-1, self.observations.shape[-1]), last_obs])
        values = values_of(rows, team_size)  # (step, row) order: whole teams
        self.values[:] = values[: -self.n_envs].reshape(self.values.shape)
        if self.truncations:
            final_values = values_of(np.stack([obs for *_, obs in self.truncations]), None)
            for (step, row, _), value in zip(self.truncations, final_values):
                self.rewards[step, row] += self.gamma * value
        return th.as_tensor(values[-self.n_envs :])

    def get(self, batch_size: int | None = None, team_size: int | None = None) -> Iterator[TeamRolloutSamples]:
        """Shuffled minibatches of ``batch_size`` rows (all rows: one minibatch).

        :param batch_size: rows per minibatch; with ``team_size`` a multiple of it
        :param team_size: shuffle whole teams of this many agents (``None``: single rows)
        """
        assert self.full, "the rollout buffer is not full"
        n_steps, n_envs = self.buffer_size, self.n_envs
        if team_size is None:
            order = np.random.permutation(n_steps * n_envs)  # SB3's order: index env * n_steps + step
            env, step = order // n_steps, order % n_steps
        else:
            teams = np.random.permutation(n_steps * (n_envs // team_size))
            copy, step = teams // n_steps, np.repeat(teams % n_steps, team_size)
            env = (copy[:, None] * team_size + np.arange(team_size)).reshape(-1)
        rows = step * n_envs + env  # into the (step, env)-major flattened arrays
        batch_size = batch_size or len(rows)
        for start in range(0, len(rows), batch_size):
            yield self.samples(rows[start : start + batch_size])

    def samples(self, rows: np.ndarray) -> TeamRolloutSamples:
        """The samples at flat ``(step, env)`` indices ``rows`` (``step * n_envs + env``)."""

        def flat(array: np.ndarray) -> np.ndarray:
            return array.reshape(self.buffer_size * self.n_envs, *array.shape[2:])

        return TeamRolloutSamples(
            self.to_torch(flat(self.observations)[rows]),
            self.to_torch(flat(self.actions)[rows].astype(np.float32, copy=False)),
            self.to_torch(flat(self.values)[rows]),
            self.to_torch(flat(self.log_probs)[rows]),
            self.to_torch(flat(self.advantages)[rows]),
            self.to_torch(flat(self.returns)[rows]),
            self.to_torch(flat(self.expert_actions)[rows]),
            self.to_torch(flat(self.gaussian_actions)[rows]),
        )

"""HEPNSAC: SB3's SAC for parameter-sharing teams, with equivariant graph actors and team Q critics.

Like sb3-contrib's algorithms it subclasses an SB3 algorithm (``stable_baselines3.SAC``) and
follows it where it can; every deviation is marked inline.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import polyak_update
from torch.nn import functional as F

from sb3_hepn.policies.base import AuxiliaryLosses
from sb3_hepn.policies.team_critic import team_size_of
from sb3_hepn.sac.buffers import TeamReplayBuffer
from sb3_hepn.sac.critics import TwinQCritic
from sb3_hepn.sac.policies import POLICY_ALIASES, TeamActor, TeamSACPolicy

__all__ = ["HEPNSAC"]

SelfHEPNSAC = TypeVar("SelfHEPNSAC", bound="HEPNSAC")


class HEPNSAC(SAC):
    """Soft Actor-Critic for a team of parameter-sharing agents (SB3's ``SAC``, team-aware).

    Every row of the ``VecEnv`` is one agent (``n_envs`` = copies x agents, see
    :func:`sb3_hepn.make_vec_env`); all agents share the actor, a
    :class:`~sb3_hepn.sac.policies.TeamSACPolicy` built with ``policy_kwargs=dict(layout=venv.layout)``
    (taken from the VecEnv when not given). What differs from ``SAC``:

    - **Whole teams.** The replay buffer (:class:`~sb3_hepn.sac.buffers.TeamReplayBuffer`) samples
      ``batch_size`` *teams* (``batch_size * N`` rows, in agent order), so that a team critic
      evaluates one graph per team and reads every agent's action. Each row is one agent's
      transition: its own reward, its own ``log pi``, its own ``Q_i(s, a)``; the losses are SAC's,
      means over the rows.
    - **Distribution.** The policies' isotropic Gaussian with one shared ``log_std``, squashed
      radially into the unit disc of SB3's scaled action space (:class:`~sb3_hepn.sac.policies.TeamActor`):
      O(2)-equivariant where SB3's per-axis tanh is not. ``target_entropy="auto"`` is SB3's
      ``-dim(A)`` (-2 for planar actions), per agent.
    - **Warm-up.** Before ``learning_starts`` the actions are uniform in the disc of radius ``v``
      (an O(2)-invariant distribution inside the policy's support), not in the box.
    - **Auxiliary losses.** HEPN's partition loss of the actor and of the critics, weighted by
      ``partition_coef``.

    Kept from SAC: ``train_freq``, ``gradient_steps`` and ``learning_starts`` (counted in VecEnv
    rows, as SB3 counts ``num_timesteps``), twin critics with a polyak-averaged target (``tau``,
    ``target_update_interval``), the automatic entropy temperature (``ent_coef="auto"``),
    ``action_noise`` (added per axis in the scaled box, as SB3 adds it: not equivariant), time-limit
    bootstrapping (``TimeLimit.truncated``) and saving.

    :param policy: the policy (an alias of :data:`~sb3_hepn.sac.policies.POLICY_ALIASES`: ``"HEPNPolicy"``,
        ``"EGNNPolicy"``, ``"MlpPolicy"``, or a :class:`~sb3_hepn.sac.policies.TeamSACPolicy` subclass)
    :param env: the environment (a VecEnv of agents, from :func:`sb3_hepn.make_vec_env`)
    :param learning_rate: learning rate of the actor, the critics and the temperature (float or schedule)
    :param buffer_size: size of the replay buffer in rows (agent transitions), as SB3's
    :param learning_starts: rows (``num_timesteps``) collected before learning starts
    :param batch_size: teams per gradient step (``batch_size * N`` rows)
    :param tau: the soft update coefficient of the target critics
    :param gamma: the discount factor
    :param train_freq: update every ``train_freq`` env steps (or ``(n, "step")``)
    :param gradient_steps: gradient steps per update (``-1``: as many as rows collected)
    :param action_noise: action noise added to the scaled actions (None by default)
    :param replay_buffer_class: a :class:`~sb3_hepn.sac.buffers.TeamReplayBuffer` (subclass)
    :param replay_buffer_kwargs: its keyword arguments (``team_size`` defaults to the layout's N)
    :param optimize_memory_usage: must be False
    :param ent_coef: entropy coefficient, ``"auto"`` (learned, initial 1) or ``"auto_<init>"`` or a float
    :param target_update_interval: update the target critics every this many gradient steps
    :param target_entropy: target entropy of the learned ``ent_coef`` (``"auto"``: ``-dim(A)``)
    :param partition_coef: weight of the policy's ``partition_loss`` (HEPN's Eq. 11) in the actor's
        and in the critics' losses
    :param stats_window_size: episodes averaged for ``rollout/`` logs
    :param tensorboard_log: tensorboard log folder
    :param policy_kwargs: policy arguments; ``layout`` defaults to ``env.layout``
    :param verbose: verbosity level
    :param seed: random seed
    :param device: torch device
    :param _init_setup_model: build the networks now
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = POLICY_ALIASES
    policy: TeamSACPolicy
    actor: TeamActor
    critic: TwinQCritic
    critic_target: TwinQCritic
    replay_buffer: TeamReplayBuffer

    def __init__(
        self,
        policy: str | type[TeamSACPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 100,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        ent_coef: str | float = "auto",
        target_update_interval: int = 1,
        target_entropy: str | float = "auto",
        partition_coef: float = 1.0,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        if optimize_memory_usage:
            raise ValueError("HEPNSAC's TeamReplayBuffer does not support optimize_memory_usage=True; pass False")
        if not partition_coef >= 0:
            raise ValueError(f"partition_coef must be >= 0, got {partition_coef!r}")
        # Deviation from SAC: no gSDE, no n-step returns
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=False,
            ent_coef=ent_coef,
            target_update_interval=target_update_interval,
            target_entropy=target_entropy,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self.partition_coef = float(partition_coef)
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ setup
    def _team_size(self) -> int:
        """N: the layout's agents per team, else the VecEnv's ``n_agents``, else 1."""
        layout = self.policy_kwargs.get("layout")
        if layout is not None and layout.critic is not None:
            return team_size_of(layout.critic)
        n_agents = getattr(self.env, "n_agents", None) if self.env is not None else None
        return int(n_agents) if n_agents else 1

    def _setup_model(self) -> None:
        # Deviation from SAC._setup_model: the layout comes from make_vec_env's VecEnv unless
        # policy_kwargs give one, and the buffer is a TeamReplayBuffer of the layout's teams
        if "layout" not in self.policy_kwargs and getattr(self.env, "layout", None) is not None:
            self.policy_kwargs = {**self.policy_kwargs, "layout": self.env.layout}  # type: ignore[union-attr]
        if not (isinstance(self.policy_class, type) and issubclass(self.policy_class, TeamSACPolicy)):
            raise TypeError(f"HEPNSAC trains TeamSACPolicy subclasses, got {self.policy_class!r}")
        normalizer = self.get_vec_normalize_env()
        if normalizer is not None and normalizer.norm_obs and self.policy_class.needs_raw_observations:
            raise ValueError(
                f"VecNormalize(norm_obs=True) scales each observation axis, which breaks "
                f"{self.policy_class.__name__}'s equivariance: drop VecNormalize or pass norm_obs=False"
            )
        if self.replay_buffer_class in (None, ReplayBuffer):
            self.replay_buffer_class = TeamReplayBuffer
        if not issubclass(self.replay_buffer_class, TeamReplayBuffer):  # type: ignore[arg-type]
            raise TypeError(f"replay_buffer_class must subclass TeamReplayBuffer, got {self.replay_buffer_class}")
        self.replay_buffer_kwargs = {"team_size": self._team_size(), **self.replay_buffer_kwargs}
        super()._setup_model()
        team_size = self.policy.team_size
        if team_size is not None and team_size != self.replay_buffer.team_size:
            raise ValueError(
                f"the replay buffer samples teams of {self.replay_buffer.team_size} agents, "
                f"the critic reads teams of {team_size}"
            )

    def auxiliary_loss_weights(self) -> dict[str, float]:
        """The weight of each auxiliary loss of the policy's networks, by name."""
        return {"partition_loss": self.partition_coef}

    # ------------------------------------------------------------------ rollouts
    def _sample_action(
        self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        if self.num_timesteps >= learning_starts:
            return super()._sample_action(learning_starts, action_noise, n_envs)
        # Deviation from OffPolicyAlgorithm._sample_action: warm-up actions uniform in the unit disc
        # of the scaled space (radius v in the env's units), drawn from the action space's seeded RNG
        rng = self.action_space.np_random
        dim = self.policy.action_dim
        direction = rng.standard_normal((n_envs, dim))
        direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-12)
        scaled_action = (direction * rng.uniform(size=(n_envs, 1)) ** (1.0 / dim)).astype(np.float32)
        if action_noise is not None:  # as SB3: noise in the scaled box, then clipped to it
            scaled_action = np.clip(scaled_action + action_noise(), -1, 1)
        return self.policy.unscale_action(scaled_action), scaled_action

    def dump_logs(self) -> None:
        # Deviation from OffPolicyAlgorithm.dump_logs: at most once per env step. SB3 counts an
        # episode per finished row (``time/episodes``, ``log_interval``), and all N rows of a team
        # finish together, so it would dump the same step several times
        if getattr(self, "_dumped_at", None) == self.num_timesteps:
            return
        self._dumped_at = self.num_timesteps
        super().dump_logs()

    # ------------------------------------------------------------------ training
    def _auxiliary_loss(self, losses: AuxiliaryLosses, prefix: str, logs: dict[str, list[float]]) -> th.Tensor | float:
        """``sum_k weight_k * loss_k`` of a network's auxiliary losses (each logged as ``prefix + name``)."""
        weights = self.auxiliary_loss_weights()
        total: th.Tensor | float = 0.0
        for name, loss in losses.items():
            if name not in weights:
                raise KeyError(f"HEPNSAC has no weight for the auxiliary loss {name!r}")
            logs[prefix + name].append(loss.item())
            if weights[name]:
                total = total + weights[name] * loss
        return total

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """SAC's update on ``batch_size`` whole teams per gradient step (see the class docstring)."""
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)

        logs: dict[str, list[float]] = defaultdict(list)
        for gradient_step in range(gradient_steps):
            # Deviation from SAC.train: whole teams (batch_size * N rows, row t * N + a agent a of team t)
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)

            # every agent's action by the current (shared) actor, and the actor's auxiliary losses
            actions_pi, log_prob, actor_auxiliary = self.actor.action_log_prob_and_losses(replay_data.observations)
            log_prob = log_prob.reshape(-1, 1)

            ent_coef_loss = None
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                ent_coef = th.exp(self.log_ent_coef.detach())
                assert isinstance(self.target_entropy, float)
                ent_coef_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
                logs["ent_coef_loss"].append(ent_coef_loss.item())
            else:
                ent_coef = self.ent_coef_tensor
            logs["ent_coef"].append(ent_coef.item())
            if ent_coef_loss is not None and self.ent_coef_optimizer is not None:
                self.ent_coef_optimizer.zero_grad()
                ent_coef_loss.backward()
                self.ent_coef_optimizer.step()

            with th.no_grad():
                # the team's next actions, all from the current actor; Q_i of each agent's row
                next_actions, next_log_prob = self.actor.action_log_prob(replay_data.next_observations)
                next_q_values = th.cat(self.critic_target(replay_data.next_observations, next_actions), dim=1)
                next_q_values, _ = th.min(next_q_values, dim=1, keepdim=True)
                next_q_values = next_q_values - ent_coef * next_log_prob.reshape(-1, 1)
                target_q_values = replay_data.rewards + (1 - replay_data.dones) * self.gamma * next_q_values

            current_q_values, critic_auxiliary = self.critic.forward_with_losses(
                replay_data.observations, replay_data.actions
            )
            critic_loss = 0.5 * sum(F.mse_loss(current_q, target_q_values) for current_q in current_q_values)
            assert isinstance(critic_loss, th.Tensor)
            logs["critic_loss"].append(critic_loss.item())
            self.critic.optimizer.zero_grad()
            (critic_loss + self._auxiliary_loss(critic_auxiliary, "critic_", logs)).backward()
            self.critic.optimizer.step()

            # the actor's loss: every agent's Q_i with the whole team's actions from the actor
            q_values_pi = th.cat(self.critic(replay_data.observations, actions_pi), dim=1)
            min_qf_pi, _ = th.min(q_values_pi, dim=1, keepdim=True)
            actor_loss = (ent_coef * log_prob - min_qf_pi).mean()
            logs["actor_loss"].append(actor_loss.item())
            self.actor.optimizer.zero_grad()
            (actor_loss + self._auxiliary_loss(actor_auxiliary, "actor_", logs)).backward()
            self.actor.optimizer.step()

            if gradient_step % self.target_update_interval == 0:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)

        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for name, values in logs.items():
            self.logger.record(f"train/{name}", float(np.mean(values)))
        self.logger.record("train/std", th.exp(self.actor.clamped_log_std()).item())

    def learn(
        self: SelfHEPNSAC,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "HEPNSAC",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfHEPNSAC:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

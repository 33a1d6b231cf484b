"""HEPNPPO: SB3's PPO turned into MAPPO (supplement Table 1) for parameter-sharing agents.

Like sb3-contrib's ``MaskablePPO`` it subclasses ``OnPolicyAlgorithm`` and follows ``PPO`` where
it can; every deviation is marked inline.
"""

from __future__ import annotations

import warnings
from collections import defaultdict
from collections.abc import Callable
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import (
    FloatSchedule,
    LinearSchedule,
    explained_variance,
    obs_as_tensor,
    update_learning_rate,
)
from stable_baselines3.common.vec_env import VecEnv

from sb3_hepn.common.callbacks import RolloutProgressBar
from sb3_hepn.policies.base import MAPPOPolicy
from sb3_hepn.ppo.buffers import TeamRolloutBuffer, TeamRolloutSamples, whole_teams
from sb3_hepn.ppo.losses import LossWeights, mappo_losses
from sb3_hepn.ppo.policies import POLICY_ALIASES

SelfHEPNPPO = TypeVar("SelfHEPNPPO", bound="HEPNPPO")
#: rollout rows the update log reads the partition diagnostics on (a few hundred ego graphs pool
#: enough pairs for the coherence score; each row costs a forward pass of the low-level EGN)
DIAGNOSTIC_ROWS = 256


class HEPNPPO(OnPolicyAlgorithm):
    """MAPPO with parameter sharing: PPO with separate actor and critic optimizers, value
    normalisation, a clipped Huber value loss and HEPN's partition loss.

    Every row of the ``VecEnv`` is one agent (``n_envs`` = copies x agents, see
    :func:`sb3_hepn.make_vec_env`); all agents share the policy, a
    :class:`~sb3_hepn.policies.base.MAPPOPolicy` built from ``policy_kwargs=dict(layout=venv.layout)``.
    docs/method.md ("Training") explains each setting and what differs from PPO and MAPPO.

    =============================  ==========================================================
    Table 1 (supplement)           HEPNPPO
    =============================  ==========================================================
    episode length 200             ``n_steps=200``; the env's ``max_cycles=200``
    use valuenorm True             ``policy_kwargs["use_value_norm"]=True`` (policy default)
    use linear lr decay True       ``learning_rate``, ``critic_learning_rate``:
                                   ``LinearSchedule(5e-4, 0.0, 1.0)``
    use proper time limits True    bootstrapping at truncation (``TimeLimit.truncated``)
    use feature normalization      LayerNorm on the (invariant) network inputs (the policy's)
    hidden size 128                the policy's width (``net_arch=[128, 128]``)
    actor learning rate 5e-4       ``learning_rate``
    critic learning rate 5e-4      ``critic_learning_rate`` (own optimizer)
    optimizer epsilon 1e-8         the policy's default Adam ``eps=1e-8``
    weight decay 0                 the policy's default Adam ``weight_decay=0``
    ppo epoch 5, critic epoch 5    ``n_epochs=5``
    actor/critic num mini batch 1  ``batch_size=None`` (``gradient_chunk_size`` bounds memory)
    clip param 0.2                 ``clip_range=0.2``
    use clipped value loss True    ``clip_range_vf=0.2`` (normalised units, MAPPO's max)
    entropy coefficient 0.01       ``ent_coef=0.01``
    value loss coefficient 1       ``vf_coef=1.0``
    gamma 0.99                     ``gamma=0.99``
    use huber loss, delta 10.0     ``huber_delta=10.0`` (``None``: ``0.5 * error ** 2``)
    use gae, gae lambda 0.95       ``gae_lambda=0.95``
    =============================  ==========================================================

    Not in Table 1: ``max_grad_norm=10.0`` and ``critic_max_grad_norm=10.0`` (HARL's), each
    clipping its own network's gradients.

    :param policy: the policy (an alias of :data:`~sb3_hepn.ppo.policies.POLICY_ALIASES`, e.g.
        ``"HEPNPolicy"``, or a :class:`~sb3_hepn.policies.base.MAPPOPolicy` subclass)
    :param env: the environment (a VecEnv of agents, e.g. from :func:`sb3_hepn.make_vec_env`)
    :param learning_rate: learning rate of the actor, a float or an SB3 schedule (progress 1 -> 0)
    :param critic_learning_rate: learning rate of the critic, a float or an SB3 schedule
    :param n_steps: steps per env row (agent) in each rollout
    :param batch_size: minibatch size; ``None``: the whole rollout in one minibatch
    :param n_epochs: epochs over the rollout per update
    :param gamma: discount factor
    :param gae_lambda: GAE lambda
    :param clip_range: PPO clipping parameter (float or schedule)
    :param clip_range_vf: value clipping in normalised units (float, schedule; ``None``: none)
    :param normalize_advantage: normalise the advantages over each minibatch
    :param ent_coef: entropy coefficient
    :param vf_coef: value loss coefficient
    :param max_grad_norm: gradient clipping of the actor (and ``log_std``); ``None``: none
    :param critic_max_grad_norm: gradient clipping of the critic; ``None``: none
    :param huber_delta: delta of the Huber value loss; ``None``: squared error ``0.5 e**2``
    :param partition_coef: weight of the policy's ``partition_loss`` (HEPN's Eq. 11); the
        policy's own auxiliary losses (ESP's, GCS's) are weighted by its own arguments
        (:meth:`~sb3_hepn.policies.base.MAPPOPolicy.auxiliary_loss_weights`); :meth:`loss_weights`
        gathers every weight
    :param expert: a scripted expert that labels observation rows with its commands
        (:class:`~envs.scripted.ObservationExpert`); ``None``: no imitation term
    :param imitation_coef: weight of the imitation term ``||mean - expert command||^2`` (a float
        or an SB3 schedule); must be positive with an expert and 0 without one
    :param gradient_chunk_size: if set, evaluate each minibatch in chunks of at most this many
        rows and accumulate the gradients: the same update, with bounded memory
    :param rollout_buffer_class: a :class:`~sb3_hepn.ppo.buffers.TeamRolloutBuffer` (subclass)
    :param rollout_buffer_kwargs: its keyword arguments
    :param target_kl: stop an update's epochs when the approximate KL exceeds ``1.5 * target_kl``
    :param stats_window_size: episodes averaged for ``rollout/`` logs
    :param tensorboard_log: tensorboard log folder
    :param policy_kwargs: policy arguments; must include ``layout``
    :param verbose: verbosity level
    :param seed: random seed
    :param device: torch device
    :param _init_setup_model: build the networks now
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = POLICY_ALIASES
    policy: MAPPOPolicy
    rollout_buffer: TeamRolloutBuffer

    def __init__(
        self,
        policy: str | type[MAPPOPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = LinearSchedule(5e-4, 0.0, 1.0),  # noqa: B008 (immutable, SB3's class)
        critic_learning_rate: float | Schedule = LinearSchedule(5e-4, 0.0, 1.0),  # noqa: B008
        n_steps: int = 200,
        batch_size: int | None = None,
        n_epochs: int = 5,
        gamma: float = 0.99,
        gae_lambda: float = 0.95,
        clip_range: float | Schedule = 0.2,
        clip_range_vf: float | Schedule | None = 0.2,
        normalize_advantage: bool = True,
        ent_coef: float = 0.01,
        vf_coef: float = 1.0,
        max_grad_norm: float | None = 10.0,
        critic_max_grad_norm: float | None = 10.0,
        huber_delta: float | None = 10.0,
        partition_coef: float = 1.0,
        expert: Callable[[np.ndarray], np.ndarray] | None = None,
        imitation_coef: float | Schedule = 0.0,
        gradient_chunk_size: int | None = None,
        rollout_buffer_class: type[TeamRolloutBuffer] | None = None,
        rollout_buffer_kwargs: dict[str, Any] | None = None,
        target_kl: float | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        if policy_kwargs is not None and "critic_lr_schedule" in policy_kwargs:
            raise ValueError(
                "pass the critic's learning rate as HEPNPPO(critic_learning_rate=...), not in policy_kwargs"
            )
        # Deviation from PPO: batch_size=None means one minibatch (PPO insists on an integer)
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            n_steps=n_steps,
            gamma=gamma,
            gae_lambda=gae_lambda,
            ent_coef=ent_coef,
            vf_coef=vf_coef,
            max_grad_norm=max_grad_norm,  # type: ignore[arg-type]
            use_sde=False,
            sde_sample_freq=-1,
            rollout_buffer_class=rollout_buffer_class,
            rollout_buffer_kwargs=rollout_buffer_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            device=device,
            seed=seed,
            _init_setup_model=False,
            supported_action_spaces=(spaces.Box,),
        )
        for name, value in (("batch_size", batch_size), ("gradient_chunk_size", gradient_chunk_size)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1):
                raise ValueError(f"{name} must be None or an integer >= 1, got {value!r}")
        if huber_delta is not None and not huber_delta > 0:
            raise ValueError(f"huber_delta must be None or > 0, got {huber_delta!r}")
        if not partition_coef >= 0:
            raise ValueError(f"partition_coef must be >= 0, got {partition_coef!r}")
        if isinstance(imitation_coef, (int, float)) and (
            not imitation_coef >= 0 or (expert is None) != (imitation_coef == 0)
        ):
            raise ValueError(
                f"imitation_coef must be > 0 with an expert and 0 without one, got {imitation_coef!r} "
                f"with expert {expert!r}"
            )
        if self.env is not None:
            buffer_size = self.env.num_envs * self.n_steps
            if normalize_advantage and min(buffer_size, batch_size or buffer_size) < 2:
                raise ValueError(
                    "advantage normalisation needs minibatches of at least 2 rows "
                    f"(n_steps={self.n_steps}, n_envs={self.env.num_envs}, batch_size={batch_size})"
                )
            if batch_size is not None and buffer_size % batch_size > 0:
                warnings.warn(
                    f"batch_size={batch_size} does not divide the rollout size n_steps * n_envs = {buffer_size}: "
                    f"the last minibatch of each epoch has {buffer_size % batch_size} rows",
                    stacklevel=2,
                )
        self.batch_size, self.n_epochs = batch_size, n_epochs  # type: ignore[assignment]
        self.clip_range, self.clip_range_vf, self.target_kl = clip_range, clip_range_vf, target_kl
        self.normalize_advantage, self.huber_delta = normalize_advantage, huber_delta
        self.critic_learning_rate, self.critic_max_grad_norm = critic_learning_rate, critic_max_grad_norm
        self.partition_coef, self.gradient_chunk_size = partition_coef, gradient_chunk_size
        self.expert, self.imitation_coef = expert, imitation_coef
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ setup
    def _setup_lr_schedule(self) -> None:
        """Both learning rates as SB3 schedules."""
        self.lr_schedule = FloatSchedule(self.learning_rate)
        self.critic_lr_schedule = FloatSchedule(self.critic_learning_rate)

    def _setup_model(self) -> None:
        # Deviation from OnPolicyAlgorithm._setup_model: the critic's schedule goes to the policy,
        # and the buffer is a TeamRolloutBuffer (models saved by 0.1.0 name SB3's RolloutBuffer).
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        if self.rollout_buffer_class in (None, RolloutBuffer):
            self.rollout_buffer_class = TeamRolloutBuffer
        if not issubclass(self.rollout_buffer_class, TeamRolloutBuffer):
            raise TypeError(f"rollout_buffer_class must subclass TeamRolloutBuffer, got {self.rollout_buffer_class}")
        self.rollout_buffer = self.rollout_buffer_class(
            self.n_steps,
            self.observation_space,
            self.action_space,
            device=self.device,  # type: ignore[arg-type]
            gamma=self.gamma,
            gae_lambda=self.gae_lambda,
            n_envs=self.n_envs,
            **self.rollout_buffer_kwargs,
        )
        if not (isinstance(self.policy_class, type) and issubclass(self.policy_class, MAPPOPolicy)):
            raise TypeError(f"HEPNPPO trains MAPPOPolicy subclasses, got {self.policy_class!r}")
        # Deviation: the observation layout comes from make_vec_env's VecEnv unless policy_kwargs give one
        if "layout" not in self.policy_kwargs and getattr(self.env, "layout", None) is not None:
            self.policy_kwargs = {**self.policy_kwargs, "layout": self.env.layout}
        normalizer = self.get_vec_normalize_env()
        if normalizer is not None and normalizer.norm_obs and self.policy_class.needs_raw_observations:
            raise ValueError(
                f"VecNormalize(norm_obs=True) scales each observation axis, which breaks "
                f"{self.policy_class.__name__}'s equivariance (and the team critic's row check); HEPNPPO normalises "
                "value targets itself (ValueNorm): drop VecNormalize or pass norm_obs=False"
            )
        self.policy = self.policy_class(  # type: ignore[assignment]
            self.observation_space,
            self.action_space,
            self.lr_schedule,
            critic_lr_schedule=self.critic_lr_schedule,
            **self.policy_kwargs,
        )
        self.policy = self.policy.to(self.device)
        # as PPO._setup_model: schedules for policy and value clipping (and the imitation weight)
        self.clip_range = FloatSchedule(self.clip_range)
        self.imitation_coef = FloatSchedule(self.imitation_coef)
        if self.clip_range_vf is not None:
            if isinstance(self.clip_range_vf, (float, int)):
                assert self.clip_range_vf > 0, "`clip_range_vf` must be positive, pass `None` to deactivate vf clipping"
            self.clip_range_vf = FloatSchedule(self.clip_range_vf)

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        # as BaseAlgorithm._init_callback; Deviation: the progress bar counts to the budget rounded
        # up to whole rollouts, which is what SB3 runs (its own bar counts past its total)
        if isinstance(callback, list):
            callback = CallbackList(callback)
        if not isinstance(callback, BaseCallback):
            callback = ConvertCallback(callback)
        if progress_bar:
            self._progress_bar = RolloutProgressBar()
            callback = CallbackList([callback, self._progress_bar])
        callback.init_callback(self)
        return callback

    @classmethod
    def load(
        cls,
        path: Any,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> HEPNPPO:  # type: ignore[override]
        """SB3's ``load``. Deviation: a model saved with an unbounded observation space (0.1.0) loads
        into an env whose space of the same shape now declares bounds (the env's space is kept)."""
        custom_objects = dict(custom_objects or {})
        space = getattr(env, "observation_space", None)
        if isinstance(space, spaces.Box) and "observation_space" not in custom_objects:
            saved = load_from_zip_file(path, load_data=True, custom_objects=custom_objects, device="cpu")[0]
            if hasattr(path, "seek"):
                path.seek(0)  # a file object: SB3's load reads it again
            old = saved.get("observation_space") if saved else None
            if (
                isinstance(old, spaces.Box)
                and (old.shape, old.dtype) == (space.shape, space.dtype)
                and np.all(np.isinf(old.low))
                and np.all(np.isinf(old.high))
            ):
                custom_objects["observation_space"] = space
        return super().load(path, env=env, device=device, custom_objects=custom_objects, **kwargs)

    def _excluded_save_params(self) -> list[str]:
        # Deviation: the progress bar of a running learn is not saved
        return [*super()._excluded_save_params(), "_progress_bar"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        # Deviation: the critic's optimizer is saved too
        return ["policy", "policy.optimizer", "policy.critic_optimizer"], []

    def _update_learning_rate(self, optimizers: list[th.optim.Optimizer] | th.optim.Optimizer | None = None) -> None:
        """Set both learning rates from their schedules and log them (``optimizers`` is ignored)."""
        progress = self._current_progress_remaining
        actor_lr, critic_lr = self.lr_schedule(progress), self.critic_lr_schedule(progress)
        for name, value in (
            ("learning_rate", actor_lr),
            ("actor_learning_rate", actor_lr),
            ("critic_learning_rate", critic_lr),
        ):
            self.logger.record(f"train/{name}", value)
        update_learning_rate(self.policy.optimizer, actor_lr)
        update_learning_rate(self.policy.critic_optimizer, critic_lr)

    # ------------------------------------------------------------------ teams
    def _team_size(self) -> int | None:
        """N if the policy wants whole teams (its :attr:`~sb3_hepn.policies.base.MAPPOPolicy.team_size`:
        a team critic, or an actor that decides for whole teams) and the rows hold whole teams, else ``None``."""
        team_size = self.policy.team_size
        return None if team_size is None or self.n_envs % team_size else team_size

    def _predict_values(self, obs: np.ndarray, team_size: int | None) -> np.ndarray:
        """De-normalised values of ``obs`` rows, in no-grad batches of bounded size."""
        chunk = whole_teams(self.gradient_chunk_size or 4096, team_size)
        values = []
        with th.inference_mode():
            for start in range(0, len(obs), chunk):
                batch = obs_as_tensor(obs[start : start + chunk], self.device)
                values.append(self.policy.predict_values(batch, team_size).flatten().cpu().numpy())  # type: ignore[arg-type]
        return np.concatenate(values)

    # ------------------------------------------------------------------ rollouts
    def collect_rollouts(
        self, env: VecEnv, callback: BaseCallback, rollout_buffer: TeamRolloutBuffer, n_rollout_steps: int
    ) -> bool:
        """SB3's rollout loop (``OnPolicyAlgorithm.collect_rollouts``) with the critic deferred.

        Deviation from SB3: at each step only the actor runs; the buffer computes every value
        after the loop (:meth:`~sb3_hepn.ppo.buffers.TeamRolloutBuffer.compute_values`), the
        same values in large batches.

        :param env: the training VecEnv
        :param callback: called at every step, and at the start and end of the rollout
        :param rollout_buffer: the buffer to fill
        :param n_rollout_steps: steps per env row
        :return: ``False`` if a callback stopped the rollout early
        """
        assert self._last_obs is not None, "No previous observation was provided"
        self.policy.set_training_mode(False)
        n_steps = 0
        rollout_buffer.reset()
        callback.on_rollout_start()
        no_values = th.zeros(env.num_envs)  # filled in after the loop
        while n_steps < n_rollout_steps:
            with th.inference_mode():
                actions, log_probs, gaussian = self.policy.sample_actions(obs_as_tensor(self._last_obs, self.device))
            actions = actions.cpu().numpy()
            clipped_actions = np.clip(actions, self.action_space.low, self.action_space.high)
            new_obs, rewards, dones, infos = env.step(clipped_actions)
            self.num_timesteps += env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return False
            self._update_info_buffer(infos, dones)
            for row in np.flatnonzero(dones):
                final = infos[row].get("terminal_observation")
                if final is not None and infos[row].get("TimeLimit.truncated", False):
                    rollout_buffer.add_truncation(row, final)
            # Deviation: the expert's commands at the observed rows go into the buffer with them
            expert_actions = None if self.expert is None else self.expert(self._last_obs)
            rollout_buffer.add(
                self._last_obs,
                actions,
                rewards,
                self._last_episode_starts,
                no_values,
                log_probs,
                expert_actions=expert_actions,
                # Deviation: a squashed action's Gaussian sample too, so training evaluates it exactly
                gaussian_actions=None if gaussian is None else gaussian.cpu().numpy(),
            )
            n_steps += 1
            self._last_obs = new_obs  # type: ignore[assignment]
            self._last_episode_starts = dones

        last_values = rollout_buffer.compute_values(self._predict_values, new_obs, self._team_size())
        rollout_buffer.compute_returns_and_advantage(last_values=last_values, dones=dones)
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    # ------------------------------------------------------------------ update
    def loss_weights(self) -> LossWeights:
        """Every weight of the loss at the current progress: the algorithm's (entropy, value,
        imitation, ``partition_coef``) and the policy's own auxiliary losses'."""
        imitation_coef = 0.0
        if self.expert is not None:
            imitation_coef = self.imitation_coef(self._current_progress_remaining)  # type: ignore[operator]
        auxiliary = {"partition_loss": self.partition_coef, **self.policy.auxiliary_loss_weights()}
        return LossWeights(self.ent_coef, self.vf_coef, imitation_coef, auxiliary)

    def chunk_losses(
        self,
        batch: TeamRolloutSamples,
        rows: slice,
        advantages: th.Tensor,
        weights: LossWeights,
        clip_range: float,
        clip_range_vf: float | None,
        team_size: int | None,
    ) -> dict[str, th.Tensor]:
        """The named losses of rows ``rows`` of a minibatch (:func:`~sb3_hepn.ppo.losses.mappo_losses`).

        :param batch: the minibatch
        :param rows: the chunk of its rows to evaluate
        :param advantages: the minibatch's (normalised) advantages
        :param weights: every weight of the loss (:meth:`loss_weights`)
        :param clip_range: PPO's clipping parameter
        :param clip_range_vf: value clipping in normalised units (``None``: none)
        :param team_size: the rows come in whole teams of this many agents (``None``: row by row)
        """
        chunk = batch.chunk(rows)
        if self.policy.action_squash is None:
            evaluation = self.policy.evaluate_actions_normalized(chunk.observations, chunk.actions, team_size)
        else:  # at the Gaussian samples the rollout drew, not at f^-1(a)
            evaluation = self.policy.evaluate_actions_normalized(
                chunk.observations, chunk.actions, team_size, gaussian_actions=chunk.gaussian_actions
            )
        # Deviation from PPO: old values are stored de-normalised (for GAE) and re-normalised here
        chunk = chunk._replace(
            returns=self.policy.normalize_values(chunk.returns),
            old_values=self.policy.normalize_values(chunk.old_values),
        )
        return mappo_losses(evaluation, chunk, advantages[rows], weights, clip_range, clip_range_vf, self.huber_delta)

    def train(self) -> None:
        """Update the policy on the current rollout::

            loss = policy_loss + ent_coef * entropy_loss + vf_coef * value_loss
                   + sum_k weight_k * auxiliary_loss_k      (partition, consistency, DAG; loss_weights())
                   + imitation_coef * imitation_loss        (with an expert)

        Actor and critic share no parameters, so one backward pass gives both networks their
        MAPPO gradients; each optimizer then steps once per minibatch.
        """
        self.policy.set_training_mode(True)
        self._update_learning_rate()
        clip_range = self.clip_range(self._current_progress_remaining)  # type: ignore[operator]
        clip_range_vf = None
        if self.clip_range_vf is not None:
            clip_range_vf = self.clip_range_vf(self._current_progress_remaining)  # type: ignore[operator]
        weights = self.loss_weights()

        buffer = self.rollout_buffer
        # Deviation from MAPPO: ValueNorm is updated once per update, not in every minibatch
        self.policy.update_value_norm(th.as_tensor(buffer.returns, device=self.device))
        team_size = self._team_size()
        # Deviation: with a team critic, minibatches and gradient chunks hold whole teams
        batch_size = whole_teams(self.batch_size or buffer.buffer_size * buffer.n_envs, team_size)
        actor_params, critic_params = self.policy.actor_parameters(), self.policy.critic_parameters()

        logs: dict[str, list[float]] = defaultdict(list)  # per minibatch
        continue_training = True
        for epoch in range(self.n_epochs):
            approx_kl_divs: list[float] = []
            for batch in buffer.get(batch_size, team_size):
                n_rows = len(batch.advantages)
                chunk = whole_teams(self.gradient_chunk_size or n_rows, team_size)
                advantages = batch.advantages
                if self.normalize_advantage and n_rows > 1:
                    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)

                # the minibatch's gradient, accumulated over chunks of rows (the same as in one piece)
                self.policy.optimizer.zero_grad()
                self.policy.critic_optimizer.zero_grad()
                stats: dict[str, float] = defaultdict(float)
                for start in range(0, n_rows, chunk):
                    weight = min(chunk, n_rows - start) / n_rows
                    losses = self.chunk_losses(
                        batch, slice(start, start + chunk), advantages, weights, clip_range, clip_range_vf, team_size
                    )
                    (losses["loss"] * weight).backward()
                    for name, value in losses.items():
                        stats[name] += weight * float(value.item())

                for name, value in stats.items():
                    logs[name].append(value)
                approx_kl_divs.append(stats["approx_kl"])
                if self.target_kl is not None and stats["approx_kl"] > 1.5 * self.target_kl:
                    continue_training = False
                    self.policy.optimizer.zero_grad()
                    self.policy.critic_optimizer.zero_grad()
                    if self.verbose >= 1:
                        print(f"Early stopping at step {epoch} due to reaching max kl: {stats['approx_kl']:.2f}")
                    break

                # Deviation: separate clipping, so the critic's large gradients never shrink the actor's
                if self.max_grad_norm is not None:
                    th.nn.utils.clip_grad_norm_(actor_params, self.max_grad_norm)
                if self.critic_max_grad_norm is not None:
                    th.nn.utils.clip_grad_norm_(critic_params, self.critic_max_grad_norm)
                self.policy.optimizer.step()
                self.policy.critic_optimizer.step()

            self._n_updates += 1
            if not continue_training:
                break
        self._log_update(logs, approx_kl_divs, clip_range, clip_range_vf)
        if self.expert is not None:
            self.logger.record("train/imitation_coef", weights.imitation_coef)

    def _log_update(
        self, logs: dict[str, list[float]], last_kls: list[float], clip_range: float, clip_range_vf: float | None
    ) -> None:
        """Log an update: each loss's mean over minibatches (``loss``: the last, ``approx_kl``:
        the last epoch's mean, as SB3 does), the state of the critic and the schedules, and for
        a policy with ``partition_diagnostics`` (HEPN) what its assignment learned, on at most
        :data:`DIAGNOSTIC_ROWS` rows of the rollout spread over the buffer (``train/partition/<name>``)."""
        for name, values in logs.items():
            value = {"loss": values[-1], "approx_kl": np.mean(last_kls)}.get(name, np.mean(values))
            self.logger.record(f"train/{name}", value)
        buffer = self.rollout_buffer
        diagnostics = getattr(self.policy, "partition_diagnostics", None)
        if diagnostics is not None:
            rows = buffer.observations.reshape(-1, buffer.observations.shape[-1])
            rows = rows[np.linspace(0, len(rows) - 1, min(len(rows), DIAGNOSTIC_ROWS)).round().astype(int)]
            with th.no_grad():
                for name, value in diagnostics(th.as_tensor(rows, device=self.device)).items():
                    self.logger.record(f"train/partition/{name}", value)
        self.logger.record(
            "train/explained_variance", explained_variance(buffer.values.flatten(), buffer.returns.flatten())
        )
        self.logger.record("train/std", th.exp(self.policy.log_std).mean().item())
        if self.policy.value_norm is not None:
            mean, std = self.policy.value_norm.mean_std()
            self.logger.record("train/value_norm_mean", mean)
            self.logger.record("train/value_norm_std", std)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/clip_range", clip_range)
        if clip_range_vf is not None:
            self.logger.record("train/clip_range_vf", clip_range_vf)

    def learn(
        self: SelfHEPNPPO,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "HEPNPPO",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfHEPNPPO:
        try:
            return super().learn(
                total_timesteps=total_timesteps,
                callback=callback,
                log_interval=log_interval,
                tb_log_name=tb_log_name,
                reset_num_timesteps=reset_num_timesteps,
                progress_bar=progress_bar,
            )
        finally:
            # Deviation: an interrupted learn (Ctrl-C, an exception) closes its progress bar too
            bar, self._progress_bar = getattr(self, "_progress_bar", None), None
            if bar is not None:
                bar.close()

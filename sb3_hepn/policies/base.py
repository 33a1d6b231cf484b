"""MAPPO policies with parameter sharing, as trained by :class:`~sb3_hepn.HEPNPPO`.

- :class:`MAPPOPolicy`: the base of every policy: a decentralised actor and a centralised
  critic that share nothing, an isotropic Gaussian, value normalisation, two optimizers;
- the MLP baseline, :class:`~sb3_hepn.policies.mlp.MAPPOMlpPolicy`, and ESP beside it, the same MLP
  with O(2) augmentation and a consistency loss, in :mod:`sb3_hepn.policies.mlp` and
  :mod:`sb3_hepn.policies.esp`.

The graph policies (HEPN and its graph baselines) build on :class:`MAPPOPolicy` in
:mod:`sb3_hepn.policies.graph`. Observation rows are flat vectors ``[actor (local) part | critic
(global) part]`` described by an :class:`envs.layout.ObservationLayout`, which every policy
needs in ``policy_kwargs`` (``policy_kwargs=dict(layout=venv.layout)``).
"""

from __future__ import annotations

import inspect
import warnings
from typing import Any, ClassVar, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import DiagGaussianDistribution, Distribution
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from envs.layout import ObservationLayout
from sb3_hepn.policies.distributions import RadialSquashedGaussian
from sb3_hepn.policies.value_norm import ValueNorm

__all__ = ["ACTION_SQUASHES", "MAPPOPolicy", "PolicyEvaluation", "outputs_and_losses"]

#: the values of ``MAPPOPolicy(action_squash=...)`` besides ``None``
ACTION_SQUASHES = ("radial_tanh",)

#: auxiliary losses of one forward pass by name: unweighted scalars, each a mean over the rows
AuxiliaryLosses = dict[str, th.Tensor]


class PolicyEvaluation(NamedTuple):
    """What one training forward pass of :meth:`MAPPOPolicy.evaluate_actions_normalized` gives the loss."""

    values: th.Tensor  #: ``(B, 1)`` the critic's normalised values
    log_prob: th.Tensor  #: ``(B,)`` log-likelihoods of the actions
    entropy: th.Tensor | None  #: ``(B,)`` entropies (``None``: not available in closed form)
    #: ``(B, action_dim)`` the deterministic actions, the imitation term's input: the Gaussian means
    #: (squashed, ``f(mean)``, with ``action_squash``)
    mean_actions: th.Tensor
    auxiliary_losses: AuxiliaryLosses  #: unweighted; the trainer weights each by name


def outputs_and_losses(module: nn.Module, *args: Any, **kwargs: Any) -> tuple[th.Tensor, AuxiliaryLosses]:
    """``module``'s output and auxiliary losses: ``module.forward_with_losses(...)`` where the
    module has one, else ``(module(...), {})``."""
    forward_with_losses = getattr(module, "forward_with_losses", None)
    if forward_with_losses is None:
        return module(*args, **kwargs), {}
    return forward_with_losses(*args, **kwargs)


def merge_losses(*parts: AuxiliaryLosses) -> AuxiliaryLosses:
    """Auxiliary losses of several modules, summed by name (an actor's and a critic's partition loss)."""
    merged: AuxiliaryLosses = {}
    for losses in parts:
        for name, loss in losses.items():
            merged[name] = loss if name not in merged else merged[name] + loss
    return merged


def local_rows(observation: Any, size: int) -> np.ndarray:
    """``observation`` as float32 local rows of ``size`` columns, ``(N, size)`` or ``(size,)``
    (what ``predict_local`` takes), or a one-line ``ValueError``."""
    rows = np.asarray(observation, dtype=np.float32)
    if rows.shape[-1:] != (size,) or rows.ndim not in (1, 2):
        raise ValueError(f"observation: expected local rows of shape (N, {size}) or ({size},), got {rows.shape}")
    return rows


def subclass_arguments(policy: nn.Module, base: type, data: dict[str, Any]) -> dict[str, Any]:
    """``data`` plus the constructor arguments of ``policy``'s classes below ``base``, which each
    subclass stores as attributes of the same name (what ``_get_constructor_parameters`` saves).

    :param policy: the policy
    :param base: the class whose own arguments ``data`` already holds
    :param data: the arguments so far (not overwritten)
    """
    for cls in type(policy).__mro__:
        if cls is base or not issubclass(cls, base) or "__init__" not in vars(cls):
            continue
        for name, p in inspect.signature(cls.__init__).parameters.items():
            if p.kind is p.POSITIONAL_OR_KEYWORD and name not in data and name != "self":
                data[name] = getattr(policy, name)
    return data


class MAPPOPolicy(ActorCriticPolicy):
    """Base policy for MAPPO: a decentralised actor, a centralised critic, nothing shared.

    **Contract for subclasses.**

    - :meth:`_build_actor_critic` returns ``(actor, critic)``: ``actor(local (B, layout.actor.size))
      -> (B, act_dim)`` means of the Gaussian policy, ``critic(global (B, layout.critic.size))
      -> (B, 1)`` values in **normalised** units. The actor is fed ``obs[:, layout.actor_slice]``
      only, the critic ``obs[:, layout.critic_slice]`` only (the actor's slice when
      ``layout.critic`` is ``None``). They share no parameter, and every parameter belongs to
      one of them (checked; the base class adds ``log_std``).
    - It runs inside ``MAPPOPolicy.__init__``: a subclass stores its constructor arguments as
      attributes **of the same name** before calling ``super().__init__()``;
      :meth:`_get_constructor_parameters` collects them from the subclasses' signatures, so
      that ``HEPNPPO.load`` rebuilds the policy.
    - **Auxiliary losses.** The actor and/or the critic may define
      ``forward_with_losses(part, ...) -> (output, {name: loss})`` beside ``forward``: each loss
      an *unweighted* scalar, a **mean over the batch rows** (so that gradient chunking stays
      exact). :meth:`evaluate_actions_normalized` returns them in its
      :class:`PolicyEvaluation`; the trainer weights each by name (``LossWeights`` of
      :mod:`sb3_hepn.ppo.losses`). A policy names the weights of its own losses in
      :meth:`auxiliary_loss_weights`; a module may skip a loss whose weight is 0, or when
      gradients are disabled (rollouts).

    **Distribution.** A Gaussian with a state-independent, *isotropic* standard deviation: one
    ``log_std`` of shape ``(1,)`` for all action axes, so that the distribution is equivariant,
    ``pi(Q a | Q s) = pi(a | s)``, whenever the mean is. The sampled actions are not bounded:
    the trainer and :meth:`predict` clip them to the action box per axis, which is not
    equivariant. ``action_squash="radial_tanh"`` bounds them equivariantly instead:
    ``a = v tanh(|u| / v) u / |u|`` of the Gaussian sample ``u``, with ``v`` the radius of the
    action box (:class:`~sb3_hepn.policies.distributions.RadialSquashedGaussian`, exact
    log-probabilities, no closed-form entropy); every action then lies in the disc of radius
    ``v``, which the box clipping leaves unchanged, and the deterministic action is ``f(mean)``.

    **Values.** :meth:`forward`, :meth:`predict_values` and :meth:`evaluate_actions` return
    de-normalised values (reward units), which GAE and bootstrapping need;
    :meth:`evaluate_actions_normalized` returns the critic's normalised output.

    **Optimizers.** ``self.optimizer`` updates the actor and ``log_std`` (``lr_schedule``),
    ``self.critic_optimizer`` the critic (``critic_lr_schedule``).

    :param observation_space: a 1-D ``Box`` of length ``layout.size``
    :param action_space: a 1-D ``Box``
    :param lr_schedule: learning-rate schedule of the actor (and ``log_std``)
    :param layout: where the actor's and the critic's parts sit in an observation row
        (required; e.g. ``venv.layout`` from :func:`sb3_hepn.make_vec_env`)
    :param critic_lr_schedule: learning-rate schedule of the critic (default: ``lr_schedule``)
    :param log_std_init: initial value of the shared log standard deviation
    :param use_value_norm: normalise value targets with a running :class:`ValueNorm`
    :param action_squash: ``None`` (default): the Gaussian's samples, clipped to the box by
        their users; ``"radial_tanh"``: squash their norm into the disc of radius ``v``
        (needs a box ``[-v, v]^n``, equal bounds on every axis; not for policies that sample
        their own actions, such as GCS)
    :param use_sde: leave it unset: gSDE is not supported, and only SB3's own algorithms pass it
        (``stable_baselines3.PPO`` cannot train or load these policies; ``HEPNPPO`` can)
    :param optimizer_class: optimizer of both the actor and the critic
    :param optimizer_kwargs: its keyword arguments except the learning rate (default for
        Adam: ``eps=1e-8, weight_decay=0``, MAPPO's settings)
    :param normalize_images: unused (observations are flat vectors); kept for SB3's API
    """

    #: observations must reach the policy unscaled (VecNormalize would break its symmetry)
    needs_raw_observations: ClassVar[bool] = False

    actor: nn.Module
    critic: nn.Module
    log_std: nn.Parameter
    value_norm: ValueNorm | None
    critic_optimizer: th.optim.Optimizer

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        layout: ObservationLayout | None = None,
        critic_lr_schedule: Schedule | None = None,
        log_std_init: float = -0.5,
        use_value_norm: bool = True,
        action_squash: str | None = None,
        use_sde: bool | None = None,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
    ) -> None:
        if use_sde is not None:  # SB3's PPO/A2C build their policies with use_sde=...; HEPNPPO never does
            raise TypeError(
                f"{type(self).__name__} is a MAPPO policy for sb3_hepn.HEPNPPO (two optimizers, ValueNorm, a team "
                "critic): train and load it with HEPNPPO (HEPNPPO.load), not with stable_baselines3.PPO or A2C"
            )
        self._check_spaces_and_layout(observation_space, action_space, layout)
        squash_radius = self._check_action_squash(action_squash, action_space)
        if optimizer_kwargs is None:
            optimizer_kwargs = {"eps": 1e-8, "weight_decay": 0.0} if optimizer_class is th.optim.Adam else {}
        # Deviation from ActorCriticPolicy: its __init__ builds an MLP extractor that we do not
        # want, so initialise as a BasePolicy and set its attributes here.
        BasePolicy.__init__(
            self,
            observation_space,
            action_space,
            features_extractor_class=FlattenExtractor,
            features_extractor_kwargs=None,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=False,
            normalize_images=normalize_images,
        )
        assert layout is not None  # checked above
        self.layout = layout
        self._actor_slice = layout.actor_slice
        self._critic_slice = layout.actor_slice if layout.critic is None else layout.critic_slice
        self.log_std_init = float(log_std_init)
        self.use_value_norm = bool(use_value_norm)
        self.action_squash = action_squash
        self.critic_lr_schedule = lr_schedule if critic_lr_schedule is None else critic_lr_schedule

        self.share_features_extractor = True
        self.features_extractor = self.make_features_extractor()
        self.features_dim = self.features_extractor.features_dim
        self.pi_features_extractor = self.vf_features_extractor = self.features_extractor
        self.use_sde = False
        self.dist_kwargs = None
        self.action_dim = int(np.prod(action_space.shape))
        self.action_dist: DiagGaussianDistribution = (
            DiagGaussianDistribution(self.action_dim)
            if squash_radius is None
            else RadialSquashedGaussian(self.action_dim, squash_radius)
        )
        self._build(lr_schedule)

    # ------------------------------------------------------------------ construction
    @staticmethod
    def _check_spaces_and_layout(
        observation_space: spaces.Space, action_space: spaces.Space, layout: ObservationLayout | None
    ) -> None:
        if layout is None:
            raise ValueError(
                "MAPPOPolicy needs the observation layout: pass policy_kwargs=dict(layout=venv.layout) "
                "(the layout of sb3_hepn.make_vec_env's VecEnv)"
            )
        if not isinstance(layout, ObservationLayout):
            raise ValueError(f"layout must be an envs.layout.ObservationLayout, got {type(layout).__name__}")
        if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
            raise ValueError(f"MAPPOPolicy needs a 1-D Box observation space, got {observation_space}")
        if observation_space.shape[0] != layout.size:
            raise ValueError(
                f"the layout describes rows of length {layout.size} "
                f"(actor {layout.actor.size} + critic {0 if layout.critic is None else layout.critic.size}), "
                f"but the observation space has shape {observation_space.shape}"
            )
        if not isinstance(action_space, spaces.Box) or len(action_space.shape) != 1:
            raise ValueError(f"MAPPOPolicy needs a 1-D Box action space, got {action_space}")

    #: the methods through which every action of a policy is drawn; a subclass that overrides
    #: one of them samples its own actions, and ``action_squash`` is refused for it
    _ACTION_PATHS: ClassVar[tuple[str, ...]] = (
        "actions_and_log_prob",
        "sample_actions",
        "evaluate_actions_normalized",
        "predict_local",
        "_predict",
        "_distribution",
        "get_distribution",
    )

    @classmethod
    def _check_action_squash(cls, action_squash: str | None, action_space: spaces.Space) -> float | None:
        """The squash radius ``v`` of ``action_squash`` (``None`` without a squash).

        :raises ValueError: an unknown squash, a box that is not ``[-v, v]^n``, or a policy
            class that draws its actions by its own paths
        """
        if action_squash is None:
            return None
        if action_squash not in ACTION_SQUASHES:
            raise ValueError(f"action_squash must be None or one of {ACTION_SQUASHES}, got {action_squash!r}")
        own = [name for name in cls._ACTION_PATHS if getattr(cls, name) is not getattr(MAPPOPolicy, name)]
        if own:
            paths = ", ".join(own)
            raise ValueError(f"action_squash: {cls.__name__} draws its actions itself ({paths}); not supported")
        assert isinstance(action_space, spaces.Box)  # checked before
        high = np.asarray(action_space.high, dtype=np.float64)
        low = np.asarray(action_space.low, dtype=np.float64)
        radius = float(high.flat[0]) if high.size else 0.0
        if not (np.all(np.isfinite(high)) and np.all(high == radius) and np.all(low == -high) and radius > 0):
            raise ValueError(
                f"action_squash={action_squash!r} needs an action box [-v, v]^n with one v > 0 on every axis, "
                f"got low={low.tolist()}, high={high.tolist()}"
            )
        return radius

    def _build_actor_critic(self) -> tuple[nn.Module, nn.Module]:
        """Create ``(actor, critic)`` (see the class docstring) from ``self.layout`` and
        ``self.action_dim``; initialise their weights here."""
        raise NotImplementedError

    def _build(self, lr_schedule: Schedule) -> None:
        """Create the networks, ``log_std``, the value normaliser and both optimizers
        (initial learning rates ``lr_schedule(1)`` and ``critic_lr_schedule(1)``)."""
        actor, critic = self._build_actor_critic()
        if not isinstance(actor, nn.Module) or not isinstance(critic, nn.Module):
            raise TypeError("_build_actor_critic must return two nn.Module instances (actor, critic)")
        self.actor = actor
        self.critic = critic
        self._actor_traces = {}
        self.log_std = nn.Parameter(th.full((1,), self.log_std_init), requires_grad=True)
        self.value_norm = ValueNorm() if self.use_value_norm else None
        self._check_parameter_split()
        self.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.actor_parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )
        self.critic_optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.critic_parameters(), lr=self.critic_lr_schedule(1), **self.optimizer_kwargs
        )

    def _check_parameter_split(self) -> None:
        actor_ids = {id(p) for p in self.actor_parameters()}
        critic_ids = {id(p) for p in self.critic_parameters()}
        if actor_ids & critic_ids:
            raise ValueError("the actor and the critic share parameters; MAPPOPolicy needs separate networks")
        stray = [name for name, p in self.named_parameters() if id(p) not in actor_ids | critic_ids]
        if stray:
            raise ValueError(f"parameters outside the actor and the critic would never be trained: {stray}")

    def actor_parameters(self) -> list[nn.Parameter]:
        """Parameters updated by ``self.optimizer``: the actor's and ``log_std``."""
        return [*self.actor.parameters(), self.log_std]

    def critic_parameters(self) -> list[nn.Parameter]:
        """Parameters updated by ``self.critic_optimizer``: the critic's."""
        return list(self.critic.parameters())

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = BasePolicy._get_constructor_parameters(self)
        data.update(
            lr_schedule=self._dummy_schedule,  # not needed to load the policy alone
            critic_lr_schedule=self._dummy_schedule,
            layout=self.layout,
            log_std_init=self.log_std_init,
            use_value_norm=self.use_value_norm,
            action_squash=self.action_squash,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
        )
        return subclass_arguments(self, MAPPOPolicy, data)

    # ------------------------------------------------------------------ value normalisation
    def normalize_values(self, values: th.Tensor) -> th.Tensor:
        """Reward units -> the critic's normalised units (identity without value norm)."""
        return values if self.value_norm is None else self.value_norm.normalize(values)

    def denormalize_values(self, values: th.Tensor) -> th.Tensor:
        """The critic's normalised units -> reward units (identity without value norm)."""
        return values if self.value_norm is None else self.value_norm.denormalize(values)

    def update_value_norm(self, returns: th.Tensor) -> None:
        """Fold value targets into the running statistics (no-op without value norm)."""
        if self.value_norm is not None:
            self.value_norm.update(returns)

    # ------------------------------------------------------------------ networks
    #: gradient-free actor calls (rollouts, ``predict``) run a TorchScript trace of the actor, one
    #: per input shape: the same operations on the live parameters with half the per-call overhead
    #: (measured: benchmarks/README.md). A subclass enables it where its actor's forward has no
    #: branch on tensor values (tracing would freeze such a branch)
    trace_inference: ClassVar[bool] = False

    def _traced_actor(self, part: th.Tensor) -> th.Tensor:
        """``self.actor(part)`` without gradients, through a trace cached by shape, dtype and device."""
        key = (tuple(part.shape), part.dtype, part.device)
        traced = self._actor_traces.get(key)
        if traced is None:
            with warnings.catch_warnings():  # a trace's own advice; the equivalence is tested
                warnings.simplefilter("ignore", th.jit.TracerWarning)
                warnings.filterwarnings("ignore", r".*torch\.jit\.trace", DeprecationWarning)
                traced = self._actor_traces[key] = th.jit.trace(self.actor, part, check_trace=False)
        return traced(part)

    def _apply(self, fn, *args, **kwargs):
        self._actor_traces = {}  # traces hold the tensors they were built with: rebuild after .to()
        return super()._apply(fn, *args, **kwargs)

    def __getstate__(self) -> dict[str, Any]:
        # traces are a cache: not pickled
        return {**super().__getstate__(), "_actor_traces": {}}

    def __setstate__(self, state: dict[str, Any]) -> None:
        state.pop("last_mean_actions", None)  # kept on the policy by 0.1.0
        state.setdefault("action_squash", None)  # pickled before the option existed
        super().__setstate__(state)

    def _features(self, obs: PyTorchObs) -> th.Tensor:
        return self.extract_features(obs, self.features_extractor)  # type: ignore[return-value]

    def _mean_actions(self, features: th.Tensor) -> th.Tensor:
        part = features[:, self._actor_slice]
        if self.trace_inference and not th.is_grad_enabled():
            mean = self._traced_actor(part)
        else:
            mean = self.actor(part)
        if mean.shape != (features.shape[0], self.action_dim):
            raise ValueError(f"the actor must return (B, {self.action_dim}) means, got {tuple(mean.shape)}")
        return mean

    @property
    def critic_team_size(self) -> int | None:
        """Agents per team state if the critic can evaluate whole teams at once (a
        :class:`~sb3_hepn.policies.team_critic.TeamCritic`), else ``None``."""
        return getattr(self.critic, "team_size", None)

    @property
    def team_size(self) -> int | None:
        """Agents per team state if the policy wants its rows in whole teams (row ``k * N + a``:
        agent ``a`` of team state ``k``), in rollouts and in every training minibatch, else ``None``.
        Default: :attr:`critic_team_size`; a policy whose actor decides for whole teams (GCS)
        returns its N."""
        return self.critic_team_size

    def _normalized_values(self, features: th.Tensor, team_size: int | None = None) -> th.Tensor:
        return self._normalized_values_and_losses(features, team_size)[0]

    def _normalized_values_and_losses(
        self, features: th.Tensor, team_size: int | None = None
    ) -> tuple[th.Tensor, AuxiliaryLosses]:
        part = features[:, self._critic_slice]
        if team_size is None:
            values, losses = outputs_and_losses(self.critic, part)
        elif self.critic_team_size is None:
            raise ValueError(f"team_size={team_size}: the critic of {type(self).__name__} evaluates rows one by one")
        else:
            values, losses = outputs_and_losses(self.critic, part, team_size=team_size)
        if values.shape != (features.shape[0], 1):
            raise ValueError(f"the critic must return (B, 1) values, got {tuple(values.shape)}")
        return values, losses

    def _distribution(self, mean_actions: th.Tensor) -> DiagGaussianDistribution:
        # log_std has shape (1,): it broadcasts over every action axis (isotropic std)
        return self.action_dist.proba_distribution(mean_actions, self.log_std)

    def squash_actions(self, mean_actions: th.Tensor) -> th.Tensor:
        """The deterministic actions of the actor's outputs: ``mean_actions`` itself, or
        their squash ``f(mean)`` with ``action_squash`` (what the exported actor computes)."""
        if isinstance(self.action_dist, RadialSquashedGaussian):
            return self.action_dist.squash(mean_actions)
        return mean_actions

    def auxiliary_loss_weights(self) -> dict[str, float]:
        """The weights of the auxiliary losses that this policy's own arguments set, by name
        (e.g. ESP's ``consistency_coef``); the trainer adds its own (``partition_coef``)."""
        return {}

    # ------------------------------------------------------------------ SB3 entry points
    def forward(self, obs: th.Tensor, deterministic: bool = False) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """Actions (the deterministic one if ``deterministic``), de-normalised values and log-probabilities of
        observation rows ``obs`` (SB3's rollout entry point)."""
        actions, log_prob = self.actions_and_log_prob(obs, deterministic)
        return actions, self.predict_values(obs), log_prob

    def actions_and_log_prob(self, obs: th.Tensor, deterministic: bool = False) -> tuple[th.Tensor, th.Tensor]:
        """Actions (the deterministic one if ``deterministic``) and their log-probabilities, from the actor
        alone (rollouts defer the critic)."""
        if self.action_squash is not None:
            actions, log_prob, _ = self.sample_actions(obs, deterministic)
            return actions, log_prob
        distribution = self.get_distribution(obs)
        actions = distribution.get_actions(deterministic=deterministic)
        log_prob = distribution.log_prob(actions)
        return actions.reshape((-1, *self.action_space.shape)), log_prob  # type: ignore[misc]

    def sample_actions(
        self, obs: th.Tensor, deterministic: bool = False
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
        """:meth:`actions_and_log_prob`, and with ``action_squash`` the pre-squash Gaussian sample ``u``
        of each action, at which its log-probability is exact (``None`` without a squash). The rollout
        buffer keeps ``u``, so that training evaluates the same ``u`` instead of ``f^{-1}(a)``, which
        float rounding cannot recover once ``tanh`` saturates."""
        if self.action_squash is None:
            return (*self.actions_and_log_prob(obs, deterministic), None)
        distribution = self.get_distribution(obs)
        actions = distribution.get_actions(deterministic=deterministic)
        gaussian_actions = distribution.gaussian_actions  # the draw just above
        log_prob = distribution.log_prob(actions, gaussian_actions)
        shape = (-1, *self.action_space.shape)
        return actions.reshape(shape), log_prob, gaussian_actions.reshape(shape)  # type: ignore[misc]

    def evaluate_actions_normalized(
        self,
        obs: PyTorchObs,
        actions: th.Tensor,
        team_size: int | None = None,
        gaussian_actions: th.Tensor | None = None,
    ) -> PolicyEvaluation:
        """Like :meth:`evaluate_actions`, with the critic's *normalised* values, the action means
        and the auxiliary losses of this forward pass: everything the trainer's loss reads.

        :param obs: observation rows
        :param actions: actions to evaluate
        :param team_size: the rows come in whole teams of this many agents (row ``k * N + a``
            is agent ``a`` of team state ``k``), so a team critic evaluates one graph per team
            (see :attr:`critic_team_size`); ``None``: row by row
        :param gaussian_actions: with ``action_squash``, the pre-squash ``u`` of each action
            (:meth:`sample_actions`): the log-probability is evaluated there exactly; ``None``:
            at ``u = f^{-1}(a)``
        """
        features = self._features(obs)
        mean_actions, actor_losses = outputs_and_losses(self.actor, features[:, self._actor_slice])
        if mean_actions.shape != (features.shape[0], self.action_dim):
            raise ValueError(f"the actor must return (B, {self.action_dim}) means, got {tuple(mean_actions.shape)}")
        values, critic_losses = self._normalized_values_and_losses(features, team_size)
        distribution = self._distribution(mean_actions)
        if gaussian_actions is not None and self.action_squash is not None:
            log_prob = distribution.log_prob(actions, gaussian_actions)
        else:
            log_prob = distribution.log_prob(actions)
        return PolicyEvaluation(
            values,
            log_prob,
            distribution.entropy(),
            self.squash_actions(mean_actions),
            merge_losses(actor_losses, critic_losses),
        )

    def evaluate_actions(self, obs: PyTorchObs, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
        """De-normalised values, log-likelihoods and entropies of ``actions`` for observation rows ``obs``."""
        evaluation = self.evaluate_actions_normalized(obs, actions)
        return self.denormalize_values(evaluation.values), evaluation.log_prob, evaluation.entropy

    def predict_local(
        self, observation: np.ndarray | dict[str, np.ndarray], deterministic: bool = True
    ) -> np.ndarray | dict[str, np.ndarray]:
        """Actions from local observations alone: decentralised execution, without the critic's part.

        The observations are the actor parts of the rows, i.e. what a plain (unwrapped) env's
        ``reset`` and ``step`` return: ``(N, layout.actor.size)`` rows, one ``(layout.actor.size,)``
        row, or a PettingZoo dict ``{agent: row}``. The actions are clipped to the action space,
        as :meth:`predict` clips them.

        :param observation: local observations
        :param deterministic: the deterministic action (default; the mean, or its squash) or a sample
        :return: the actions, in the same structure (a dict keyed like ``observation``)
        """
        if isinstance(observation, dict):
            agents = list(observation)
            actions = self.predict_local(np.stack([observation[a] for a in agents]), deterministic)
            return dict(zip(agents, actions))
        rows = local_rows(observation, self.layout.actor.size)
        size = self.layout.actor.size
        self.set_training_mode(False)
        with th.no_grad():
            mean = self.actor(th.as_tensor(rows.reshape(-1, size), device=self.device))
            actions = self._distribution(mean).get_actions(deterministic=deterministic).cpu().numpy()
        actions = np.clip(actions, self.action_space.low, self.action_space.high)
        return actions.reshape(*rows.shape[:-1], self.action_dim)

    def get_distribution(self, obs: PyTorchObs) -> Distribution:
        """The action distribution of observation rows ``obs`` (reads their actor part only)."""
        return self._distribution(self._mean_actions(self._features(obs)))

    def predict_values(self, obs: PyTorchObs, team_size: int | None = None) -> th.Tensor:
        """De-normalised values (reads the critic's part of ``obs`` only).

        :param obs: observation rows
        :param team_size: as in :meth:`evaluate_actions_normalized`
        """
        return self.denormalize_values(self._normalized_values(self._features(obs), team_size))

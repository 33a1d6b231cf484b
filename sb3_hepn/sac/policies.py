"""The policies of :class:`~sb3_hepn.sac.HEPNSAC`: a decentralised actor, twin centralised Q critics, their targets.

- :class:`TeamActor`: the actor of every policy: a mean network on the actor part of each row
  and one shared log standard deviation, squashed radially (:class:`RadialSquashedGaussian`);
- :class:`TeamSACPolicy`: the base: actor, critic, target critic and their optimizers, as SB3's
  ``SACPolicy``;
- :class:`HEPNSACPolicy` (graph actor, HEPN or EGNN, and graph Q critics), :class:`EGNNSACPolicy`
  (the same with ``network="egnn"``) and :class:`MlpSACPolicy` (the MLP baseline);
- :data:`POLICY_ALIASES`: ``HEPNSAC("<alias>", env)``.

**Action units.** As in SB3's SAC, the actor and the critics work in SB3's scaled action space
(``policy.scale_action``: ``a / v`` for the box ``[-v, v]^n``), where the replay buffer keeps the
actions: the actor's actions lie in the unit disc (radius 1) and ``predict`` multiplies them by
``v`` (``squash_output=True``), so the executed commands lie in the disc of radius ``v = v_max``,
the action box's bound. A scalar factor commutes with every orthogonal map, so the symmetry of the
distribution holds in both units; log-probabilities differ by the constant ``n log v``.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import create_mlp, get_actor_critic_arch
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.sac.policies import LOG_STD_MAX, LOG_STD_MIN
from torch import Tensor, nn

from envs.layout import ObservationLayout
from sb3_hepn.nn.heads import EGNNHead, HEPNHead
from sb3_hepn.nn.hepn import check_readout
from sb3_hepn.nn.hierarchy import check_partition_arguments
from sb3_hepn.policies.base import AuxiliaryLosses, local_rows, outputs_and_losses, subclass_arguments
from sb3_hepn.policies.distributions import RadialSquashedGaussian
from sb3_hepn.policies.graph import hepn_arguments
from sb3_hepn.policies.team_critic import team_size_of
from sb3_hepn.sac.critics import Q_FORMS, ActionEGNNHead, ActionGraphQ, ActionHEPNHead, MlpQ, NormQ, TwinQCritic

__all__ = [
    "NETWORKS",
    "POLICY_ALIASES",
    "EGNNSACPolicy",
    "HEPNSACPolicy",
    "MlpSACPolicy",
    "TeamActor",
    "TeamSACPolicy",
    "radial_box_radius",
]

#: the values of ``HEPNSACPolicy(network=...)``
NETWORKS = ("hepn", "egnn")


def radial_box_radius(action_space: spaces.Space) -> float:
    """``v`` of an action box ``[-v, v]^n`` with one ``v > 0`` on every axis.

    :raises ValueError: any other space (the radial squash needs equal bounds)
    """
    if not isinstance(action_space, spaces.Box) or len(action_space.shape) != 1:
        raise ValueError(f"HEPNSAC's policies need a 1-D Box action space, got {action_space}")
    high = np.asarray(action_space.high, dtype=np.float64)
    low = np.asarray(action_space.low, dtype=np.float64)
    radius = float(high.flat[0]) if high.size else 0.0
    if not (np.all(np.isfinite(high)) and np.all(high == radius) and np.all(low == -high) and radius > 0):
        raise ValueError(
            "the radial tanh squash needs an action box [-v, v]^n with one v > 0 on every axis, "
            f"got low={low.tolist()}, high={high.tolist()}"
        )
    return radius


class TeamActor(BasePolicy):
    """The actor: ``u ~ N(mean(o), sigma^2 I)``, ``a = f(u) = tanh(|u|) u / |u|`` in the unit disc.

    ``mean(o)`` is ``mean_net`` on the actor part of each row (a graph head: equivariant); the
    standard deviation ``sigma = exp(log_std)`` is one state-independent parameter shared by every
    axis (clamped to SB3's ``[LOG_STD_MIN, LOG_STD_MAX]``), so that ``pi(Q a | Q o) = pi(a | o)``
    for every orthogonal ``Q`` wherever the mean is equivariant. Log-probabilities are exact
    (:class:`~sb3_hepn.policies.distributions.RadialSquashedGaussian`: the Gaussian's minus the
    exact log-determinant of the radial tanh).

    Deviation from SB3's SAC ``Actor``: no features extractor (rows are read by slice, in their
    own dtype), one shared ``log_std`` in place of a per-axis state-dependent one, and the
    radial squash in place of SB3's per-axis tanh.

    :param observation_space: the observation space
    :param action_space: the action space (the box ``[-v, v]^n``; the actor works in SB3's scaled units)
    :param mean_net: ``(B, actor part) -> (B, n)`` means, optionally with ``forward_with_losses``
    :param actor_slice: where the actor part sits in a row
    :param log_std_init: initial ``log_std``
    """

    action_dist: RadialSquashedGaussian

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        mean_net: nn.Module,
        actor_slice: slice,
        log_std_init: float = 0.0,
    ) -> None:
        super().__init__(observation_space, action_space, squash_output=True)
        self.mean_net, self.actor_slice = mean_net, actor_slice
        self.action_dim = get_action_dim(action_space)
        self.log_std = nn.Parameter(th.full((1,), float(log_std_init)), requires_grad=True)
        self.action_dist = RadialSquashedGaussian(self.action_dim, 1.0)

    def mean_actions_and_losses(self, obs: Tensor) -> tuple[Tensor, AuxiliaryLosses]:
        """``(B, n)`` Gaussian means of observation rows ``obs`` and the mean network's auxiliary losses."""
        mean, losses = outputs_and_losses(self.mean_net, obs[:, self.actor_slice])
        if mean.shape != (obs.shape[0], self.action_dim):
            raise ValueError(f"the mean network must return (B, {self.action_dim}) means, got {tuple(mean.shape)}")
        return mean, losses

    def clamped_log_std(self) -> Tensor:
        """``(1,)`` the shared log standard deviation, clamped as SB3's SAC clamps its own."""
        return th.clamp(self.log_std, LOG_STD_MIN, LOG_STD_MAX)

    def distribution(self, mean_actions: Tensor) -> RadialSquashedGaussian:
        """The action distribution of Gaussian means ``(B, n)``."""
        return self.action_dist.proba_distribution(mean_actions, self.clamped_log_std())

    def get_distribution(self, obs: PyTorchObs) -> RadialSquashedGaussian:
        """The action distribution of observation rows ``obs``."""
        return self.distribution(self.mean_actions_and_losses(obs)[0])  # type: ignore[arg-type]

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> Tensor:
        """Actions in the unit disc: a sample, or ``f(mean)`` if ``deterministic``."""
        return self.get_distribution(obs).get_actions(deterministic=deterministic)

    def action_log_prob_and_losses(self, obs: Tensor) -> tuple[Tensor, Tensor, AuxiliaryLosses]:
        """Reparametrised actions ``(B, n)``, their log-probabilities ``(B,)`` (from the exact
        pre-squash sample) and the mean network's auxiliary losses."""
        mean, losses = self.mean_actions_and_losses(obs)
        actions, log_prob = self.action_dist.log_prob_from_params(mean, self.clamped_log_std())
        return actions, log_prob, losses

    def action_log_prob(self, obs: PyTorchObs) -> tuple[Tensor, Tensor]:
        """SB3's ``Actor.action_log_prob``: reparametrised actions and their log-probabilities."""
        actions, log_prob, _ = self.action_log_prob_and_losses(obs)  # type: ignore[arg-type]
        return actions, log_prob

    def log_prob(self, obs: PyTorchObs, actions: Tensor) -> Tensor:
        """``(B,)`` log-probabilities of given actions (in the unit disc; inverted, clamped at the bound)."""
        return self.get_distribution(obs).log_prob(actions)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> Tensor:
        return self(observation, deterministic)


class TeamSACPolicy(BasePolicy):
    """Base of HEPNSAC's policies: SB3's ``SACPolicy`` for parameter-sharing teams.

    ``actor`` (:class:`TeamActor`, ``actor.optimizer``), ``critic`` and ``critic_target``
    (:class:`~sb3_hepn.sac.critics.TwinQCritic` of ``n_critics`` Q networks; ``critic.optimizer``),
    as SB3's ``SACPolicy`` builds them: the target starts as a copy of the critic and stays in
    eval mode; actor and critics share nothing.

    **Contract for subclasses.** Implement :meth:`_mean_network` (the actor's mean network on the
    actor part) and :meth:`_q_network` (one Q network on the critic part and the actions, see
    :mod:`sb3_hepn.sac.critics`); store constructor arguments as attributes of the same name before
    calling ``super().__init__()``, so that :meth:`_get_constructor_parameters` collects them
    (``HEPNSAC.load`` rebuilds the policy from them).

    :param observation_space: a 1-D ``Box`` of length ``layout.size``
    :param action_space: a box ``[-v, v]^n``
    :param lr_schedule: learning-rate schedule of the actor and the critic
    :param layout: where the actor's and the critic's parts sit in a row (required: ``venv.layout``)
    :param log_std_init: initial value of the shared log standard deviation (SB3's scaled units)
    :param n_critics: number of Q networks (SAC's twin critics: 2)
    :param use_sde: must be False (gSDE is not supported); SB3 passes it
    :param optimizer_class: optimizer of the actor and the critic
    :param optimizer_kwargs: its keyword arguments except the learning rate
    :param normalize_images: unused (rows are flat vectors); kept for SB3's API
    """

    #: observations must reach the policy unscaled (VecNormalize would break its symmetry)
    needs_raw_observations: ClassVar[bool] = False

    actor: TeamActor
    critic: TwinQCritic
    critic_target: TwinQCritic

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        layout: ObservationLayout | None = None,
        log_std_init: float = 0.0,
        n_critics: int = 2,
        use_sde: bool = False,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
    ) -> None:
        if use_sde:
            raise ValueError(f"{type(self).__name__} does not support gSDE (use_sde=True)")
        if layout is None or not isinstance(layout, ObservationLayout):
            raise ValueError(
                f"{type(self).__name__} needs the observation layout: pass policy_kwargs=dict(layout=venv.layout) "
                "(the layout of sb3_hepn.make_vec_env's VecEnv)"
            )
        if not isinstance(observation_space, spaces.Box) or observation_space.shape != (layout.size,):
            raise ValueError(f"expected a Box observation space of shape ({layout.size},), got {observation_space}")
        self.action_radius = radial_box_radius(action_space)
        if isinstance(n_critics, bool) or not isinstance(n_critics, int) or n_critics < 1:
            raise ValueError(f"n_critics must be an integer >= 1, got {n_critics!r}")
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=True,
            normalize_images=normalize_images,
        )
        self.layout, self.log_std_init, self.n_critics = layout, float(log_std_init), n_critics
        self.action_dim = get_action_dim(action_space)
        self._actor_slice = layout.actor_slice
        self._critic_slice = layout.actor_slice if layout.critic is None else layout.critic_slice
        self._build(lr_schedule)

    # ------------------------------------------------------------------ construction
    def _mean_network(self) -> nn.Module:
        """A new mean network of the actor: ``(B, layout.actor.size) -> (B, n)``."""
        raise NotImplementedError

    def _q_network(self) -> nn.Module:
        """A new Q network: ``(B, critic part), (B, n) -> (B, 1)`` (:mod:`sb3_hepn.sac.critics`)."""
        raise NotImplementedError

    def make_actor(self) -> TeamActor:
        """A new actor (SB3's ``SACPolicy.make_actor``)."""
        actor = TeamActor(
            self.observation_space, self.action_space, self._mean_network(), self._actor_slice, self.log_std_init
        )
        return actor.to(self.device)

    def make_critic(self) -> TwinQCritic:
        """A new twin critic (SB3's ``SACPolicy.make_critic``)."""
        q_networks = [self._q_network() for _ in range(self.n_critics)]
        return TwinQCritic(self.observation_space, self.action_space, q_networks, self._critic_slice).to(self.device)

    def _build(self, lr_schedule: Schedule) -> None:
        # as SACPolicy._build with share_features_extractor=False
        self.actor = self.make_actor()
        self.actor.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.actor.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )
        self.critic = self.make_critic()
        self.critic_target = self.make_critic()
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.critic.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )
        self.critic_target.set_training_mode(False)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            lr_schedule=self._dummy_schedule,  # not needed to load the policy alone
            layout=self.layout,
            log_std_init=self.log_std_init,
            n_critics=self.n_critics,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
        )
        return subclass_arguments(self, TeamSACPolicy, data)

    # ------------------------------------------------------------------ SB3 entry points
    @property
    def log_std(self) -> nn.Parameter:
        """The actor's shared log standard deviation."""
        return self.actor.log_std

    @property
    def team_size(self) -> int | None:
        """Agents per team state of the global layout (``None`` without a critic part)."""
        return None if self.layout.critic is None else team_size_of(self.layout.critic)

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> Tensor:
        return self.actor(observation, deterministic)

    def predict_local(
        self, observation: np.ndarray | dict[str, np.ndarray], deterministic: bool = True
    ) -> np.ndarray | dict[str, np.ndarray]:
        """Actions from local observations alone: decentralised execution, without the critic's part
        (as :meth:`MAPPOPolicy.predict_local <sb3_hepn.policies.base.MAPPOPolicy.predict_local>`).

        :param observation: ``(N, layout.actor.size)`` local rows, one ``(layout.actor.size,)`` row,
            or a PettingZoo dict ``{agent: row}`` (what a plain env's ``reset`` and ``step`` return)
        :param deterministic: the deterministic action ``v f(mean)`` (default) or a sample
        :return: the commands in the env's units (the disc of radius ``v``), in the same structure
        """
        if isinstance(observation, dict):
            agents = list(observation)
            actions = self.predict_local(np.stack([observation[a] for a in agents]), deterministic)
            return dict(zip(agents, actions))
        rows = local_rows(observation, self.layout.actor.size)
        size = self.layout.actor.size
        self.set_training_mode(False)
        with th.no_grad():
            local = th.as_tensor(rows.reshape(-1, size), device=self.device)
            # the actor's slice is the start of a row: local rows are read whole
            mean = outputs_and_losses(self.actor.mean_net, local)[0]
            actions = self.actor.distribution(mean).get_actions(deterministic=deterministic).cpu().numpy()
        actions = np.clip(self.unscale_action(actions), self.action_space.low, self.action_space.high)
        return actions.reshape(*rows.shape[:-1], self.action_dim)

    def set_training_mode(self, mode: bool) -> None:
        """Train or eval mode of the actor and the critic (the target stays in eval mode)."""
        self.actor.set_training_mode(mode)
        self.critic.set_training_mode(mode)
        self.training = mode


def _check_positive_ints(**values: Any) -> None:
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")


class HEPNSACPolicy(TeamSACPolicy):
    """Graph actor and graph Q critics: HEPN (``network="hepn"``) or flat EGNN (``"egnn"``).

    - **Actor.** :class:`~sb3_hepn.nn.heads.HEPNHead` or :class:`~sb3_hepn.nn.heads.EGNNHead`
      (``out="action"``) on the ego's local graph: an O(2)-equivariant mean, with the shared
      ``log_std`` and the radial squash of :class:`TeamActor`: an equivariant distribution.
    - **Critics** (``q_form``): ``"graph"`` (default): :class:`~sb3_hepn.sac.critics.ActionGraphQ`,
      the team graph with the actions as a vector channel (HEPN or EGNN value head, 3 channels),
      invariant under O(2) on state and actions together, sensitive to each agent's action
      direction; ``"norm"``: :class:`~sb3_hepn.sac.critics.NormQ`, HEPN's
      ``phi_Q(H_out, ||a||)`` (``network="hepn"`` only), blind to the action's direction.
      Both read the global part (``make_vec_env(..., centralised_critic=True)``).
    - **Auxiliary losses.** HEPN's partition loss (Eq. 11) of the actor and of each critic, named
      ``"partition_loss"``, which ``HEPNSAC`` weights by ``partition_coef``.

    :param observation_space: a 1-D ``Box`` of length ``layout.size``
    :param action_space: a box ``[-v, v]^2`` (planar velocity)
    :param lr_schedule: learning-rate schedule
    :param layout: the observation layout with its critic part (required; ``venv.layout``)
    :param network: ``"hepn"`` or ``"egnn"`` (:data:`NETWORKS`), for the actor and the critics
    :param q_form: ``"graph"`` or ``"norm"`` (:data:`~sb3_hepn.sac.critics.Q_FORMS`)
    :param hidden_dim: size of the node features and of the node MLPs
    :param n_layers: EGN layers on the input graph
    :param message_dim: size of the edge messages (None: ``hidden_dim``)
    :param coord_hidden_dim: hidden width of the coordinate MLPs ``phi_x`` (None: ``message_dim``)
    :param n_high_layers: HEPN: EGN layers on the cluster graph
    :param n_clusters: HEPN: K, clusters of the soft assignment
    :param pooling: HEPN: ``"mean"`` or ``"sum"``
    :param sigma: HEPN: length scale of the ``"gaussian"`` partition-loss affinity
    :param beta: HEPN: weight of ``L_orth`` in the partition loss
    :param partition: HEPN: the partition loss (``"gaussian"``, ``"knn_mincut"``, ``"task"``, ``"none"``)
    :param partition_k: HEPN: neighbours per node of the kNN graph
    :param assignment_temperature: HEPN: T of the soft assignment
    :param readout: HEPN: ``"eq17"`` or ``"neighbours"`` (:data:`~sb3_hepn.nn.hepn.READOUTS`)
    :param residual_hierarchy: HEPN, with ``readout="neighbours"``: the hierarchy as a residual
        branch from 0 (:class:`~sb3_hepn.nn.hepn.HEPN`)
    :param cluster_scalars: HEPN, with ``readout="neighbours"``: whether ``H_map`` enters the readout
    :param use_sin: the actor also reads ``sin(theta)`` (then only SO(2)-equivariant)
    :param kwargs: the arguments of :class:`TeamSACPolicy` (``log_std_init``, ``n_critics``, ...)
    """

    needs_raw_observations = True

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        layout: ObservationLayout | None = None,
        network: str = "hepn",
        q_form: str = "graph",
        hidden_dim: int = 64,
        n_layers: int = 1,
        message_dim: int | None = 16,
        coord_hidden_dim: int | None = None,
        n_high_layers: int = 1,
        n_clusters: int = 3,
        pooling: str = "mean",
        sigma: float = 1.0,
        beta: float = 1.0,
        partition: str = "gaussian",
        partition_k: int = 2,
        assignment_temperature: float = 1.0,
        readout: str = "eq17",
        residual_hierarchy: bool = False,
        cluster_scalars: bool = True,
        use_sin: bool = False,
        **kwargs: Any,
    ) -> None:
        if network not in NETWORKS:
            raise ValueError(f"network must be one of {NETWORKS}, got {network!r}")
        if q_form not in Q_FORMS:
            raise ValueError(f"q_form must be one of {Q_FORMS}, got {q_form!r}")
        if q_form == "norm" and network != "hepn":
            raise ValueError("q_form='norm' is HEPN's phi_Q(H_out, ||a||): it needs network='hepn'")
        if action_space.shape != (2,):
            raise ValueError(f"{type(self).__name__} needs planar actions of shape (2,), got {action_space.shape}")
        if isinstance(layout, ObservationLayout) and layout.critic is None:
            raise ValueError(
                f"{type(self).__name__}'s critics read the global state: build the VecEnv with "
                "make_vec_env(..., centralised_critic=True)"
            )
        _check_positive_ints(hidden_dim=hidden_dim, n_layers=n_layers, n_high_layers=n_high_layers)
        _check_positive_ints(n_clusters=n_clusters)
        if message_dim is not None:
            _check_positive_ints(message_dim=message_dim)
        check_partition_arguments(partition, partition_k, assignment_temperature)
        check_readout(readout, residual_hierarchy, cluster_scalars)
        self.network, self.q_form = network, q_form
        self.hidden_dim, self.n_layers, self.message_dim = hidden_dim, n_layers, message_dim
        self.coord_hidden_dim, self.n_high_layers, self.n_clusters = coord_hidden_dim, n_high_layers, n_clusters
        self.pooling, self.sigma, self.beta = pooling, sigma, beta
        self.partition, self.partition_k = partition, partition_k
        self.assignment_temperature, self.readout = float(assignment_temperature), readout
        self.residual_hierarchy, self.cluster_scalars = residual_hierarchy, cluster_scalars
        self.use_sin = bool(use_sin)
        super().__init__(observation_space, action_space, lr_schedule, layout=layout, **kwargs)

    def _hepn_kwargs(self, n_channels: int) -> dict[str, Any]:
        """The arguments of :class:`~sb3_hepn.nn.hepn.HEPN` after ``node_in_dim`` and ``out``."""
        return hepn_arguments(self, n_channels)

    def _egnn_args(self) -> tuple[int, int, int | None, int | None]:
        return self.hidden_dim, self.n_layers, self.message_dim, self.coord_hidden_dim

    def _mean_network(self) -> nn.Module:
        if self.network == "hepn":
            return HEPNHead(self.layout.actor, "action", self.use_sin, False, **self._hepn_kwargs(2))
        return EGNNHead(self.layout.actor, "action", *self._egnn_args(), use_sin=self.use_sin)

    def _q_network(self) -> nn.Module:
        layout = self.layout.critic
        assert layout is not None  # checked in __init__
        if self.q_form == "norm":
            return NormQ(layout, **self._hepn_kwargs(2))
        if self.network == "hepn":
            head = ActionHEPNHead(layout, "value", False, True, **self._hepn_kwargs(3))
        else:
            head = ActionEGNNHead(layout, "value", *self._egnn_args(), n_channels=3, team=True)
        return ActionGraphQ(head, layout)


class EGNNSACPolicy(HEPNSACPolicy):
    """:class:`HEPNSACPolicy` with flat EGNN networks (``network="egnn"``): no hierarchy, no
    auxiliary loss; the HEPN-only arguments are unused.

    :param observation_space: a 1-D ``Box`` of length ``layout.size``
    :param action_space: a box ``[-v, v]^2``
    :param lr_schedule: learning-rate schedule
    :param layout: the observation layout with its critic part (required)
    :param network: ``"egnn"`` (default) or ``"hepn"``
    :param kwargs: the other arguments of :class:`HEPNSACPolicy`
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        layout: ObservationLayout | None = None,
        network: str = "egnn",
        **kwargs: Any,
    ) -> None:
        super().__init__(observation_space, action_space, lr_schedule, layout=layout, network=network, **kwargs)


class MlpSACPolicy(TeamSACPolicy):
    """The MLP baseline (not equivariant), with the same distribution as the graph policies.

    Actor: ``LayerNorm`` then SB3's ``create_mlp`` on each row's actor part to the Gaussian mean,
    the shared ``log_std`` and the radial squash (:class:`TeamActor`). Critic: ``Q_i =
    MLP([critic part_i, a_i])`` (:class:`~sb3_hepn.sac.critics.MlpQ`), agent ``i``'s own action only.

    :param observation_space: a 1-D ``Box`` of length ``layout.size``
    :param action_space: a box ``[-v, v]^n``
    :param lr_schedule: learning-rate schedule
    :param layout: the observation layout (required; without a critic part the critic reads the actor part)
    :param net_arch: hidden sizes, for both networks (a list) or per network
        (``dict(pi=[...], qf=[...])``, SB3's); default ``[256, 256]`` (SB3's SAC)
    :param activation_fn: activation of the hidden layers
    :param feature_norm: LayerNorm on the network inputs
    :param kwargs: the arguments of :class:`TeamSACPolicy`
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        layout: ObservationLayout | None = None,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        feature_norm: bool = True,
        **kwargs: Any,
    ) -> None:
        self.net_arch = [256, 256] if net_arch is None else net_arch
        self._pi_arch, self._qf_arch = get_actor_critic_arch(self.net_arch)
        self.activation_fn, self.feature_norm = activation_fn, bool(feature_norm)
        super().__init__(observation_space, action_space, lr_schedule, layout=layout, **kwargs)

    def _mean_network(self) -> nn.Module:
        size = self.layout.actor.size
        norm: list[nn.Module] = [nn.LayerNorm(size)] if self.feature_norm else []
        return nn.Sequential(*norm, *create_mlp(size, self.action_dim, self._pi_arch, self.activation_fn))

    def _q_network(self) -> nn.Module:
        size = self._critic_slice.stop - self._critic_slice.start
        return MlpQ(size, self.action_dim, self._qf_arch, self.activation_fn, self.feature_norm)


#: alias -> policy class: the policies ``HEPNSAC`` trains
POLICY_ALIASES: dict[str, type[BasePolicy]] = {
    "MlpPolicy": MlpSACPolicy,
    "HEPNPolicy": HEPNSACPolicy,
    "EGNNPolicy": EGNNSACPolicy,
}

"""Actor-critic policies for MAPPO with parameter sharing, as trained by :class:`sb3_hepn.HEPNPPO`.

Every policy that :class:`~sb3_hepn.ppo.HEPNPPO` trains derives from :class:`MAPPOPolicy`.
A subclass supplies two independent networks through :meth:`MAPPOPolicy._build_actor_critic`;
the base class owns everything else (the isotropic Gaussian, value normalisation, the two
optimizers and the SB3 entry points).

Observation rows are flat vectors ``[actor (local) part | critic (global) part]`` as
described by an :class:`envs.layout.ObservationLayout`, which every policy needs in
``policy_kwargs`` (``policy_kwargs=dict(layout=venv.layout)``).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import DiagGaussianDistribution, Distribution
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from envs.layout import GraphLayout, ObservationLayout
from sb3_hepn.nn.graph import Graph, node_feature_dim, observation_to_graph
from sb3_hepn.nn.hepn import HEPN
from sb3_hepn.team_critic import TeamCritic
from sb3_hepn.value_norm import ValueNorm

__all__ = ["MAPPOPolicy", "MAPPOMlpPolicy", "HEPNPolicy", "graph_critic"]


class MAPPOPolicy(ActorCriticPolicy):
    """Base policy for MAPPO: a decentralised actor, a centralised critic, nothing shared.

    **Contract for subclasses.**

    - Implement :meth:`_build_actor_critic` ``(self) -> tuple[nn.Module, nn.Module]``,
      returning ``(actor, critic)`` with

      * ``actor(local_obs: Tensor (B, layout.actor.size)) -> Tensor (B, act_dim)``: the mean
        of the Gaussian policy;
      * ``critic(global_obs: Tensor (B, layout.critic.size)) -> Tensor (B, 1)``: the value in
        **normalised** units (the base class de-normalises it with :attr:`value_norm`).

      The actor is fed ``obs[:, layout.actor_slice]`` only, the critic
      ``obs[:, layout.critic_slice]`` only (the actor's slice when ``layout.critic`` is
      ``None``). Actor and critic must not share parameters, and every parameter of the
      policy must belong to one of them (checked; ``log_std`` is added by the base class).
      Initialise the weights inside :meth:`_build_actor_critic`.
    - :meth:`_build_actor_critic` runs inside ``MAPPOPolicy.__init__``, so a subclass stores
      its own hyperparameters as attributes *before* calling ``super().__init__()``, and
      adds them to :meth:`_get_constructor_parameters` (so that ``HEPNPPO.load`` rebuilds it).
    - **Auxiliary losses.** During a forward pass, the actor and/or the critic module may
      set an attribute ``last_auxiliary_loss`` to a scalar tensor (HEPN sets its partition
      loss there). :meth:`auxiliary_loss` returns the sum over ``self.actor`` and
      ``self.critic`` (the two top-level modules only: a module that has several sources
      sums them itself) and the trainer adds ``partition_coef`` times it to the loss. The
      base class clears the attributes before each :meth:`evaluate_actions_normalized`, so a
      module that does not set it contributes nothing. The loss must be a **mean over the
      batch rows**, so that gradient chunking in the trainer stays exact. A module may skip
      computing it when ``torch.is_grad_enabled()`` is ``False`` (rollouts).

    **Distribution.** A Gaussian with a state-independent, *isotropic* standard deviation:
    one ``log_std`` parameter of shape ``(1,)`` shared by all action axes. Only then is the
    distribution equivariant, ``pi(Q a | Q s) = pi(a | s)``, for an equivariant mean.

    **Values.** :meth:`forward`, :meth:`predict_values` and :meth:`evaluate_actions` return
    de-normalised values (reward units), which GAE and bootstrapping need.
    :meth:`evaluate_actions_normalized` returns the critic's raw (normalised) output, which
    the trainer compares with the normalised returns.

    **Optimizers.** ``self.optimizer`` updates the actor and ``log_std`` (learning rate from
    ``lr_schedule``); ``self.critic_optimizer`` updates the critic (``critic_lr_schedule``).

    :param observation_space: a 1-D ``Box`` of length ``layout.size``
    :param action_space: a 1-D ``Box``
    :param lr_schedule: learning-rate schedule of the actor (and ``log_std``)
    :param layout: where the actor's and the critic's parts sit in an observation row
        (required; e.g. ``venv.layout`` from :func:`sb3_hepn.make_vec_env`)
    :param critic_lr_schedule: learning-rate schedule of the critic (default: ``lr_schedule``)
    :param log_std_init: initial value of the shared log standard deviation
    :param use_value_norm: normalise value targets with a running :class:`ValueNorm`
    :param use_sde: must be ``False`` (gSDE is not supported; accepted because SB3's
        on-policy algorithms pass it)
    :param optimizer_class: optimizer of both the actor and the critic
    :param optimizer_kwargs: its keyword arguments except the learning rate (default for
        Adam: ``eps=1e-8, weight_decay=0``, MAPPO's settings)
    :param normalize_images: unused (observations are flat vectors); kept for SB3's API
    """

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
        use_sde: bool = False,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
    ) -> None:
        self._check_spaces_and_layout(observation_space, action_space, layout)
        if use_sde:
            raise ValueError(f"{type(self).__name__} does not support gSDE (use_sde=True)")
        if optimizer_kwargs is None:
            optimizer_kwargs = {}
            if optimizer_class is th.optim.Adam:
                optimizer_kwargs = {"eps": 1e-8, "weight_decay": 0.0}
        # ActorCriticPolicy.__init__ builds an MLP extractor that we do not want:
        # initialise as a BasePolicy and set up the ActorCriticPolicy attributes here.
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
        self.critic_lr_schedule = lr_schedule if critic_lr_schedule is None else critic_lr_schedule

        self.share_features_extractor = True
        self.features_extractor = self.make_features_extractor()
        self.features_dim = self.features_extractor.features_dim
        self.pi_features_extractor = self.features_extractor
        self.vf_features_extractor = self.features_extractor
        self.use_sde = False
        self.dist_kwargs = None
        self.action_dim = int(np.prod(action_space.shape))
        self.action_dist = DiagGaussianDistribution(self.action_dim)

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

    def _build_actor_critic(self) -> tuple[nn.Module, nn.Module]:
        """Create ``(actor, critic)``; see the class docstring for the contract.

        Useful attributes: ``self.layout``, ``self.action_dim``, ``self.observation_space``,
        ``self.action_space``.
        """
        raise NotImplementedError

    def _build(self, lr_schedule: Schedule) -> None:
        """Create the networks, ``log_std``, the value normaliser and both optimizers.

        :param lr_schedule: learning-rate schedule of the actor; ``lr_schedule(1)`` is the
            initial learning rate
        """
        actor, critic = self._build_actor_critic()
        if not isinstance(actor, nn.Module) or not isinstance(critic, nn.Module):
            raise TypeError("_build_actor_critic must return two nn.Module instances (actor, critic)")
        self.actor = actor
        self.critic = critic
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
            dict(
                lr_schedule=self._dummy_schedule,  # not needed to load the policy alone
                critic_lr_schedule=self._dummy_schedule,
                layout=self.layout,
                log_std_init=self.log_std_init,
                use_value_norm=self.use_value_norm,
                optimizer_class=self.optimizer_class,
                optimizer_kwargs=self.optimizer_kwargs,
            )
        )
        return data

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
    def _features(self, obs: PyTorchObs) -> th.Tensor:
        return self.extract_features(obs, self.features_extractor)  # type: ignore[return-value]

    def _mean_actions(self, features: th.Tensor) -> th.Tensor:
        mean = self.actor(features[:, self._actor_slice])
        if mean.shape != (features.shape[0], self.action_dim):
            raise ValueError(f"the actor must return (B, {self.action_dim}) means, got {tuple(mean.shape)}")
        return mean

    @property
    def critic_team_size(self) -> int | None:
        """Agents per team state if the critic can evaluate whole teams at once (a
        :class:`~sb3_hepn.team_critic.TeamCritic`), else ``None``."""
        return getattr(self.critic, "team_size", None)

    def _normalized_values(self, features: th.Tensor, team_size: int | None = None) -> th.Tensor:
        part = features[:, self._critic_slice]
        if team_size is None:
            values = self.critic(part)
        elif self.critic_team_size is None:
            raise ValueError(f"team_size={team_size}: the critic of {type(self).__name__} evaluates rows one by one")
        else:
            values = self.critic(part, team_size=team_size)
        if values.shape != (features.shape[0], 1):
            raise ValueError(f"the critic must return (B, 1) values, got {tuple(values.shape)}")
        return values

    def _distribution(self, mean_actions: th.Tensor) -> DiagGaussianDistribution:
        # log_std has shape (1,): it broadcasts over every action axis (isotropic std)
        return self.action_dist.proba_distribution(mean_actions, self.log_std)

    def _clear_auxiliary_losses(self) -> None:
        for module in (self.actor, self.critic):
            if getattr(module, "last_auxiliary_loss", None) is not None:
                module.last_auxiliary_loss = None

    def auxiliary_loss(self) -> th.Tensor | None:
        """Sum of the ``last_auxiliary_loss`` that the actor and the critic set in their latest forward.

        :return: a scalar tensor, or ``None`` when neither module set one
        """
        losses = [getattr(m, "last_auxiliary_loss", None) for m in (self.actor, self.critic)]
        losses = [loss for loss in losses if loss is not None]
        if not losses:
            return None
        total = losses[0]
        for loss in losses[1:]:
            total = total + loss
        return total

    # ------------------------------------------------------------------ SB3 entry points
    def forward(self, obs: th.Tensor, deterministic: bool = False) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """Actions, de-normalised values and log-probabilities (what rollouts need).

        :param obs: observation rows
        :param deterministic: return the mean action instead of a sample
        """
        features = self._features(obs)
        distribution = self._distribution(self._mean_actions(features))
        actions = distribution.get_actions(deterministic=deterministic)
        log_prob = distribution.log_prob(actions)
        values = self.denormalize_values(self._normalized_values(features))
        return actions.reshape((-1, *self.action_space.shape)), values, log_prob  # type: ignore[misc]

    def actions_and_log_prob(self, obs: th.Tensor, deterministic: bool = False) -> tuple[th.Tensor, th.Tensor]:
        """Actions and their log-probabilities from the actor alone (rollouts defer the critic).

        :param obs: observation rows
        :param deterministic: return the mean action instead of a sample
        """
        distribution = self._distribution(self._mean_actions(self._features(obs)))
        actions = distribution.get_actions(deterministic=deterministic)
        log_prob = distribution.log_prob(actions)
        return actions.reshape((-1, *self.action_space.shape)), log_prob  # type: ignore[misc]

    def evaluate_actions_normalized(
        self, obs: PyTorchObs, actions: th.Tensor, team_size: int | None = None
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
        """Like :meth:`evaluate_actions`, with the critic's *normalised* values (used by the trainer).

        Clears ``last_auxiliary_loss`` first, so that :meth:`auxiliary_loss` afterwards
        refers to this forward pass.

        :param obs: observation rows
        :param actions: actions to evaluate
        :param team_size: the rows come in whole teams of this many agents (row ``k * N + a``
            is agent ``a`` of team state ``k``), so a team critic evaluates one graph per team
            (see :attr:`critic_team_size`); ``None``: row by row
        :return: normalised values ``(B, 1)``, log-likelihoods ``(B,)`` and entropies ``(B,)``
        """
        self._clear_auxiliary_losses()
        features = self._features(obs)
        distribution = self._distribution(self._mean_actions(features))
        log_prob = distribution.log_prob(actions)
        entropy = distribution.entropy()
        return self._normalized_values(features, team_size), log_prob, entropy

    def evaluate_actions(self, obs: PyTorchObs, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
        """De-normalised values, log-likelihoods and entropies of ``actions``.

        :param obs: observation rows
        :param actions: actions to evaluate
        """
        values, log_prob, entropy = self.evaluate_actions_normalized(obs, actions)
        return self.denormalize_values(values), log_prob, entropy

    def get_distribution(self, obs: PyTorchObs) -> Distribution:
        """The action distribution (reads the actor's part of ``obs`` only).

        :param obs: observation rows
        """
        return self._distribution(self._mean_actions(self._features(obs)))

    def predict_values(self, obs: PyTorchObs, team_size: int | None = None) -> th.Tensor:
        """De-normalised values (reads the critic's part of ``obs`` only).

        :param obs: observation rows
        :param team_size: as in :meth:`evaluate_actions_normalized`
        """
        return self.denormalize_values(self._normalized_values(self._features(obs), team_size))


def _mlp(
    in_dim: int,
    hidden: list[int],
    activation_fn: type[nn.Module],
    feature_norm: bool,
    hidden_layer_norm: bool,
) -> tuple[nn.Sequential, int]:
    layers: list[nn.Module] = [nn.LayerNorm(in_dim)] if feature_norm else []
    last = in_dim
    for size in hidden:
        layers += [nn.Linear(last, size), activation_fn()]
        if hidden_layer_norm:
            layers.append(nn.LayerNorm(size))
        last = size
    return nn.Sequential(*layers), last


class MAPPOMlpPolicy(MAPPOPolicy):
    """The MLP baseline of MAPPO (HARL's ``MLPBase``): not equivariant.

    Actor: ``LayerNorm(inputs)`` (Table 1, "use feature normalization") then the hidden
    layers ``Linear -> activation -> LayerNorm`` then ``Linear(act_dim)``. Critic: the same
    on the critic's part, then ``Linear(1)``. The default activation is ReLU, as in HARL
    and the MAPPO reference (SB3's PPO default is Tanh). Orthogonal initialisation as in
    SB3: gain sqrt(2) for hidden layers, 0.01 for the action output, 1 for the value
    output, zero biases.

    :param observation_space: a 1-D ``Box`` of length ``layout.size``
    :param action_space: a 1-D ``Box``
    :param lr_schedule: learning-rate schedule of the actor
    :param layout: the observation layout (required)
    :param net_arch: hidden sizes, for both networks (a list) or per network
        (``dict(pi=[...], vf=[...])``); default ``[128, 128]`` (Table 1, "hidden size 128")
    :param activation_fn: activation of the hidden layers
    :param ortho_init: use orthogonal initialisation
    :param feature_norm: LayerNorm on the network inputs
    :param hidden_layer_norm: LayerNorm after each hidden activation (HARL's MLP layer)
    :param kwargs: the remaining arguments of :class:`MAPPOPolicy`
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        layout: ObservationLayout | None = None,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        ortho_init: bool = True,
        feature_norm: bool = True,
        hidden_layer_norm: bool = True,
        **kwargs: Any,
    ) -> None:
        if net_arch is None:
            net_arch = [128, 128]
        if isinstance(net_arch, dict):
            if set(net_arch) != {"pi", "vf"}:
                raise ValueError(f"net_arch as a dict needs exactly the keys 'pi' and 'vf', got {sorted(net_arch)}")
            self._pi_arch, self._vf_arch = list(net_arch["pi"]), list(net_arch["vf"])
        else:
            self._pi_arch = self._vf_arch = list(net_arch)
        self.net_arch = net_arch
        self.activation_fn = activation_fn
        self.ortho_init = ortho_init
        self.feature_norm = feature_norm
        self.hidden_layer_norm = hidden_layer_norm
        super().__init__(observation_space, action_space, lr_schedule, layout=layout, **kwargs)

    def _build_actor_critic(self) -> tuple[nn.Module, nn.Module]:
        actor_in = self.layout.actor.size
        critic_in = actor_in if self.layout.critic is None else self.layout.critic.size
        norms = (self.feature_norm, self.hidden_layer_norm)
        actor_body, actor_out = _mlp(actor_in, self._pi_arch, self.activation_fn, *norms)
        critic_body, critic_out = _mlp(critic_in, self._vf_arch, self.activation_fn, *norms)
        action_net = nn.Linear(actor_out, self.action_dim)
        value_net = nn.Linear(critic_out, 1)
        if self.ortho_init:
            gains = ((actor_body, np.sqrt(2)), (critic_body, np.sqrt(2)), (action_net, 0.01), (value_net, 1.0))
            for module, gain in gains:
                module.apply(lambda m, gain=gain: self._init_linear(m, gain))
        return nn.Sequential(actor_body, action_net), nn.Sequential(critic_body, value_net)

    @staticmethod
    def _init_linear(module: nn.Module, gain: float) -> None:
        if isinstance(module, nn.Linear):
            nn.init.orthogonal_(module.weight, gain=gain)
            nn.init.zeros_(module.bias)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                net_arch=self.net_arch,
                activation_fn=self.activation_fn,
                ortho_init=self.ortho_init,
                feature_norm=self.feature_norm,
                hidden_layer_norm=self.hidden_layer_norm,
            )
        )
        return data


class GraphHead(nn.Module):
    """One graph part of the observation -> graph -> HEPN -> actor mean or critic value.

    Sets ``last_auxiliary_loss`` to HEPN's partition loss of the same forward pass (only
    while gradients are enabled, i.e. during training).

    :param layout: the graph part this head reads
    :param network: a :class:`~sb3_hepn.nn.HEPN` with ``out="action"`` or ``out="value"``
    :param use_sin: feed the pseudo-scalar ``sin(theta)`` (SO(2)- instead of O(2)-equivariant)
    """

    def __init__(self, layout: GraphLayout, network: HEPN, use_sin: bool = False) -> None:
        super().__init__()
        self.layout, self.network, self.use_sin = layout, network, use_sin
        self.last_auxiliary_loss: th.Tensor | None = None

    def forward(self, part: th.Tensor) -> th.Tensor:
        graph = observation_to_graph(part, self.layout, self.use_sin)
        out = self.network(*graph)
        self.last_auxiliary_loss = out.partition_loss
        return out.action if self.network.out == "action" else out.value

    def node_values(self, graph: Graph, n_readout: int) -> th.Tensor:
        """``(B, n_readout, 1)``: the values at the first ``n_readout`` nodes (for :class:`TeamCritic`)."""
        out = self.network(*graph, readout_nodes=n_readout)
        self.last_auxiliary_loss = out.partition_loss
        return out.node_value


def graph_critic(layout: ObservationLayout, team_critic: bool, head: Callable[..., nn.Module]) -> nn.Module:
    """The critic of a graph policy, built by ``head(graph_layout, "value", team=False)``.

    :param layout: the observation layout
    :param team_critic: wrap a team-graph head in a :class:`TeamCritic` (needs a global part)
    :param head: builds the value network of one graph part
    :return: the team critic, or a per-row head on the global part (on the local part
        when there is none)
    """
    if layout.critic is None:
        return head(layout.actor, "value")
    if team_critic:
        return TeamCritic(head(layout.critic, "value", team=True), layout.critic)
    return head(layout.critic, "value")


class HEPNPolicy(MAPPOPolicy):
    """HEPN actor and HEPN critic (SPEC.md; supplement 3.1), trained by :class:`~sb3_hepn.HEPNPPO`.

    The actor builds the ego agent's local graph from the actor part of each row and outputs
    Eq. 17's equivariant mean velocity; the critic, an independent HEPN, builds the global
    graph from the critic part and outputs ``phi_V(H_out)`` at the ego's node (by default
    the team graph of :class:`~sb3_hepn.team_critic.TeamCritic`: in training one graph per
    team state gives every agent its value at its own node). Both add
    their partition loss (Eq. 11) to :meth:`auxiliary_loss`. The default network is
    O(2)-equivariant and translation- and permutation-invariant in the observed nodes.

    :param observation_space: a 1-D ``Box`` of length ``layout.size``
    :param action_space: a 2-D ``Box`` (planar velocity)
    :param lr_schedule: learning-rate schedule of the actor
    :param layout: the observation layout (required; ``venv.layout``)
    :param hidden_dim: size of the node features and of the node MLPs (Table 1: 128)
    :param message_dim: size of the edge messages and of the edge MLPs, which run on all
        M^2 node pairs and dominate the cost (None: ``hidden_dim``). The default 32 keeps
        CPU training fast; see ``benchmarks/training_throughput.py``
    :param n_layers: EGN layers before the cluster module
    :param n_high_layers: EGN layers on the cluster graph
    :param n_clusters: K, clusters of the soft assignment
    :param pooling: ``"mean"`` (count-normalised, default) or ``"sum"`` (the supplement's)
    :param sigma: length scale of the partition-loss affinity (about the visual range)
    :param beta: weight of ``L_orth`` in the partition loss
    :param coord_hidden_dim: hidden width of the coordinate MLPs ``phi_x`` (None: ``message_dim``)
    :param use_sin: also feed ``sin(theta)``, which makes the policy only SO(2)-equivariant
    :param team_critic: the critic reads the team graph (:class:`~sb3_hepn.team_critic.TeamCritic`:
        one evaluation per team state in training, values read at every agent's node); False:
        the ego-centred global graph of each row (with the ego-relative scalars)
    :param kwargs: the remaining arguments of :class:`MAPPOPolicy`
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        layout: ObservationLayout | None = None,
        hidden_dim: int = 64,
        n_layers: int = 1,
        n_high_layers: int = 1,
        n_clusters: int = 3,
        pooling: str = "mean",
        sigma: float = 1.0,
        beta: float = 1.0,
        message_dim: int | None = 16,
        coord_hidden_dim: int | None = None,
        use_sin: bool = False,
        team_critic: bool = True,
        **kwargs: Any,
    ) -> None:
        if action_space.shape != (2,):
            raise ValueError(f"HEPNPolicy needs planar actions of shape (2,), got {action_space.shape}")
        for name, value in (("hidden_dim", hidden_dim), ("n_layers", n_layers), ("n_clusters", n_clusters)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        self.hidden_dim, self.n_layers, self.n_high_layers = hidden_dim, n_layers, n_high_layers
        self.n_clusters, self.pooling, self.sigma, self.beta = n_clusters, pooling, sigma, beta
        self.message_dim, self.coord_hidden_dim, self.use_sin = message_dim, coord_hidden_dim, use_sin
        self.team_critic = bool(team_critic)
        super().__init__(observation_space, action_space, lr_schedule, layout=layout, **kwargs)

    def _hepn(self, layout: GraphLayout, out: str, team: bool = False) -> GraphHead:
        network = HEPN(
            node_feature_dim(layout, self.use_sin, team), self.hidden_dim, n_channels=2, n_layers=self.n_layers,
            n_high_layers=self.n_high_layers, n_clusters=self.n_clusters, pooling=self.pooling, out=out,
            sigma=self.sigma, beta=self.beta, coord_hidden_dim=self.coord_hidden_dim, message_dim=self.message_dim,
        )
        return GraphHead(layout, network, self.use_sin)

    def _build_actor_critic(self) -> tuple[nn.Module, nn.Module]:
        return self._hepn(self.layout.actor, "action"), graph_critic(self.layout, self.team_critic, self._hepn)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                hidden_dim=self.hidden_dim, n_layers=self.n_layers, n_high_layers=self.n_high_layers,
                n_clusters=self.n_clusters, pooling=self.pooling, sigma=self.sigma, beta=self.beta,
                message_dim=self.message_dim, coord_hidden_dim=self.coord_hidden_dim, use_sin=self.use_sin,
                team_critic=self.team_critic,
            )
        )
        return data

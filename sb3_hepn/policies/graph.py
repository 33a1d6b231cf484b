"""The graph policies: HEPN and its graph baselines, on one :class:`GraphPolicy` base.

- :class:`HEPNPolicy`: HEPN actor and HEPN critic (docs/method.md; supplement 3.1);
- :class:`EGNNPolicy`: flat EGN layers, HEPN without the cluster/remap hierarchy (its ablation);
- :class:`GNNPolicy`: message passing on raw coordinates (not equivariant).

Each is a :class:`~sb3_hepn.policies.base.MAPPOPolicy` whose actor and critic are
:class:`~sb3_hepn.nn.heads.GraphHead` s. The actor reads the ego's local graph; the critic by
default the team graph of :class:`~sb3_hepn.policies.team_critic.TeamCritic` (in training one graph per
team state gives every agent its value at its own node; ``team_critic=False``: the ego-centred
global graph of each row). The MLP policies live in :mod:`sb3_hepn.common`.
"""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import Schedule
from torch import nn

from envs.layout import GraphLayout, ObservationLayout
from sb3_hepn.nn.heads import EGNNHead, GNNHead, GraphHead, HEPNHead
from sb3_hepn.nn.hepn import check_readout
from sb3_hepn.nn.hierarchy import check_partition_arguments
from sb3_hepn.policies.base import MAPPOPolicy
from sb3_hepn.policies.mlp import MAPPOMlpPolicy  # noqa: F401  (the old import path, kept for saved models)
from sb3_hepn.policies.team_critic import TeamCritic, check_team_rows

__all__ = ["GraphPolicy", "HEPNPolicy", "EGNNPolicy", "GNNPolicy"]


def _check_positive_ints(**values: Any) -> None:
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")


#: HEPN's arguments that a HEPN policy stores as attributes of the same name
HEPN_ARGUMENTS = (
    "hidden_dim",
    "n_layers",
    "n_high_layers",
    "n_clusters",
    "pooling",
    "sigma",
    "beta",
    "coord_hidden_dim",
    "message_dim",
    "partition",
    "partition_k",
    "assignment_temperature",
    "readout",
    "residual_hierarchy",
    "cluster_scalars",
)


def hepn_arguments(policy: Any, n_channels: int) -> dict[str, Any]:
    """The arguments of :class:`~sb3_hepn.nn.hepn.HEPN` after ``node_in_dim`` and ``out``, from a
    policy that stores HEPN's settings as attributes (:class:`HEPNPolicy`, the SAC one).

    :param policy: the policy
    :param n_channels: C, vector channels per node (2: position, velocity; 3 with an action)
    """
    return dict({name: getattr(policy, name) for name in HEPN_ARGUMENTS}, n_channels=n_channels)


class GraphPolicy(MAPPOPolicy):
    """Base of the graph policies: the arguments they share and the actor/critic assembly.

    A subclass stores its own arguments as attributes of the same name (see
    :class:`~sb3_hepn.policies.base.MAPPOPolicy`) and implements :meth:`_head`.

    :param observation_space: a 1-D ``Box`` of length ``layout.size``
    :param action_space: a 2-D ``Box`` (planar velocity)
    :param lr_schedule: learning-rate schedule of the actor
    :param layout: the observation layout (required; ``venv.layout``)
    :param hidden_dim: size of the node features and of the node MLPs (Table 1: 128)
    :param n_layers: EGN (or message-passing) layers on the input graph
    :param message_dim: size of the edge messages and of the edge MLPs, which run on all M^2
        node pairs and dominate the cost (None: ``hidden_dim``)
    :param use_sin: also feed the pseudo-scalar ``sin(theta)``, which makes an equivariant
        policy only SO(2)-equivariant
    :param team_critic: the critic reads the team graph (:class:`~sb3_hepn.policies.team_critic.TeamCritic`);
        False: the ego-centred global graph of each row (with the ego-relative scalars)
    :param mean_radius: bound the norm of the action mean below this speed with a smooth radial
        squash (:func:`~sb3_hepn.nn.heads.radial_squash`: the direction and the equivariance are
        kept); ``None``: unbounded, the action box clips each axis
    :param kwargs: the remaining arguments of :class:`~sb3_hepn.policies.base.MAPPOPolicy`
    """

    needs_raw_observations = True
    trace_inference = True

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        layout: ObservationLayout | None = None,
        hidden_dim: int = 64,
        n_layers: int = 1,
        message_dim: int | None = 16,
        use_sin: bool = False,
        team_critic: bool = True,
        mean_radius: float | None = None,
        **kwargs: Any,
    ) -> None:
        if action_space.shape != (2,):
            raise ValueError(f"{type(self).__name__} needs planar actions of shape (2,), got {action_space.shape}")
        _check_positive_ints(hidden_dim=hidden_dim, n_layers=n_layers)
        if message_dim is not None:
            _check_positive_ints(message_dim=message_dim)
        self.hidden_dim, self.n_layers, self.message_dim = hidden_dim, n_layers, message_dim
        self.use_sin, self.team_critic = bool(use_sin), bool(team_critic)
        if mean_radius is not None and not (isinstance(mean_radius, (int, float)) and 0 < mean_radius < float("inf")):
            raise ValueError(f"mean_radius must be None or a positive number, got {mean_radius!r}")
        self.mean_radius = None if mean_radius is None else float(mean_radius)
        super().__init__(observation_space, action_space, lr_schedule, layout=layout, **kwargs)

    def _head(self, layout: GraphLayout, out: str, team: bool = False) -> GraphHead:
        """The head on graph part ``layout``: ``out="action"`` or ``"value"``; ``team``: it reads team graphs."""
        raise NotImplementedError

    def _build_actor_critic(self) -> tuple[nn.Module, nn.Module]:
        layout = self.layout
        if layout.critic is None:
            critic: nn.Module = self._head(layout.actor, "value")
        elif self.team_critic:
            critic = TeamCritic(self._head(layout.critic, "value", team=True), layout.critic)
        else:
            critic = self._head(layout.critic, "value")
        actor = self._head(layout.actor, "action")
        actor.mean_radius = self.mean_radius
        return actor, critic


class HEPNPolicy(GraphPolicy):
    """HEPN actor and HEPN critic, trained by :class:`~sb3_hepn.HEPNPPO`.

    The actor outputs Eq. 17's equivariant mean velocity; the critic, an independent HEPN,
    ``phi_V(H_out)`` at each agent's node. Both add their partition loss (Eq. 11) to the
    ``partition_loss`` that the trainer weights by ``partition_coef``. The default network is
    O(2)-equivariant and translation- and permutation-invariant in the observed nodes.

    :param observation_space: a 1-D ``Box`` of length ``layout.size``
    :param action_space: a 2-D ``Box`` (planar velocity)
    :param lr_schedule: learning-rate schedule of the actor
    :param layout: the observation layout (required; ``venv.layout``)
    :param n_high_layers: EGN layers on the cluster graph
    :param n_clusters: K, clusters of the soft assignment
    :param pooling: ``"mean"`` (count-normalised, default) or ``"sum"`` (the supplement's)
    :param sigma: length scale of the ``"gaussian"`` partition-loss affinity (about the visual range)
    :param beta: weight of ``L_orth`` in the partition loss
    :param coord_hidden_dim: hidden width of the coordinate MLPs ``phi_x`` (None: ``message_dim``)
    :param partition: the partition loss (:mod:`sb3_hepn.nn.hierarchy`), of the actor and the critic alike:

        - ``"gaussian"`` (default, the original): ``||rownorm(P^T W P) - I||_F + beta L_orth`` on
          the dense affinity ``W = exp(-d^2 / sigma^2)``; over a few nearby nodes ``W`` is near
          uniform, so it mostly balances the cluster sizes;
        - ``"knn_mincut"``: MinCutPool's normalised cut ``-Tr(P^T A~ P) / Tr(P^T D~ P)`` plus
          ``beta L_orth`` on the ``partition_k``-nearest-neighbour graph: balanced clusters of
          near neighbours;
        - ``"task"``: the same cut on the task's links (an agent with its nearest pool and the
          agents sharing it, pursuers with the prey); graphs without such links (Rendezvous)
          use the kNN graph;
        - ``"none"``: no partition loss (the policy returns none; ``P`` learns from PPO alone)
    :param partition_k: neighbours per node of the kNN graph (``"knn_mincut"``, ``"task"``)
    :param assignment_temperature: T of the soft assignment ``softmax(phi_p(H) / T)`` (1.0: the original)
    :param readout: the heads (:data:`~sb3_hepn.nn.hepn.READOUTS`): ``"eq17"`` (Eq. 16 and 17, the
        paper's; the action lies in the span of the ego's remapped cluster centroids) or
        ``"neighbours"`` (the flat EGN's neighbour readout on the low-level graph, with the remapped
        clusters as more basis vectors: every direction EGNN can command, and the hierarchy's)
    :param residual_hierarchy: with ``readout="neighbours"``, the hierarchy as a residual branch
        of the flat EGN: the cluster vectors and scalars enter the readout times gates that start
        at 0 (the untrained policy is the flat EGN's), and the partition loss trains the
        assignment head alone, on detached low-level features
    :param cluster_scalars: with ``readout="neighbours"``, whether the remapped cluster scalars
        ``H_map`` enter the readout (False: the hierarchy adds the cluster vectors alone)
    :param kwargs: the shared graph arguments of :class:`GraphPolicy` (``hidden_dim=64``,
        ``n_layers=1``: EGN layers before the cluster module, ``message_dim=16``, ``use_sin``,
        ``team_critic``) and those of :class:`~sb3_hepn.policies.base.MAPPOPolicy`
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        layout: ObservationLayout | None = None,
        n_high_layers: int = 1,
        n_clusters: int = 3,
        pooling: str = "mean",
        sigma: float = 1.0,
        beta: float = 1.0,
        coord_hidden_dim: int | None = None,
        partition: str = "gaussian",
        partition_k: int = 2,
        assignment_temperature: float = 1.0,
        readout: str = "eq17",
        residual_hierarchy: bool = False,
        cluster_scalars: bool = True,
        **kwargs: Any,
    ) -> None:
        _check_positive_ints(n_high_layers=n_high_layers, n_clusters=n_clusters)
        check_partition_arguments(partition, partition_k, assignment_temperature)
        check_readout(readout, residual_hierarchy, cluster_scalars)
        self.readout, self.residual_hierarchy = readout, residual_hierarchy
        self.cluster_scalars = cluster_scalars
        self.n_high_layers, self.n_clusters, self.pooling = n_high_layers, n_clusters, pooling
        self.sigma, self.beta, self.coord_hidden_dim = sigma, beta, coord_hidden_dim
        self.partition, self.partition_k = partition, partition_k
        self.assignment_temperature = float(assignment_temperature)
        super().__init__(observation_space, action_space, lr_schedule, layout=layout, **kwargs)

    @th.no_grad()
    def team_clusters(self, obs: th.Tensor) -> th.Tensor:
        """The cluster of every agent of each team state: the argmax of the team critic's soft
        assignment over the team graph (one graph per team, so the labels are shared by the team).

        :param obs: observation rows of whole teams, in agent order (row ``k * N + a``: agent ``a``)
        :return: ``(T, N)`` cluster indices
        :raises ValueError: the critic is not a team critic (``team_critic=False``)
        """
        if not isinstance(self.critic, TeamCritic):
            raise ValueError("team_clusters reads the team critic's assignment: the policy has team_critic=False")
        n = self.critic.team_size
        with th.no_grad():
            part = self._features(obs)[:, self._critic_slice]
            check_team_rows(part, self.critic.layout, n)
            P = self.critic.network.network.assignment(*self.critic.graph(part[::n]))
        return P[:, :n].argmax(-1)

    def partition_diagnostics(self, obs: th.Tensor, seed: int = 0) -> dict[str, float]:
        """What the actor's assignment learned on observation rows ``obs`` (no gradients):
        :meth:`~sb3_hepn.nn.heads.HEPNHead.partition_diagnostics` (the loss terms of
        ``partition``, the assignment's entropy, the clusters used, and the spatial coherence
        against a random partition of the same sizes), as floats.

        :param obs: observation rows (a sample: ``HEPNPPO`` logs at most 256 per update)
        :param seed: seed of the random partition
        """
        with th.no_grad():
            part = self._features(obs)[:, self._actor_slice]
            return {name: float(value) for name, value in self.actor.partition_diagnostics(part, seed).items()}

    def _head(self, layout: GraphLayout, out: str, team: bool = False) -> HEPNHead:
        return HEPNHead(layout, out, self.use_sin, team, **hepn_arguments(self, n_channels=2))


class EGNNPolicy(GraphPolicy):
    """Flat EGNN actor and critic (:class:`~sb3_hepn.nn.heads.EGNNHead`): HEPN's low-level EGN
    without the cluster/remap hierarchy, read out at the ego with one more message round.
    No auxiliary loss. O(2)-equivariant actor (unless ``use_sin``), invariant critic.

    :param observation_space: a 1-D ``Box`` of length ``layout.size``
    :param action_space: a 2-D ``Box`` (planar velocity)
    :param lr_schedule: learning-rate schedule of the actor
    :param layout: the observation layout (required; ``venv.layout``)
    :param coord_hidden_dim: hidden width of phi_x (None: ``message_dim``)
    :param kwargs: the shared graph arguments of :class:`GraphPolicy` (``n_layers=1``: HEPN's
        low-level EGN) and those of :class:`~sb3_hepn.policies.base.MAPPOPolicy`
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        layout: ObservationLayout | None = None,
        coord_hidden_dim: int | None = None,
        **kwargs: Any,
    ) -> None:
        self.coord_hidden_dim = coord_hidden_dim
        super().__init__(observation_space, action_space, lr_schedule, layout=layout, **kwargs)

    def _head(self, layout: GraphLayout, out: str, team: bool = False) -> EGNNHead:
        return EGNNHead(
            layout,
            out,
            self.hidden_dim,
            self.n_layers,
            self.message_dim,
            self.coord_hidden_dim,
            use_sin=self.use_sin,
            team=team,
        )


class GNNPolicy(GraphPolicy):
    """Message-passing GNN actor and critic on raw coordinates (:class:`~sb3_hepn.nn.heads.GNNHead`).

    Permutation-invariant in the observed (non-ego) nodes and translation-invariant (the graph
    is ego-centred), but **not** rotation/reflection-equivariant.

    :param observation_space: a 1-D ``Box`` of length ``layout.size``
    :param action_space: a 2-D ``Box`` (planar velocity)
    :param lr_schedule: learning-rate schedule of the actor
    :param layout: the observation layout (required; ``venv.layout``)
    :param n_layers: message-passing layers
    :param use_sin: also feed ``sin(theta)`` (default True: the network is not equivariant
        anyway, so it gets the whole observation, as the MLP does)
    :param kwargs: the other shared graph arguments of :class:`GraphPolicy` and those of
        :class:`~sb3_hepn.policies.base.MAPPOPolicy`
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        layout: ObservationLayout | None = None,
        n_layers: int = 2,
        use_sin: bool = True,
        **kwargs: Any,
    ) -> None:
        super().__init__(
            observation_space, action_space, lr_schedule, layout=layout, n_layers=n_layers, use_sin=use_sin, **kwargs
        )

    def _head(self, layout: GraphLayout, out: str, team: bool = False) -> GNNHead:
        return GNNHead(layout, out, self.hidden_dim, self.n_layers, self.message_dim, self.use_sin, team=team)

"""Baseline policies for comparison with HEPN, all trained by :class:`~sb3_hepn.HEPNPPO`.

Three :class:`~sb3_hepn.policies.MAPPOPolicy` subclasses, in the size class of
:class:`~sb3_hepn.policies.HEPNPolicy`'s defaults (graph nets: ``hidden_dim=64``,
``message_dim=16``), batched over rows and nodes:

- :class:`EGNNPolicy` -- HEPN's ablation: the same EGN layers as HEPN without the cluster /
  remap hierarchy, with an O(2)-equivariant readout at the ego. O(2)-equivariant actor,
  O(2)-invariant critic, translation- and permutation-invariant in the observed nodes.
- :class:`GNNPolicy` -- a message-passing GNN of the same size that consumes the *raw*
  coordinates as features (not equivariant; permutation-invariant in the observed nodes).
- :class:`ESPPolicy` -- ESP (Yu et al., ECAI 2023): the MAPPO MLP trained with random O(2)
  (and translation) augmentation and a consistency loss ``||mu(T s) - Q mu(s)||^2`` (and an
  invariance loss on the value). It rides on ``HEPNPPO``'s auxiliary loss, so the trainer's
  ``partition_coef`` multiplies it (keep ``partition_coef=1`` and tune ``consistency_coef``).

:data:`BASELINE_POLICIES` maps the class names to the classes.

All graph policies read the ego-centred graphs of :func:`sb3_hepn.nn.graph.observation_to_graph`
(node 0 the ego at the origin, so absolute positions never enter), and replace absent nodes'
``X`` and ``H`` by 0 on entry, so whatever an absent slot holds has exactly no influence
(decentralised execution: an agent outside the visual range is an absent slot). Their
critics default to :class:`~sb3_hepn.team_critic.TeamCritic`, as HEPN's (``team_critic=False``:
the ego-centred global graph of each row).
"""

from __future__ import annotations

import math
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import Schedule
from torch import Tensor, nn

from envs.layout import GraphLayout, ObservationLayout
from sb3_hepn.nn.egn import EGN, channel_pair_products, edge_weights
from sb3_hepn.nn.graph import Graph, node_feature_dim, observation_to_graph
from sb3_hepn.policies import MAPPOMlpPolicy, MAPPOPolicy, graph_critic
from sb3_hepn.symmetry import random_orthogonal, transform_observation

__all__ = [
    "BASELINE_POLICIES",
    "EGNNHead",
    "EGNNPolicy",
    "ESPActor",
    "ESPCritic",
    "ESPPolicy",
    "GNNHead",
    "GNNPolicy",
    "MPNNLayer",
]

_EPS = 1e-8


def _masked_graph(part: Tensor, layout: GraphLayout, use_sin: bool) -> Graph:
    """The graph of ``part`` with absent nodes' ``X``, ``H`` and edges set to exactly 0."""
    return _mask_graph(observation_to_graph(part, layout, use_sin))


def _mask_graph(graph: Graph) -> Graph:
    """``graph`` with absent nodes' ``X``, ``H`` and edges set to exactly 0."""
    X, H, A, mask = graph
    zero = th.zeros((), dtype=X.dtype, device=X.device)
    return Graph(th.where(mask[..., None, None], X, zero), th.where(mask[..., None], H, zero),
                 edge_weights(A, mask), mask)


def _init_split_first_layer(linears: tuple[nn.Linear, ...], fan_in: int) -> None:
    """nn.Linear's default init with the fan-in of the (virtual) concatenated input."""
    bound = 1.0 / math.sqrt(fan_in)
    for linear in linears:
        for p in linear.parameters():
            nn.init.uniform_(p, -bound, bound)


def _check_graph_args(name: str, action_space: spaces.Space, **ints: int) -> None:
    if action_space.shape != (2,):
        raise ValueError(f"{name} needs planar actions of shape (2,), got {action_space.shape}")
    for key, value in ints.items():
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{key} must be an integer >= 1, got {value!r}")


class _ReadoutHead(nn.Module):
    """A graph head read out at node 0 of each row's graph (:meth:`forward`) or at the first
    R nodes of given graphs (:meth:`node_values`, for :class:`~sb3_hepn.team_critic.TeamCritic`).
    Subclasses set ``layout`` and ``use_sin`` and implement ``_readout(masked graph, R) -> (B, R, out)``."""

    layout: GraphLayout
    use_sin: bool

    def _readout(self, graph: Graph, n_readout: int) -> Tensor:
        raise NotImplementedError

    def forward(self, part: Tensor) -> Tensor:
        """``(B, layout.size) -> (B, out)``: the action mean or the normalised value at the ego."""
        return self._readout(_masked_graph(part, self.layout, self.use_sin), 1)[:, 0]

    def node_values(self, graph: Graph, n_readout: int) -> Tensor:
        """``(B, n_readout, out)``: the outputs at the first ``n_readout`` nodes."""
        return self._readout(_mask_graph(graph), n_readout)


# ====================================================================== EGNN (flat, equivariant)
class EGNNHead(_ReadoutHead):
    """One graph part -> flat EGN -> equivariant action or invariant value at the ego.

    ::

        h^(0)        = Linear(LayerNorm(H))                  (invariant scalars only)
        X^(L), H^(L) = EGN(X^(0), h^(0), A)                  n_layers EGN layers, as HEPN's
        r_j   = X_j^(L) - X_0^(L)                            (C, n) per neighbour j of the ego
        m_0j  = psi_e(h_0^(L), h_j^(L), Gram(r_j), a_0j)     ego-centred messages, (B, M) only
        m_0   = sum_j a_0j m_0j / sum_j a_0j
        Xhat  = X_0^(L) - X_0^(0)                            the ego's coordinate update (C, n)
        s     = phi_o(Gram[Xhat, v_0], h_0^(L), m_0)

    Actor (``out="action"``)::

        a = sum_j a_0j sum_c psi_x(m_0j)_c r_j,c / sum_j a_0j  +  sum_c s_c Xhat_c  +  s_C v_0

    with ``s`` of size C + 1 and ``v_0`` the ego's input velocity. Critic (``out="value"``):
    ``s`` is a hidden-size vector (``phi_o`` ends in SiLU), ``V = Linear(s)``.

    Why it is exactly O(2)-equivariant: every vector term (``r_j``, ``Xhat``, ``v_0``) is a
    difference of equivariant positions/velocities or a velocity, so it maps to ``Q x``, and
    each is multiplied by a scalar built only from invariants (``h``, inner products, ``a``);
    translations cancel in the differences (and the graph is ego-centred anyway); the
    neighbour term is a mean over ``j``, so permuting the non-ego slots leaves it unchanged.
    The neighbour term keeps the action informative for an ego at the origin, where
    HEPN-style ``X^(L)_0 - X^(0)_0`` alone starts ~0 (phi_x's 1e-3 init).

    :param layout: the graph part this head reads
    :param out: ``"action"`` or ``"value"``
    :param hidden_dim: node feature size
    :param n_layers: EGN layers
    :param message_dim: edge message size (None: ``hidden_dim``)
    :param coord_hidden_dim: hidden width of phi_x (None: ``message_dim``)
    :param coord_init_gain: xavier gain of phi_x's last layer (EGNN: 1e-3)
    :param use_sin: also feed ``sin(theta)`` (SO(2)- instead of O(2)-equivariant)
    :param team: the head reads :func:`~sb3_hepn.nn.graph.team_graph` graphs (inside a
        :class:`~sb3_hepn.team_critic.TeamCritic`)

    The readout at node 0 generalises to any node ``i`` (``r_ij = X_j - X_i``, messages
    ``m_ij``): :meth:`node_values` reads the first R nodes at once.
    """

    def __init__(
        self,
        layout: GraphLayout,
        out: str,
        hidden_dim: int = 64,
        n_layers: int = 1,
        message_dim: int | None = 16,
        coord_hidden_dim: int | None = None,
        coord_init_gain: float = 1e-3,
        use_sin: bool = False,
        n_channels: int = 2,
        team: bool = False,
    ) -> None:
        super().__init__()
        if out not in ("action", "value"):
            raise ValueError(f"out must be 'action' or 'value', got {out!r}")
        self.layout, self.out, self.use_sin, self.n_channels = layout, out, use_sin, n_channels
        message_dim = message_dim or hidden_dim
        in_dim = node_feature_dim(layout, use_sin, team)
        self.norm = nn.LayerNorm(in_dim)
        self.embed = nn.Linear(in_dim, hidden_dim)
        self.egn = EGN(hidden_dim, n_layers, n_channels, coord_init_gain=coord_init_gain,
                       coord_hidden_dim=coord_hidden_dim, message_dim=message_dim)
        # ego-centred messages: split first layer u_i h_0 + u_j h_j + u_e e_0j (broadcast sums)
        self.register_buffer("pairs", th.triu_indices(n_channels, n_channels), persistent=False)
        self.register_buffer("ego_pairs", th.triu_indices(n_channels + 1, n_channels + 1), persistent=False)
        edge_in = self.pairs.shape[1] + 1
        self.u_i = nn.Linear(hidden_dim, message_dim)
        self.u_j = nn.Linear(hidden_dim, message_dim, bias=False)
        self.u_e = nn.Linear(edge_in, message_dim, bias=False)
        _init_split_first_layer((self.u_i, self.u_j, self.u_e), 2 * hidden_dim + edge_in)
        self.psi_e = nn.Sequential(nn.SiLU(), nn.Linear(message_dim, message_dim), nn.SiLU())
        readout_in = self.ego_pairs.shape[1] + hidden_dim + message_dim
        if out == "action":
            self.psi_x: nn.Module | None = nn.Linear(message_dim, n_channels)
            self.phi_o = nn.Sequential(nn.Linear(readout_in, hidden_dim), nn.SiLU(),
                                       nn.Linear(hidden_dim, n_channels + 1))
            self.phi_v: nn.Module | None = None
        else:
            self.psi_x = None
            self.phi_o = nn.Sequential(nn.Linear(readout_in, hidden_dim), nn.SiLU(),
                                       nn.Linear(hidden_dim, hidden_dim), nn.SiLU())
            self.phi_v = nn.Linear(hidden_dim, 1)
        self.last_auxiliary_loss: Tensor | None = None

    def _readout(self, graph: Graph, n_readout: int) -> Tensor:
        """Outputs at the first R nodes of a masked graph: ``(B, R, n)`` actions or ``(B, R, 1)`` values."""
        X0, H, A, mask = graph
        R = n_readout
        XL, HL = self.egn(X0, self.embed(self.norm(H)), A, mask)
        r = XL[:, None] - XL[:, :R, None]                                  # (B, R, M, C, n)
        w = A[:, :R]                                                       # (B, R, M), 0 on i=j and if absent
        denom = w.sum(-1, keepdim=True).clamp_min(_EPS)                    # (B, R, 1)
        e = th.cat([channel_pair_products(r, self.pairs), w[..., None]], -1)
        m = self.psi_e(self.u_i(HL[:, :R])[:, :, None] + self.u_j(HL)[:, None] + self.u_e(e))  # (B, R, M, msg)
        m0 = (w[..., None] * m).sum(2) / denom                             # (B, R, msg)
        xhat = XL[:, :R] - X0[:, :R]                                       # (B, R, C, n)
        v0 = X0[:, :R, 1:2]                                                # (B, R, 1, n) the node's velocity
        basis = th.cat([xhat, v0], 2)                                      # (B, R, C+1, n)
        s = self.phi_o(th.cat([channel_pair_products(basis, self.ego_pairs), HL[:, :R], m0], -1))
        if self.out == "value":
            assert self.phi_v is not None
            return self.phi_v(s)
        assert self.psi_x is not None
        coef = self.psi_x(m) * w[..., None]                                # (B, R, M, C)
        neighbours = (coef[..., None] * r).sum((2, 3)) / denom             # (B, R, n)
        return neighbours + (s[..., None] * basis).sum(2)


class EGNNPolicy(MAPPOPolicy):
    """Flat EGNN actor and critic: HEPN without the cluster/remap hierarchy (its ablation).

    See :class:`EGNNHead` for the networks and the equivariant readout. Actor and critic are
    independent; no auxiliary loss. O(2)-equivariant actor (unless ``use_sin``), invariant critic.

    :param observation_space: a 1-D ``Box`` of length ``layout.size``
    :param action_space: a 2-D ``Box`` (planar velocity)
    :param lr_schedule: learning-rate schedule of the actor
    :param layout: the observation layout (required; ``venv.layout``)
    :param hidden_dim: node feature size (HEPNPolicy's default 64)
    :param n_layers: EGN layers (default 1: HEPN's low-level EGN; the readout adds one
        ego-centred message round, where HEPN has its cluster graph)
    :param message_dim: edge message size (HEPNPolicy's default 16; None: ``hidden_dim``)
    :param coord_hidden_dim: hidden width of phi_x (None: ``message_dim``)
    :param use_sin: also feed ``sin(theta)`` (only SO(2)-equivariant then)
    :param team_critic: the critic is a :class:`~sb3_hepn.team_critic.TeamCritic` (one
        evaluation per team state), as HEPNPolicy's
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
        message_dim: int | None = 16,
        coord_hidden_dim: int | None = None,
        use_sin: bool = False,
        team_critic: bool = True,
        **kwargs: Any,
    ) -> None:
        _check_graph_args("EGNNPolicy", action_space, hidden_dim=hidden_dim, n_layers=n_layers)
        self.hidden_dim, self.n_layers, self.message_dim = hidden_dim, n_layers, message_dim
        self.coord_hidden_dim, self.use_sin, self.team_critic = coord_hidden_dim, use_sin, bool(team_critic)
        super().__init__(observation_space, action_space, lr_schedule, layout=layout, **kwargs)

    def _head(self, layout: GraphLayout, out: str, team: bool = False) -> EGNNHead:
        return EGNNHead(layout, out, self.hidden_dim, self.n_layers, self.message_dim,
                        self.coord_hidden_dim, use_sin=self.use_sin, team=team)

    def _build_actor_critic(self) -> tuple[nn.Module, nn.Module]:
        return self._head(self.layout.actor, "action"), graph_critic(self.layout, self.team_critic, self._head)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(dict(hidden_dim=self.hidden_dim, n_layers=self.n_layers, message_dim=self.message_dim,
                         coord_hidden_dim=self.coord_hidden_dim, use_sin=self.use_sin, team_critic=self.team_critic))
        return data



# ====================================================================== GNN (raw coordinates)
class MPNNLayer(nn.Module):
    """A plain message-passing layer on raw relative coordinates (not equivariant)::

        m_ij = phi_e(W_i h_i + W_j h_j + W_e [x_i - x_j (flattened), a_ij])
        h_i <- h_i + phi_h(h_i, sum_j a_ij m_ij / sum_j a_ij)        (present nodes only)

    The first layer is evaluated with broadcast sums (no (B, M, M, 2 hid + E) concatenation).

    :param hidden_dim: node feature size
    :param edge_dim: size of the edge features
    :param message_dim: message size (None: ``hidden_dim``)
    """

    def __init__(self, hidden_dim: int, edge_dim: int, message_dim: int | None = None) -> None:
        super().__init__()
        message_dim = message_dim or hidden_dim
        self.w_i = nn.Linear(hidden_dim, message_dim)
        self.w_j = nn.Linear(hidden_dim, message_dim, bias=False)
        self.w_e = nn.Linear(edge_dim, message_dim, bias=False)
        self.phi_e = nn.Sequential(nn.SiLU(), nn.Linear(message_dim, message_dim), nn.SiLU())
        self.phi_h = nn.Sequential(
            nn.Linear(hidden_dim + message_dim, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, hidden_dim))
        _init_split_first_layer((self.w_i, self.w_j, self.w_e), 2 * hidden_dim + edge_dim)

    def forward(self, H: Tensor, e: Tensor, w: Tensor, mask: Tensor) -> Tensor:
        """``H (B, M, hid)``, ``e (B, M, M, E)``, ``w (B, M, M)`` masked weights, ``mask (B, M)``."""
        m = self.phi_e(self.w_i(H)[:, :, None] + self.w_j(H)[:, None, :] + self.w_e(e))
        m_agg = (w[..., None] * m).sum(2) / w.sum(-1, keepdim=True).clamp_min(_EPS)
        return th.where(mask[..., None], H + self.phi_h(th.cat([H, m_agg], -1)), H)


class GNNHead(_ReadoutHead):
    """One graph part -> MPNN on raw coordinates -> ``Linear`` at the ego node.

    Node features ``[H, X flattened]`` (the ego-relative position and the velocity as plain
    numbers) -> LayerNorm -> Linear(hidden) -> ``n_layers`` :class:`MPNNLayer` with edge
    features ``[x_i - x_j (both channels, raw), a_ij]`` -> ``Linear(2)`` (actor, orthogonal
    gain 0.01 as the MLP baseline) or ``Linear(1)`` (critic, gain 1) at node 0.

    :param layout: the graph part this head reads
    :param out: ``"action"`` or ``"value"``
    :param out_dim: output size
    :param hidden_dim: node feature size
    :param n_layers: message-passing layers
    :param message_dim: message size (None: ``hidden_dim``)
    :param use_sin: also feed ``sin(theta)``
    :param team: the head reads :func:`~sb3_hepn.nn.graph.team_graph` graphs (inside a
        :class:`~sb3_hepn.team_critic.TeamCritic`; coordinates relative to the centroid)
    """

    def __init__(
        self,
        layout: GraphLayout,
        out_dim: int,
        hidden_dim: int = 64,
        n_layers: int = 2,
        message_dim: int | None = 16,
        use_sin: bool = True,
        out_gain: float = 1.0,
        n_channels: int = 2,
        team: bool = False,
    ) -> None:
        super().__init__()
        self.layout, self.use_sin = layout, use_sin
        in_dim = node_feature_dim(layout, use_sin, team) + 2 * n_channels
        self.norm = nn.LayerNorm(in_dim)
        self.embed = nn.Linear(in_dim, hidden_dim)
        self.layers = nn.ModuleList(MPNNLayer(hidden_dim, 2 * n_channels + 1, message_dim) for _ in range(n_layers))
        self.head = nn.Linear(hidden_dim, out_dim)
        nn.init.orthogonal_(self.head.weight, gain=out_gain)
        nn.init.zeros_(self.head.bias)
        self.last_auxiliary_loss: Tensor | None = None

    def _readout(self, graph: Graph, n_readout: int) -> Tensor:
        X, H, w, mask = graph
        Xf = X.flatten(-2)                                                 # (B, M, 2C) raw numbers
        h = self.embed(self.norm(th.cat([H, Xf], -1)))
        e = th.cat([Xf[:, :, None] - Xf[:, None, :], w[..., None]], -1)    # (B, M, M, 2C + 1)
        for layer in self.layers:
            h = layer(h, e, w, mask)
        return self.head(h[:, :n_readout])


class GNNPolicy(MAPPOPolicy):
    """Non-equivariant message-passing GNN actor and critic on raw coordinates (see :class:`GNNHead`).

    Permutation-invariant in the observed (non-ego) nodes and translation-invariant (the
    graph is ego-centred), but **not** rotation/reflection-equivariant.

    :param observation_space: a 1-D ``Box`` of length ``layout.size``
    :param action_space: a 2-D ``Box`` (planar velocity)
    :param lr_schedule: learning-rate schedule of the actor
    :param layout: the observation layout (required; ``venv.layout``)
    :param hidden_dim: node feature size (HEPNPolicy's default 64)
    :param n_layers: message-passing layers (2)
    :param message_dim: message size (HEPNPolicy's default 16; None: ``hidden_dim``)
    :param use_sin: also feed ``sin(theta)`` (default True: the network is not equivariant
        anyway, so it gets the whole observation, as the MLP does)
    :param team_critic: the critic is a :class:`~sb3_hepn.team_critic.TeamCritic` (one
        evaluation per team state, coordinates relative to the team's centroid)
    :param kwargs: the remaining arguments of :class:`MAPPOPolicy`
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        layout: ObservationLayout | None = None,
        hidden_dim: int = 64,
        n_layers: int = 2,
        message_dim: int | None = 16,
        use_sin: bool = True,
        team_critic: bool = True,
        **kwargs: Any,
    ) -> None:
        _check_graph_args("GNNPolicy", action_space, hidden_dim=hidden_dim, n_layers=n_layers)
        self.hidden_dim, self.n_layers, self.message_dim, self.use_sin = hidden_dim, n_layers, message_dim, use_sin
        self.team_critic = bool(team_critic)
        super().__init__(observation_space, action_space, lr_schedule, layout=layout, **kwargs)

    def _head(self, layout: GraphLayout, out: str, team: bool = False) -> GNNHead:
        out_dim, gain = (self.action_dim, 0.01) if out == "action" else (1, 1.0)
        return GNNHead(layout, out_dim, hidden_dim=self.hidden_dim, n_layers=self.n_layers,
                       message_dim=self.message_dim, use_sin=self.use_sin, out_gain=gain, team=team)

    def _build_actor_critic(self) -> tuple[nn.Module, nn.Module]:
        return self._head(self.layout.actor, "action"), graph_critic(self.layout, self.team_critic, self._head)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(dict(hidden_dim=self.hidden_dim, n_layers=self.n_layers, message_dim=self.message_dim,
                         use_sin=self.use_sin, team_critic=self.team_critic))
        return data


# ====================================================================== ESP (MLP + symmetry prior)
class _ESPModule(nn.Module):
    """An MLP on one graph part plus a consistency loss on a randomly transformed copy."""

    def __init__(self, net: nn.Module, layout: GraphLayout, coef: float, translation_std: float,
                 reflections: bool) -> None:
        super().__init__()
        self.net = net
        self.part_layout = ObservationLayout(actor=layout)  # a row holding this part only
        self.coef, self.translation_std, self.reflections = float(coef), float(translation_std), reflections
        self.last_auxiliary_loss: Tensor | None = None

    def _transformed(self, part: Tensor) -> tuple[Tensor, Tensor]:
        batch = part.shape[0]
        q = random_orthogonal(batch, reflections=self.reflections).to(device=part.device, dtype=part.dtype)
        t = self.translation_std * th.randn(batch, 2, device=part.device, dtype=part.dtype)
        return transform_observation(part, self.part_layout, q, t), q

    def _consistency(self, out: Tensor, out_t: Tensor, q: Tensor) -> Tensor:
        raise NotImplementedError

    def forward(self, part: Tensor) -> Tensor:
        out = self.net(part)
        self.last_auxiliary_loss = None
        if self.coef > 0 and th.is_grad_enabled():
            part_t, q = self._transformed(part)
            self.last_auxiliary_loss = self.coef * self._consistency(out, self.net(part_t), q)
        return out


class ESPActor(_ESPModule):
    """ESP actor: ``mu(s)``; while gradients are enabled also
    ``last_auxiliary_loss = coef * mean_rows ||mu(T s) - Q mu(s)||^2`` with ``T s = Q s + t``,
    one random ``Q`` in O(2) (rotations, and reflections if ``reflections``) and ``t`` per row.
    Gradients flow through both terms."""

    def _consistency(self, out: Tensor, out_t: Tensor, q: Tensor) -> Tensor:
        return (out_t - th.einsum("bij,bj->bi", q, out)).pow(2).sum(-1).mean()


class ESPCritic(_ESPModule):
    """ESP critic: ``V(s)``; while gradients are enabled also
    ``last_auxiliary_loss = coef * mean_rows (V(T s) - V(s))^2`` (normalised value units)."""

    def _consistency(self, out: Tensor, out_t: Tensor, q: Tensor) -> Tensor:
        return (out_t - out).pow(2).sum(-1).mean()


class ESPPolicy(MAPPOMlpPolicy):
    """ESP (Yu et al., ECAI 2023): the MAPPO MLP (:class:`~sb3_hepn.policies.MAPPOMlpPolicy`,
    same architecture and defaults) with a symmetry-consistency loss on random O(2) and
    translation augmentations of the observation.

    In each forward pass with gradients enabled (the trainer's), the actor also evaluates
    a randomly rotated/reflected and translated copy ``T s`` of its observation (one random
    transformation per row, :func:`~sb3_hepn.symmetry.transform_observation`) and sets
    ``last_auxiliary_loss = consistency_coef * mean ||mu(T s) - Q mu(s)||^2``; the critic
    sets ``value_consistency_coef * mean (V(T s) - V(s))^2``. :class:`~sb3_hepn.HEPNPPO` adds
    ``partition_coef`` times their sum to the loss, so **partition_coef multiplies these
    coefficients** (keep it at its default 1). Rollouts (``no_grad``) cost nothing extra.
    The augmented copies only enter the consistency terms; PPO's losses use the real data.

    :param observation_space: a 1-D ``Box`` of length ``layout.size``
    :param action_space: a 2-D ``Box`` (planar velocity)
    :param lr_schedule: learning-rate schedule of the actor
    :param layout: the observation layout (required)
    :param consistency_coef: weight of the actor's equivariance consistency loss (0: none)
    :param value_consistency_coef: weight of the critic's invariance consistency loss (0: none)
    :param translation_std: standard deviation of the random translation of positions
        (world units; 0: rotations/reflections only)
    :param reflections: augment with reflections as well as rotations
    :param kwargs: the remaining arguments of :class:`MAPPOMlpPolicy` (``net_arch`` ...)
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        layout: ObservationLayout | None = None,
        consistency_coef: float = 1.0,
        value_consistency_coef: float = 1.0,
        translation_std: float = 1.0,
        reflections: bool = True,
        **kwargs: Any,
    ) -> None:
        if action_space.shape != (2,):
            raise ValueError(f"ESPPolicy needs planar actions of shape (2,), got {action_space.shape}")
        for name, value in (("consistency_coef", consistency_coef), ("value_consistency_coef", value_consistency_coef),
                            ("translation_std", translation_std)):
            if not value >= 0:
                raise ValueError(f"{name} must be >= 0, got {value!r}")
        self.consistency_coef, self.value_consistency_coef = float(consistency_coef), float(value_consistency_coef)
        self.translation_std, self.reflections = float(translation_std), bool(reflections)
        super().__init__(observation_space, action_space, lr_schedule, layout=layout, **kwargs)

    def _build_actor_critic(self) -> tuple[nn.Module, nn.Module]:
        actor_net, critic_net = super()._build_actor_critic()
        critic_layout = self.layout.critic if self.layout.critic is not None else self.layout.actor
        actor = ESPActor(actor_net, self.layout.actor, self.consistency_coef, self.translation_std, self.reflections)
        critic = ESPCritic(critic_net, critic_layout, self.value_consistency_coef, self.translation_std,
                           self.reflections)
        return actor, critic

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(dict(consistency_coef=self.consistency_coef, value_consistency_coef=self.value_consistency_coef,
                         translation_std=self.translation_std, reflections=self.reflections))
        return data


#: class name -> class, for configs and ``HEPNPPO.policy_aliases``
BASELINE_POLICIES: dict[str, type[MAPPOPolicy]] = {
    "EGNNPolicy": EGNNPolicy,
    "GNNPolicy": GNNPolicy,
    "ESPPolicy": ESPPolicy,
}

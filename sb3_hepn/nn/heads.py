"""Graph heads: one graph part of an observation row -> graph -> network -> outputs at its nodes.

Every graph policy's actor and critic is a :class:`GraphHead`. A head reads one graph part
(:mod:`envs.layout`) of each row, builds its graph (:func:`~sb3_hepn.nn.graph.observation_to_graph`;
node 0 the ego at the origin), masks absent nodes (:func:`~sb3_hepn.nn.egn.mask_graph`: an agent
outside the visual range has exactly no influence) and reads its network out at node 0
(:meth:`GraphHead.forward`), or at the first R nodes of given graphs (:meth:`GraphHead.node_values`,
for :class:`~sb3_hepn.policies.team_critic.TeamCritic`). Subclasses implement :meth:`GraphHead.node_outputs`,
and a head with an auxiliary loss :meth:`GraphHead.node_outputs_and_losses`; the ``..._and_losses``
variants return ``(outputs, {name: unweighted loss})``, the plain ones the outputs alone.

- :class:`HEPNHead`: HEPN (:class:`~sb3_hepn.nn.hepn.HEPN`); its loss is the partition loss;
- :class:`EGNNHead`: flat EGN layers with an equivariant readout (HEPN without the hierarchy);
- :class:`GNNHead`: message passing on raw coordinates (not equivariant).
"""

from __future__ import annotations

import torch as th
from torch import Tensor, nn

from envs.layout import GraphLayout
from sb3_hepn.nn.egn import (
    EGN,
    MPNNLayer,
    channel_pair_products,
    init_split_linear,
    mask_graph,
    split_first_layer,
    weighted_mean,
)
from sb3_hepn.nn.graph import Graph, node_feature_dim, node_type_indices, observation_to_graph
from sb3_hepn.nn.hepn import HEPN
from sb3_hepn.nn.hierarchy import (
    assignment_entropy,
    clusters_used,
    hard_assignment,
    random_partition_like,
    spatial_coherence,
)

OUTS = ("action", "value")


def radial_squash(vectors: Tensor, radius: float) -> Tensor:
    """``v * radius * tanh(|v| / radius) / |v|``: the same direction, a norm below ``radius``.

    A function of the norm times the vector, so it commutes with rotations and reflections: an
    equivariant mean stays equivariant, inside the disc where the action box clips nothing.

    :param vectors: (..., n)
    :param radius: the bound on the norm
    """
    norm = vectors.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return vectors * (radius * th.tanh(norm / radius) / norm)


class GraphHead(nn.Module):
    """Base of the graph heads (see the module docstring).

    :param layout: the graph part this head reads
    :param out: ``"action"`` (a planar mean velocity, equivariant for HEPN and EGNN) or
        ``"value"`` (a normalised value)
    :param use_sin: feed the pseudo-scalar ``sin(theta)`` (SO(2)- instead of O(2)-equivariant)
    :param team: the head reads :func:`~sb3_hepn.nn.graph.team_graph` graphs (inside a
        :class:`~sb3_hepn.policies.team_critic.TeamCritic`), whose node features differ
    """

    def __init__(self, layout: GraphLayout, out: str, use_sin: bool = False, team: bool = False) -> None:
        super().__init__()
        if out not in OUTS:
            raise ValueError(f"out must be one of {OUTS}, got {out!r}")
        self.layout, self.out, self.use_sin = layout, out, use_sin
        self.in_dim = node_feature_dim(layout, use_sin, team)
        #: bound the action mean's norm with :func:`radial_squash` (``None``: unbounded)
        self.mean_radius: float | None = None

    def node_outputs(self, graph: Graph, n_readout: int) -> Tensor:
        """``(B, R, out_dim)``: the outputs at the first ``R = n_readout`` nodes of a masked graph."""
        raise NotImplementedError

    def node_outputs_and_losses(self, graph: Graph, n_readout: int) -> tuple[Tensor, dict[str, Tensor]]:
        """:meth:`node_outputs` and the head's auxiliary losses (none by default)."""
        return self.node_outputs(graph, n_readout), {}

    def forward_with_losses(self, part: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """``(B, layout.size) -> (B, out_dim)``: the action mean or the normalised value at the
        ego, and the auxiliary losses of this pass."""
        out, losses = self.node_values_and_losses(observation_to_graph(part, self.layout, self.use_sin), 1)
        out = out[:, 0]
        if self.mean_radius is not None and self.out == "action":
            out = radial_squash(out, self.mean_radius)
        return out, losses

    def forward(self, part: Tensor) -> Tensor:
        """:meth:`forward_with_losses` without the losses."""
        return self.forward_with_losses(part)[0]

    def node_values_and_losses(self, graph: Graph, n_readout: int) -> tuple[Tensor, dict[str, Tensor]]:
        """``(B, n_readout, out_dim)``: the outputs at the first ``n_readout`` nodes of ``graph``,
        and the auxiliary losses."""
        return self.node_outputs_and_losses(mask_graph(graph), n_readout)

    def node_values(self, graph: Graph, n_readout: int) -> Tensor:
        """:meth:`node_values_and_losses` without the losses."""
        return self.node_values_and_losses(graph, n_readout)[0]


class HEPNHead(GraphHead):
    """HEPN on one graph part; its auxiliary loss is the partition loss (Eq. 11, ``"partition_loss"``),
    computed only while gradients are enabled (training, not rollouts), and never with
    ``partition="none"`` (then the head returns no loss).

    The type of every node (:func:`~sb3_hepn.nn.graph.node_type_indices` of ``layout``) is a
    buffer (not saved in the state dict) passed to HEPN's forward for ``partition="task"``.

    :param layout: the graph part this head reads
    :param out: ``"action"`` (Eq. 17) or ``"value"`` (``phi_V``)
    :param use_sin: feed ``sin(theta)``
    :param team: the head reads team graphs
    :param hepn_kwargs: the arguments of :class:`~sb3_hepn.nn.hepn.HEPN` after ``node_in_dim``
        (``partition``, ``partition_k``, ``assignment_temperature`` among them)
    """

    def __init__(self, layout: GraphLayout, out: str, use_sin: bool = False, team: bool = False, **hepn_kwargs) -> None:
        super().__init__(layout, out, use_sin, team)
        self.network = HEPN(self.in_dim, out=out, **hepn_kwargs)
        self.register_buffer("node_types", node_type_indices(layout), persistent=False)

    def node_outputs_and_losses(self, graph: Graph, n_readout: int) -> tuple[Tensor, dict[str, Tensor]]:
        out = self.network(*graph, readout_nodes=n_readout, node_types=self.node_types)
        losses = {} if out.partition_loss is None else {"partition_loss": out.partition_loss}
        return (out.node_action if self.out == "action" else out.node_value), losses

    def graph(self, part: Tensor) -> Graph:
        """The masked graph of each row of ``part`` (B, layout.size), as :meth:`forward` builds it."""
        return mask_graph(observation_to_graph(part, self.layout, self.use_sin))

    def partition_diagnostics(self, part: Tensor, seed: int = 0) -> dict[str, Tensor]:
        """What the assignment ``P`` of the rows ``part`` (B, layout.size) learned, as scalars:

        - ``cut``, ``orth``, ``loss``: the partition loss's terms and ``cut + beta orth``, means
          over the rows (not for ``partition="none"``);
        - ``entropy``: the mean entropy of a present node's assignment, in units of ``log K``;
        - ``clusters_used``: the mean over rows of the clusters that the hard assignment
          (``argmax_k P``) gives at least one present node;
        - ``coherence``: :func:`~sb3_hepn.nn.hierarchy.spatial_coherence` of the hard assignment
          (mean distance within a cluster / between clusters, pooled over the rows), and
          ``coherence_random`` the same for a random partition with the same cluster sizes
          (shuffled with ``seed``); lower than random: spatially coherent clusters.

        Reads the network up to the assignment only; call it without gradients.
        """
        X, H, A, mask = self.graph(part)
        network = self.network
        P = network.assignment(X, H, A, mask)
        stats: dict[str, Tensor] = {}
        if network.partition != "none":
            cut, orth = network.partition_terms(P, X, A, mask, self.node_types)
            stats.update(cut=cut.mean(), orth=orth.mean(), loss=(cut + network.beta * orth).mean())
        labels = hard_assignment(P, mask)
        generator = th.Generator(device=P.device).manual_seed(seed)
        positions = X[:, :, 0]
        stats.update(
            entropy=assignment_entropy(P, mask).mean(),
            clusters_used=clusters_used(labels, P.shape[-1]).to(P.dtype).mean(),
            coherence=spatial_coherence(positions, labels),
            coherence_random=spatial_coherence(positions, random_partition_like(labels, generator)),
        )
        return stats

    def node_outputs(self, graph: Graph, n_readout: int) -> Tensor:
        return self.node_outputs_and_losses(graph, n_readout)[0]


class EGNNHead(GraphHead):
    """Flat EGN -> equivariant action or invariant value at the readout nodes::

        h^(0)        = Linear(LayerNorm(H))                  (invariant scalars only)
        X^(L), H^(L) = EGN(X^(0), h^(0), A)                  n_layers EGN layers, as HEPN's
        r_ij  = X_j^(L) - X_i^(L)                            (C, n) per neighbour j of node i
        m_ij  = psi_e(h_i^(L), h_j^(L), Gram(r_ij), a_ij)    messages to the readout nodes only
        m_i   = sum_j a_ij m_ij / sum_j a_ij
        Xhat  = X_i^(L) - X_i^(0)                            the node's coordinate update (C, n)
        s     = phi_o(Gram[Xhat, v_i], h_i^(L), m_i)

    Actor (``out="action"``)::

        a = sum_j a_ij sum_c psi_x(m_ij)_c r_ij,c / sum_j a_ij  +  sum_c s_c Xhat_c  +  s_C v_i

    with ``s`` of size C + 1 and ``v_i`` the node's input velocity. Critic (``out="value"``):
    ``s`` is a hidden-size vector (``phi_o`` ends in SiLU), ``V = Linear(s)``.

    Exactly O(2)-equivariant: every vector term (``r_ij``, ``Xhat``, ``v_i``) is a difference of
    equivariant positions or a velocity, each multiplied by a scalar built from invariants only;
    translations cancel in the differences; the neighbour term is a mean over ``j``, so
    permuting the other slots changes nothing. The neighbour term keeps the action informative
    for an ego at the origin, where ``X^(L)_0 - X^(0)_0`` alone starts near 0 (phi_x's 1e-3 init).

    :param layout: the graph part this head reads
    :param out: ``"action"`` or ``"value"``
    :param hidden_dim: node feature size
    :param n_layers: EGN layers
    :param message_dim: edge message size (None: ``hidden_dim``)
    :param coord_hidden_dim: hidden width of phi_x (None: ``message_dim``)
    :param coord_init_gain: xavier gain of phi_x's last layer (EGNN: 1e-3)
    :param use_sin: feed ``sin(theta)``
    :param n_channels: C, vector channels per node (position, velocity)
    :param team: the head reads team graphs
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
        super().__init__(layout, out, use_sin, team)
        message_dim = message_dim or hidden_dim
        self.norm = nn.LayerNorm(self.in_dim)
        self.embed = nn.Linear(self.in_dim, hidden_dim)
        self.egn = EGN(
            hidden_dim,
            n_layers,
            n_channels,
            coord_init_gain=coord_init_gain,
            coord_hidden_dim=coord_hidden_dim,
            message_dim=message_dim,
        )
        self.register_buffer("pairs", th.triu_indices(n_channels, n_channels), persistent=False)
        self.register_buffer("ego_pairs", th.triu_indices(n_channels + 1, n_channels + 1), persistent=False)
        edge_in = self.pairs.shape[1] + 1
        # messages to the readout nodes: first layer u_i h_i + u_j h_j + u_e e_ij
        self.u_i = nn.Linear(hidden_dim, message_dim)
        self.u_j = nn.Linear(hidden_dim, message_dim, bias=False)
        self.u_e = nn.Linear(edge_in, message_dim, bias=False)
        init_split_linear((self.u_i, self.u_j, self.u_e), 2 * hidden_dim + edge_in)
        self.psi_e = nn.Sequential(nn.SiLU(), nn.Linear(message_dim, message_dim), nn.SiLU())
        readout_in = self.ego_pairs.shape[1] + hidden_dim + message_dim
        self.psi_x = nn.Linear(message_dim, n_channels) if out == "action" else None
        if out == "action":
            self.phi_o = nn.Sequential(
                nn.Linear(readout_in, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, n_channels + 1)
            )
        else:
            self.phi_o = nn.Sequential(
                nn.Linear(readout_in, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, hidden_dim), nn.SiLU()
            )
        self.phi_v = nn.Linear(hidden_dim, 1) if out == "value" else None

    def node_outputs(self, graph: Graph, n_readout: int) -> Tensor:
        X0, H, A, mask = graph
        R = n_readout
        XL, HL = self.egn(X0, self.embed(self.norm(H)), A, mask)
        r = XL[:, None] - XL[:, :R, None]  # (B, R, M, C, n)
        w = A[:, :R]  # (B, R, M), 0 on i=j and if absent
        e = th.cat([channel_pair_products(r, self.pairs), w[..., None]], -1)
        m = self.psi_e(split_first_layer(self.u_i, self.u_j, self.u_e, HL[:, :R], HL, e))  # (B, R, M, msg)
        xhat = XL[:, :R] - X0[:, :R]  # (B, R, C, n)
        basis = th.cat([xhat, X0[:, :R, 1:2]], 2)  # (B, R, C+1, n) with the velocity
        s = self.phi_o(th.cat([channel_pair_products(basis, self.ego_pairs), HL[:, :R], weighted_mean(w, m)], -1))
        if self.phi_v is not None:
            return self.phi_v(s)
        neighbours = weighted_mean(w, (self.psi_x(m)[..., None] * r).sum(3))  # (B, R, n)
        return neighbours + (s[..., None] * basis).sum(2)


class GNNHead(GraphHead):
    """Message passing on raw coordinates -> ``Linear`` at the readout nodes (not equivariant).

    Node features ``[H, X flattened]`` (the ego-relative position and the velocity as plain
    numbers) -> LayerNorm -> Linear(hidden) -> ``n_layers`` :class:`~sb3_hepn.nn.egn.MPNNLayer`
    with edge features ``[x_i - x_j (both channels, raw), a_ij]`` -> ``Linear(2)`` (actor,
    orthogonal gain 0.01 as the MLP baseline) or ``Linear(1)`` (critic, gain 1).

    :param layout: the graph part this head reads
    :param out: ``"action"`` or ``"value"``
    :param hidden_dim: node feature size
    :param n_layers: message-passing layers
    :param message_dim: message size (None: ``hidden_dim``)
    :param use_sin: feed ``sin(theta)``
    :param n_channels: C, vector channels per node
    :param team: the head reads team graphs (coordinates relative to the team's centroid)
    """

    def __init__(
        self,
        layout: GraphLayout,
        out: str,
        hidden_dim: int = 64,
        n_layers: int = 2,
        message_dim: int | None = 16,
        use_sin: bool = True,
        n_channels: int = 2,
        team: bool = False,
    ) -> None:
        super().__init__(layout, out, use_sin, team)
        in_dim = self.in_dim + 2 * n_channels
        self.norm = nn.LayerNorm(in_dim)
        self.embed = nn.Linear(in_dim, hidden_dim)
        self.layers = nn.ModuleList(MPNNLayer(hidden_dim, 2 * n_channels + 1, message_dim) for _ in range(n_layers))
        out_dim, gain = (2, 0.01) if out == "action" else (1, 1.0)
        self.head = nn.Linear(hidden_dim, out_dim)
        nn.init.orthogonal_(self.head.weight, gain=gain)
        nn.init.zeros_(self.head.bias)

    def node_outputs(self, graph: Graph, n_readout: int) -> Tensor:
        X, H, w, mask = graph
        Xf = X.flatten(-2)  # (B, M, 2C) raw numbers
        h = self.embed(self.norm(th.cat([H, Xf], -1)))
        e = th.cat([Xf[:, :, None] - Xf[:, None, :], w[..., None]], -1)  # (B, M, M, 2C + 1)
        for layer in self.layers:
            h = layer(h, e, w, mask)
        return self.head(h[:, :n_readout])

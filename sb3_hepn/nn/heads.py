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
from sb3_hepn.nn.egn import EGN, MPNNLayer, mask_graph
from sb3_hepn.nn.graph import Graph, node_feature_dim, node_type_indices, observation_to_graph
from sb3_hepn.nn.hepn import HEPN
from sb3_hepn.nn.hierarchy import (
    assignment_entropy,
    clusters_used,
    hard_assignment,
    random_partition_like,
    spatial_coherence,
)
from sb3_hepn.nn.readout import NeighbourReadout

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
          (shuffled with ``seed``); lower than random: spatially coherent clusters;
        - ``gate_x``, ``gate_h``: with ``residual_hierarchy``, the gates of the cluster vectors and
          scalars (0: the hierarchy does not enter the outputs; ``gate_h`` only with ``cluster_scalars``).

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
        if network.hierarchy_gate is not None:
            stats.update(zip(("gate_x", "gate_h"), network.hierarchy_gate))
        return stats

    def node_outputs(self, graph: Graph, n_readout: int) -> Tensor:
        return self.node_outputs_and_losses(graph, n_readout)[0]


class EGNNHead(GraphHead):
    """Flat EGN -> equivariant action or invariant value at the readout nodes::

        h^(0)        = Linear(LayerNorm(H))                  (invariant scalars only)
        X^(L), H^(L) = EGN(X^(0), h^(0), A)                  n_layers EGN layers, as HEPN's
        out          = NeighbourReadout(X^(L), H^(L), A, basis=[X_i^(L) - X_i^(0), v_i])

    :class:`~sb3_hepn.nn.readout.NeighbourReadout` sends one more message round to the readout
    nodes; the actor's action is its neighbour term plus a combination of the node's coordinate
    update and its input velocity ``v_i``; the critic's value ``phi_v`` of its invariant features.
    Exactly O(2)-equivariant (actor) and invariant (critic).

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
        # basis [Xhat, v]: the node's coordinate update and its input velocity
        self.readout = NeighbourReadout(hidden_dim, message_dim, n_channels, n_channels + 1, out=out)
        self._register_load_state_dict_pre_hook(_readout_keys_hook)

    def node_outputs(self, graph: Graph, n_readout: int) -> Tensor:
        X0, H, A, mask = graph
        XL, HL = self.egn(X0, self.embed(self.norm(H)), A, mask)
        R = n_readout
        basis = th.cat([XL[:, :R] - X0[:, :R], X0[:, :R, 1:2]], 2)  # (B, R, C+1, n)
        return self.readout(XL, HL, A, basis)


#: the readout's parameters, which EGNNHead held itself before :class:`NeighbourReadout`
_READOUT_PARAMETERS = ("u_i.", "u_j.", "u_e.", "psi_e.", "psi_x.", "phi_o.", "phi_v.")


def _readout_keys_hook(state_dict: dict, prefix: str, *args) -> None:
    """Load a state dict saved before the readout moved into ``EGNNHead.readout`` (same tensors)."""
    for key in [k for k in state_dict if k.startswith(prefix)]:
        if key[len(prefix) :].startswith(_READOUT_PARAMETERS):
            state_dict[prefix + "readout." + key[len(prefix) :]] = state_dict.pop(key)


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

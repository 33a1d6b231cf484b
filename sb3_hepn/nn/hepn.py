"""HEPN: EGN -> ECM -> high-level EGN -> ERM -> action module (docs/method.md; HEPN Sections 4.1 to 4.3).

::

    h^(0)        = Linear(LayerNorm(H))                 feature normalisation on scalars only
    X^(L), H^(L) = EGN_low(X^(0), h^(0), A)
    P, G_high    = ECM(X^(L), H^(L), A)
    G_high^(L)   = EGN_high(G_high)                     own parameters
    X_map, H_map = ERM(P, G_high^(L))
    H_out        = phi_o(Gram[Xhat, Xhat_map], H^(L), H_map)          Eq. 16
    a            = sum_c (X_map,c - X_c^(0)) H_out,c                   Eq. 17 (actor)
    V            = phi_V(H_out)                                        critic
    Q            = phi_Q(H_out, ||a||_2)                               off-policy critic

with ``Xhat = X^(L) - X^(0)`` and ``Xhat_map = X_map - X^(0)``.

``readout="neighbours"`` replaces Eq. 16 and 17 by the flat EGN's readout
(:class:`~sb3_hepn.nn.readout.NeighbourReadout`) on the low-level graph, with the remapped
clusters as more basis vectors and scalars::

    a = mean_j sum_c psi_x(m_ij)_c (X_j,c^(L) - X_i,c^(L))  +  sum_b s_b [Xhat, v, Xhat_map]_b

Eq. 17 alone puts the action in the span of ``Xhat_map``, the ego's soft mix of cluster
centroids: with K clusters, the command can point only where the clusters the ego belongs to
are. The neighbour readout keeps every direction the flat EGN has and adds the hierarchy's.

``residual_hierarchy=True`` (with the neighbour readout) makes the hierarchy a residual branch of
the flat EGN::

    Xhat_map <- g_x Xhat_map,   H_map <- g_h H_map,   g_x = g_h = 0 at initialisation
    L_part   = L(P(H^(L) detached))                    trains the assignment head phi_p alone

so the untrained network is the flat EGN's (the clusters enter as zeros, and the readout's first
layer is drawn with the fan-in of its live inputs, as the flat EGN's is), the gates grow only
where the policy gradient finds the clusters useful, and the partition loss shapes the
assignment without reshaping the low-level features the readout relies on. The gates are
scalars: every symmetry is kept.

``cluster_scalars=False`` (with the neighbour readout) leaves ``H_map`` out of the readout: the
hierarchy adds only the cluster vectors ``Xhat_map`` (with ``residual_hierarchy``, behind ``g_x``
alone). What it scores against the other readouts: docs/results.md, "The partition options".

Decisions (where the paper leaves room; docs/method.md, "What is reconstructed"):

- the heads are evaluated at node 0 (the ego) only, unless ``readout_nodes`` asks for more
  (the team critic reads the value of every agent of one team graph);
- absent nodes' ``X`` and ``H`` are replaced by 0 on entry, so whatever they hold has
  exactly no influence (bit for bit). A node that is present but has no edges still takes
  part in the ECM pooling, so "outside the visual range" must be expressed by the mask;
- the partition loss uses the *input* positions ``X^(0)`` (channel 0) and the masked ``A``
  (and, for ``partition="task"``, the node types): it scores the assignment against the
  physical layout, not against learned coordinates. ``partition`` selects it (one of
  :data:`~sb3_hepn.nn.hierarchy.PARTITIONS`; what each optimises: :mod:`sb3_hepn.nn.hierarchy`);
  ``"none"`` computes none;
- critic: ``phi_o`` is Linear-SiLU-Linear-SiLU to ``hidden_dim`` features, ``phi_V`` one
  Linear; the actor's ``phi_o`` ends linearly in C coefficients (Eq. 17 unbounded; SB3
  clips actions);
- the edge and Gram invariants enter the MLPs unscaled (as in EGNN): keep the coordinates
  O(1), e.g. by dividing X by the visual range (a scalar factor keeps every symmetry).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from sb3_hepn.nn.egn import EGN, channel_pair_products, mask_graph
from sb3_hepn.nn.graph import Graph
from sb3_hepn.nn.hierarchy import (
    EquivariantClusterModule,
    check_partition_arguments,
    partition_loss_terms,
    remap,
)
from sb3_hepn.nn.readout import NeighbourReadout

OUTPUTS = ("action", "value", "q")
#: the heads: Eq. 16 and 17 (the paper's), or the flat EGN's neighbour readout with the clusters added
READOUTS = ("eq17", "neighbours")


def check_readout(readout: str, residual_hierarchy: bool = False, cluster_scalars: bool = True) -> None:
    """Refuse a readout that is not one of :data:`READOUTS`, or a residual hierarchy or a readout
    without the cluster scalars other than the neighbour readout (Eq. 17's action is the
    hierarchy's alone: gated to 0 it would be 0; Eq. 16 reads ``H_map``), in one line."""
    if readout not in READOUTS:
        raise ValueError(f"readout must be one of {READOUTS}, got {readout!r}")
    for name, value in (("residual_hierarchy", residual_hierarchy), ("cluster_scalars", cluster_scalars)):
        if not isinstance(value, bool):
            raise ValueError(f"{name} must be true or false, got {value!r}")
    if residual_hierarchy and readout != "neighbours":
        raise ValueError(f"residual_hierarchy needs readout='neighbours', got readout={readout!r}")
    if not cluster_scalars and readout != "neighbours":
        raise ValueError(f"cluster_scalars=False needs readout='neighbours', got readout={readout!r}")


class ActionModule(nn.Module):
    """Eq. 16: ``H_out_i = phi_o(Gram[Xhat_i, Xhat_map_i], H_i^(L), H_map_i)``.

    The full upper Gram triangle of the 2C vectors ``[Xhat_i, Xhat_map_i]`` is used in place
    of the two norms (still O(n)-invariant, and translation-invariant because both are
    differences of position channels).

    :param hidden_dim: size of ``H^(L)`` and ``H_map``
    :param n_channels: C
    :param out_dim: C for the actor (one scalar per channel, Eq. 17), hidden_dim for a critic
    :param out_act: end with SiLU (critic features) or not (actor coefficients)
    """

    def __init__(self, hidden_dim: int, n_channels: int, out_dim: int, out_act: bool = False) -> None:
        super().__init__()
        self.register_buffer("pairs", torch.triu_indices(2 * n_channels, 2 * n_channels), persistent=False)
        layers: list[nn.Module] = [
            nn.Linear(self.pairs.shape[1] + 2 * hidden_dim, hidden_dim),
            nn.SiLU(),
            nn.Linear(hidden_dim, out_dim),
        ]
        if out_act:
            layers.append(nn.SiLU())
        self.phi_o = nn.Sequential(*layers)

    def forward(self, Xhat: Tensor, Xhat_map: Tensor, H: Tensor, H_map: Tensor) -> Tensor:
        """``(..., C, n), (..., C, n), (..., hid), (..., hid) -> (..., out_dim)``."""
        gram = channel_pair_products(torch.cat([Xhat, Xhat_map], -2), self.pairs)
        return self.phi_o(torch.cat([gram, H, H_map], -1))


def equivariant_action(Xhat_map: Tensor, H_out: Tensor) -> Tensor:
    """Eq. 17: ``a_i = sum_c (X_map_i,c - X_i,c^(0)) H_out_i,c``.

    :param Xhat_map: (..., C, n) ``X_map - X^(0)``
    :param H_out: (..., C) one coefficient per channel
    :return: (..., n)
    """
    return (Xhat_map * H_out[..., None]).sum(-2)


class QHead(nn.Module):
    """Supplement Eq. 2: ``Q = phi_Q(H_out, ||a||_2)``; O(n)-invariant.

    :param hidden_dim: size of ``H_out``
    """

    def __init__(self, hidden_dim: int) -> None:
        super().__init__()
        self.phi_q = nn.Sequential(nn.Linear(hidden_dim + 1, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, 1))

    def forward(self, H_out: Tensor, action: Tensor) -> Tensor:
        """``(B, hid), (B, n) -> (B, 1)``."""
        norm = torch.linalg.vector_norm(action, dim=-1, keepdim=True)
        return self.phi_q(torch.cat([H_out, norm], -1))


class HEPNOutput(NamedTuple):
    """What :meth:`HEPN.forward` returns (heads read at node 0, the ego)."""

    action: Tensor | None  # (B, n) actor mean (out="action")
    value: Tensor | None  # (B, 1) V (out="value") or Q (out="q") at node 0
    h_out: Tensor | None  # (B, out_dim) Eq. 16 features at the ego (None: readout="neighbours", out="action")
    P: Tensor  # (B, M, K) soft assignment
    partition_loss: Tensor | None  # () mean over the batch (None when not computed)
    partition_loss_per_graph: Tensor | None  # (B,)
    node_action: Tensor | None  # (B, R, n) the actions at the readout nodes (out="action")
    node_value: Tensor | None  # (B, R, 1) V at the readout nodes (out="value")


class HEPN(nn.Module):
    """Hierarchical Equivariant Policy Network over batched graphs.

    :param node_in_dim: F, size of the invariant input scalars ``H``
    :param hidden_dim: hidden size (128 in the paper)
    :param n_channels: C, vector channels of ``X`` (position, velocity); channel 0 must be
        the position (used by the partition loss)
    :param n_layers: layers of the low-level EGN
    :param n_high_layers: layers of the high-level EGN
    :param n_clusters: K
    :param pooling: ``"mean"`` (translation-equivariant) or ``"sum"`` (O(n) only)
    :param out: ``"action"`` (Eq. 17), ``"value"`` (phi_V) or ``"q"`` (phi_Q)
    :param sigma: length scale of the ``"gaussian"`` partition loss affinity
    :param beta: weight of L_orth in the partition loss
    :param partition: the partition loss: ``"gaussian"`` (the original, default), ``"knn_mincut"``,
        ``"task"`` (needs ``node_types`` in :meth:`forward`; without them the kNN graph) or
        ``"none"`` (:mod:`sb3_hepn.nn.hierarchy`)
    :param partition_k: neighbours per node of the kNN graph (``"knn_mincut"``, ``"task"``'s fallback)
    :param assignment_temperature: T of ``P = softmax(phi_p(H) / T)`` (1.0: the plain softmax)
    :param readout: the heads, one of :data:`READOUTS`: ``"eq17"`` (Eq. 16 and 17, default) or
        ``"neighbours"`` (:class:`~sb3_hepn.nn.readout.NeighbourReadout` on the low-level graph,
        basis ``[Xhat, v, Xhat_map]``, extra scalars ``H_map``)
    :param coord_init_gain: xavier gain of the phi_x last layers
    :param coord_hidden_dim: hidden width of the phi_x MLPs (None: ``message_dim``)
    :param message_dim: width of the edge messages and edge MLPs (None: ``hidden_dim``, as
        EGNN); they run on M^2 edges per graph and dominate the cost
    :param residual_hierarchy: the hierarchy as a residual branch of the flat EGN (needs
        ``readout="neighbours"``): ``Xhat_map`` and ``H_map`` enter the readout times scalar gates
        that start at 0, and the partition loss reads the assignment of the detached low-level
        features (it trains ``phi_p`` alone); see the module docstring
    :param cluster_scalars: with ``readout="neighbours"``, the remapped cluster scalars ``H_map``
        enter the readout (True, default) or not (False: the hierarchy adds the cluster vectors
        ``Xhat_map`` alone, and with ``residual_hierarchy`` one gate ``g_x``)
    """

    def __init__(
        self,
        node_in_dim: int,
        hidden_dim: int = 128,
        n_channels: int = 2,
        n_layers: int = 2,
        n_high_layers: int = 1,
        n_clusters: int = 4,
        pooling: str = "mean",
        out: str = "action",
        sigma: float = 1.0,
        beta: float = 1.0,
        coord_init_gain: float = 1e-3,
        coord_hidden_dim: int | None = None,
        message_dim: int | None = None,
        partition: str = "gaussian",
        partition_k: int = 2,
        assignment_temperature: float = 1.0,
        readout: str = "eq17",
        residual_hierarchy: bool = False,
        cluster_scalars: bool = True,
    ) -> None:
        super().__init__()
        if out not in OUTPUTS:
            raise ValueError(f"out must be one of {OUTPUTS}, got {out!r}")
        check_readout(readout, residual_hierarchy, cluster_scalars)
        check_partition_arguments(partition, partition_k, assignment_temperature)
        self.out, self.sigma, self.beta = out, sigma, beta
        self.partition, self.partition_k = partition, partition_k
        self.norm = nn.LayerNorm(node_in_dim)
        self.embed = nn.Linear(node_in_dim, hidden_dim)
        coord = dict(coord_init_gain=coord_init_gain, coord_hidden_dim=coord_hidden_dim, message_dim=message_dim)
        self.egn_low = EGN(hidden_dim, n_layers, n_channels, **coord)
        self.ecm = EquivariantClusterModule(hidden_dim, n_clusters, pooling, temperature=float(assignment_temperature))
        self.egn_high = EGN(hidden_dim, n_high_layers, n_channels, **coord)
        self.readout, self.cluster_scalars = readout, cluster_scalars
        self.action_module = self.neighbour_readout = self.phi_v = None
        if readout == "neighbours":
            self.neighbour_readout = NeighbourReadout(
                hidden_dim,
                message_dim or hidden_dim,
                n_channels,
                2 * n_channels + 1,  # [Xhat, v, Xhat_map]
                extra_dim=hidden_dim if cluster_scalars else 0,  # H_map
                out="action" if out == "action" else "value",
                value_head=out == "value",
                # residual_hierarchy: [Xhat, v] live, the gated clusters at 0: initialised as the flat EGN's
                init_basis=n_channels + 1 if residual_hierarchy else None,
            )
        elif out == "action":
            self.action_module = ActionModule(hidden_dim, n_channels, n_channels)
        else:
            self.action_module = ActionModule(hidden_dim, n_channels, hidden_dim, out_act=True)
            self.phi_v = nn.Linear(hidden_dim, 1) if out == "value" else None
        self.q_head = QHead(hidden_dim) if out == "q" else None
        # residual_hierarchy: the gates (g_x, g_h) of the cluster vectors and scalars (g_x alone
        # without the scalars), from 0
        n_gates = 2 if cluster_scalars else 1
        self.hierarchy_gate = nn.Parameter(torch.zeros(n_gates)) if residual_hierarchy else None

    def forward(
        self,
        X: Tensor,
        H: Tensor,
        A: Tensor,
        mask: Tensor,
        action: Tensor | None = None,
        readout_nodes: int | None = 1,
        with_partition_loss: bool | None = None,
        node_types: Tensor | None = None,
    ) -> HEPNOutput:
        """
        :param X: (B, M, C, n) vectors, node 0 the ego
        :param H: (B, M, F) invariant scalars
        :param A: (B, M, M) edge weights in [0, 1], zero diagonal
        :param mask: (B, M) bool, present nodes
        :param action: (B, n) action for ``out="q"``
        :param readout_nodes: evaluate the heads at the first R nodes (``node_action`` /
            ``node_value``); ``None``: at every node. ``action``, ``value`` and ``h_out`` are
            node 0's
        :param with_partition_loss: compute the partition loss (default: only while gradients
            are enabled; otherwise, and always for ``partition="none"``, both partition-loss
            fields are ``None``)
        :param node_types: (M,) or (B, M) :data:`envs.layout.NODE_TYPES` index of each node
            (``partition="task"``)
        """
        X0, A, mask, XL, HL = self.low_level(X, H, A, mask)
        g = self.ecm(XL, HL, A, mask)
        ones = torch.ones(g.P.shape[0], g.P.shape[2], dtype=torch.bool, device=X.device)
        Xh, Hh = self.egn_high(g.X_high, g.H_high, g.A_high, ones)
        X_map, H_map = remap(g.P, Xh, Hh)
        Xhat, Xhat_map = XL - X0, X_map - X0
        if with_partition_loss is None:
            with_partition_loss = torch.is_grad_enabled()
        part = None
        if with_partition_loss and self.partition != "none":
            # residual_hierarchy: the loss trains phi_p, not the low-level EGN the readout reads
            P = g.P if self.hierarchy_gate is None else self.ecm.assign(HL.detach(), mask)
            cut, orth = self.partition_terms(P, X0, A, mask, node_types)
            part = cut + self.beta * orth
        # heads at the readout nodes only (the ego, or every agent of a team graph)
        sl = slice(0, readout_nodes)
        node_action = node_value = H_out = None
        if self.neighbour_readout is not None:
            extra = H_map[:, sl] if self.cluster_scalars else None
            if self.hierarchy_gate is not None:  # the clusters enter as a residual, from 0
                Xhat_map = self.hierarchy_gate[0] * Xhat_map
                extra = None if extra is None else self.hierarchy_gate[1] * extra
            basis = torch.cat([Xhat[:, sl], X0[:, sl, 1:2], Xhat_map[:, sl]], 2)
            y = self.neighbour_readout(XL, HL, A, basis, extra)
            node_action, node_value, H_out = (y, None, None) if self.out == "action" else (None, y, y)
        else:
            H_out = self.action_module(Xhat[:, sl], Xhat_map[:, sl], HL[:, sl], H_map[:, sl])
            if self.out == "action":
                node_action = equivariant_action(Xhat_map[:, sl], H_out)
            elif self.out == "value":
                node_value = self.phi_v(H_out)
        act = value = None
        if self.out == "action":
            act = node_action[:, 0]
        elif self.out == "value":
            value = node_value[:, 0]
        else:
            if action is None:
                raise ValueError("out='q' needs the action")
            value = self.q_head(H_out[:, 0], action)
        h_out = None if H_out is None else H_out[:, 0]
        return HEPNOutput(act, value, h_out, g.P, None if part is None else part.mean(), part, node_action, node_value)

    def low_level(self, X: Tensor, H: Tensor, A: Tensor, mask: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """Mask the graph and run the low-level EGN: ``X^(0), A, mask, X^(L), H^(L)``."""
        X0, H0, A, mask = mask_graph(Graph(X, H, A, mask))
        XL, HL = self.egn_low(X0, self.embed(self.norm(H0)), A, mask)
        return X0, A, mask, XL, HL

    def assignment(self, X: Tensor, H: Tensor, A: Tensor, mask: Tensor) -> Tensor:
        """The soft assignment ``P`` (B, M, K) alone (the network up to the ECM's ``phi_p``)."""
        _, _, mask, _, HL = self.low_level(X, H, A, mask)
        return self.ecm.assign(HL, mask)

    def partition_terms(
        self, P: Tensor, X0: Tensor, A: Tensor, mask: Tensor, node_types: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Per-graph ``(L_cut, L_orth)`` of this network's partition option (not ``"none"``).

        :param P: (B, M, K), :param X0: (B, M, C, n) masked input vectors (channel 0 positions),
        :param A: (B, M, M) masked edge weights, :param mask: (B, M), :param node_types: (M,) or (B, M)
        """
        return partition_loss_terms(
            P, X0[:, :, 0], A, mask, self.sigma, partition=self.partition, node_types=node_types, k=self.partition_k
        )

    def q_value(self, h_out: Tensor, action: Tensor) -> Tensor:
        """``Q = phi_Q(H_out, ||a||_2)`` from a forward pass's ``h_out`` (out="q")."""
        if self.q_head is None:
            raise ValueError("q_value needs out='q'")
        return self.q_head(h_out, action)

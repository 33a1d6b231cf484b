"""The EGN layer (docs/method.md, "EGN layer"; HEPN Section 3.4, reconstructed after EGNN),
the plain message-passing layer of the GNN baseline, and the helpers both share.

Batched graphs of ``M`` node slots with ``C`` vector channels in ``R^n``::

    d_ij = x_i - x_j                                          (C, n) per edge
    e_ij = [<d_ij,c , d_ij,c'> for c <= c',  a_ij]            invariant edge features
    m_ij = phi_e(h_i, h_j, e_ij)
    x_i <- x_i + sum_j a_ij d_ij * tanh(phi_x(m_ij)) / sum_j a_ij
    h_i <- h_i + phi_h(h_i, sum_j a_ij m_ij / sum_j a_ij)

The ``c == c'`` terms are the squared norms ``||d_ij,c||^2``; the ``c < c'`` terms the cross
inner products. Only these invariants enter the MLPs, so the layer is O(n)-equivariant,
translation-equivariant (``d_ij`` does not change under a translation) and
permutation-equivariant, for any ``n``.

Shapes: ``X (B, M, C, n)``, ``H (B, M, hid)``, ``A (B, M, M)`` with zero diagonal,
``mask (B, M)`` bool. Aggregation is the ``a_ij``-weighted mean over neighbours, with the
weights multiplied by the presence of both ends, so absent nodes and non-edges contribute
exactly nothing. Absent nodes keep their ``X`` and ``H`` unchanged.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from sb3_hepn.nn.graph import Graph

EPS = 1e-8


# ---------------------------------------------------------------------- shared helpers
def edge_weights(A: Tensor, mask: Tensor) -> Tensor:
    """``w_ij = a_ij`` where both ends are present, else exactly 0.

    :param A: (B, M, M) edge weights in [0, 1]
    :param mask: (B, M) bool, present nodes
    :return: (B, M, M)
    """
    both = mask[:, :, None] & mask[:, None, :]
    return torch.where(both, A, torch.zeros((), dtype=A.dtype, device=A.device))


def mask_graph(graph: Graph) -> Graph:
    """``graph`` with absent nodes' ``X``, ``H`` and edges set to exactly 0, so that whatever an
    absent slot holds has no influence, bit for bit (decentralised execution)."""
    X, H, A, mask = graph
    zero = torch.zeros((), dtype=X.dtype, device=X.device)
    return Graph(
        torch.where(mask[..., None, None], X, zero), torch.where(mask[..., None], H, zero), edge_weights(A, mask), mask
    )


def weighted_mean(w: Tensor, values: Tensor, eps: float = EPS) -> Tensor:
    """``sum_j w_ij v_ij / sum_j w_ij`` over the neighbour axis (the one after the node axis).

    :param w: (B, R, M) weights, 0 for non-edges
    :param values: (B, R, M, ...) per-edge values
    :return: (B, R, ...); 0 for a node without neighbours
    """
    denom = w.sum(-1).clamp_min(eps)
    shape = (*w.shape, *([1] * (values.dim() - w.dim())))
    return (w.reshape(shape) * values).sum(2) / denom.reshape(*denom.shape, *shape[3:])


def channel_pair_products(V: Tensor, pairs: Tensor) -> Tensor:
    """Inner products ``<v_c, v_c'>`` for the channel pairs ``pairs`` (upper Gram triangle).

    :param V: (..., C, n) vectors
    :param pairs: (2, P) long, channel index pairs (``torch.triu_indices(C, C)``)
    :return: (..., P) invariants
    """
    # a product per pair of views: several times faster than gathering with pairs[0], pairs[1]
    return torch.stack([(V[..., a, :] * V[..., b, :]).sum(-1) for a, b in pairs.t().tolist()], -1)


def init_split_linear(linears: tuple[nn.Linear, ...], fan_in: int) -> None:
    """``nn.Linear``'s default init for a first layer split into ``linears``, with the fan-in of
    the (virtual) concatenated input, so the split layer starts as the single one would."""
    bound = 1.0 / math.sqrt(fan_in)
    for linear in linears:
        for p in linear.parameters():
            nn.init.uniform_(p, -bound, bound)


def split_first_layer(w_i: nn.Linear, w_j: nn.Linear, w_e: nn.Linear, H_i: Tensor, H_j: Tensor, e: Tensor) -> Tensor:
    """The first layer of an edge MLP on ``[h_i, h_j, e_ij]`` as ``W_i h_i + W_j h_j + W_e e_ij``.

    Evaluated with broadcast sums, so the (B, R, M, 2 hid + E) concatenation is never built
    (that halves the time of a layer); ``w_i`` carries the bias.

    :param H_i: (B, R, hid) the receiving nodes
    :param H_j: (B, M, hid) the sending nodes
    :param e: (B, R, M, E) edge features
    :return: (B, R, M, out)
    """
    return w_i(H_i)[:, :, None] + w_j(H_j)[:, None] + w_e(e)


# ---------------------------------------------------------------------- layers
class EGNLayer(nn.Module):
    """One EGN layer with several vector channels (EGNN's ``E_GCL`` generalised to C channels).

    :param hidden_dim: size of ``h``
    :param n_channels: number C of vector channels per node
    :param coord_init_gain: xavier gain of phi_x's last layer (EGNN uses 1e-3)
    :param coord_hidden_dim: hidden width of phi_x; None (default) is ``message_dim``
    :param eps: guard of the weighted-mean denominators
    :param message_dim: size of the messages ``m_ij`` (None: ``hidden_dim``, as EGNN). The
        message MLPs run on all M^2 edges and dominate the cost: their width sets the speed
    """

    def __init__(
        self,
        hidden_dim: int,
        n_channels: int,
        coord_init_gain: float = 1e-3,
        coord_hidden_dim: int | None = None,
        eps: float = EPS,
        message_dim: int | None = None,
    ) -> None:
        super().__init__()
        self.hidden_dim, self.n_channels, self.eps = hidden_dim, n_channels, eps
        message_dim = message_dim or hidden_dim
        self.register_buffer("pairs", torch.triu_indices(n_channels, n_channels), persistent=False)
        edge_in = self.pairs.shape[1] + 1
        # phi_e: Linear on [h_i, h_j, e_ij] (split into three, see split_first_layer) -> SiLU -> Linear -> SiLU
        self.w_i = nn.Linear(hidden_dim, message_dim)  # carries the bias
        self.w_j = nn.Linear(hidden_dim, message_dim, bias=False)
        self.w_e = nn.Linear(edge_in, message_dim, bias=False)
        self.phi_e = nn.Sequential(nn.SiLU(), nn.Linear(message_dim, message_dim), nn.SiLU())
        # phi_x: one scalar per channel, bounded with tanh in forward
        coord_hidden_dim = coord_hidden_dim or message_dim
        self.phi_x = nn.Sequential(
            nn.Linear(message_dim, coord_hidden_dim), nn.SiLU(), nn.Linear(coord_hidden_dim, n_channels, bias=False)
        )
        self.phi_h = nn.Sequential(
            nn.Linear(hidden_dim + message_dim, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, hidden_dim)
        )
        init_split_linear((self.w_i, self.w_j, self.w_e), 2 * hidden_dim + edge_in)
        nn.init.xavier_uniform_(self.phi_x[-1].weight, gain=coord_init_gain)

    def message(self, H: Tensor, e: Tensor) -> Tensor:
        """``m_ij = phi_e(h_i, h_j, e_ij)``: (B, M, hid), (B, M, M, E) -> (B, M, M, msg)."""
        return self.phi_e(split_first_layer(self.w_i, self.w_j, self.w_e, H, H, e))

    def forward(self, X: Tensor, H: Tensor, A: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        """
        :param X: (B, M, C, n) equivariant vectors
        :param H: (B, M, hid) invariant scalars
        :param A: (B, M, M) edge weights in [0, 1]
        :param mask: (B, M) bool, present nodes
        :return: updated ``(X, H)``
        """
        w = edge_weights(A, mask)  # (B, M, M)
        d = X[:, :, None] - X[:, None, :]  # (B, M, M, C, n)
        m = self.message(H, torch.cat([channel_pair_products(d, self.pairs), w[..., None]], -1))
        # x_i += weighted mean_j d_ij * tanh(phi_x(m_ij)), per channel
        X = X + weighted_mean(w, torch.tanh(self.phi_x(m))[..., None] * d, self.eps)
        # h_i += phi_h(h_i, weighted mean_j m_ij); absent nodes keep h
        m_agg = weighted_mean(w, m, self.eps)  # (B, M, msg)
        H = torch.where(mask[..., None], H + self.phi_h(torch.cat([H, m_agg], -1)), H)
        return X, H


class EGN(nn.Module):
    """A stack of :class:`EGNLayer` (the low-level or the high-level EGN of HEPN).

    :param hidden_dim: size of ``h``
    :param n_layers: number of layers L
    :param n_channels: number C of vector channels
    :param coord_init_gain: xavier gain of every phi_x's last layer
    :param coord_hidden_dim: hidden width of every phi_x (None: ``message_dim``)
    :param message_dim: size of the messages (None: ``hidden_dim``)
    """

    def __init__(
        self,
        hidden_dim: int,
        n_layers: int,
        n_channels: int,
        coord_init_gain: float = 1e-3,
        coord_hidden_dim: int | None = None,
        message_dim: int | None = None,
    ) -> None:
        super().__init__()
        self.layers = nn.ModuleList(
            EGNLayer(hidden_dim, n_channels, coord_init_gain, coord_hidden_dim, message_dim=message_dim)
            for _ in range(n_layers)
        )

    def forward(self, X: Tensor, H: Tensor, A: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        """Shapes as in :meth:`EGNLayer.forward`; returns ``(X^(L), H^(L))``."""
        for layer in self.layers:
            X, H = layer(X, H, A, mask)
        return X, H


class MPNNLayer(nn.Module):
    """A plain message-passing layer on raw features (the GNN baseline's; not equivariant)::

        m_ij = phi_e(W_i h_i + W_j h_j + W_e e_ij)
        h_i <- h_i + phi_h(h_i, sum_j w_ij m_ij / sum_j w_ij)        (present nodes only)

    :param hidden_dim: node feature size
    :param edge_dim: size of the edge features ``e_ij``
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
            nn.Linear(hidden_dim + message_dim, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, hidden_dim)
        )
        init_split_linear((self.w_i, self.w_j, self.w_e), 2 * hidden_dim + edge_dim)

    def forward(self, H: Tensor, e: Tensor, w: Tensor, mask: Tensor) -> Tensor:
        """``H (B, M, hid)``, ``e (B, M, M, E)``, ``w (B, M, M)`` masked weights, ``mask (B, M)``."""
        m = self.phi_e(split_first_layer(self.w_i, self.w_j, self.w_e, H, H, e))
        return torch.where(mask[..., None], H + self.phi_h(torch.cat([H, weighted_mean(w, m)], -1)), H)

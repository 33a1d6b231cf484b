"""The hierarchy of HEPN: cluster (ECM, Section 4.1), remap (ERM, Section 4.2), partition loss.

One function per equation of docs/method.md (batched; ``P`` is (B, M, K)):

- :func:`soft_assignment`     ``P_i = softmax_k(logits_i)``, rows of absent nodes 0
- :func:`cluster_pool`        ``X_high_k = sum_i P_ik X_i / sum_i P_ik`` (or the plain sum)
- :func:`coarsen_adjacency`   ``A_high = rownorm(offdiag(P^T A P))``
- :func:`remap`               ``X_map_i = sum_k P_ik X_high_k``, ``H_map_i`` likewise
- :func:`affinity`            ``W_ij = a_ij exp(-||x_i - x_j||^2 / sigma^2)``
- :func:`partition_loss`      ``L_cut + beta L_orth`` (Eq. 11, reconstruction)
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor, nn

from sb3_hepn.nn.egn import edge_weights

EPS = 1e-8


def soft_assignment(logits: Tensor, mask: Tensor) -> Tensor:
    """``P = softmax_k(logits)``; rows of absent nodes are exactly 0.

    :param logits: (B, M, K) cluster logits ``phi_p(H)``
    :param mask: (B, M) bool, present nodes
    :return: P (B, M, K)
    """
    P = torch.softmax(logits, dim=-1)
    return torch.where(mask[..., None], P, torch.zeros((), dtype=P.dtype, device=P.device))


def cluster_pool(P: Tensor, V: Tensor, pooling: str = "mean", eps: float = EPS) -> Tensor:
    """Pool node features into clusters: ``V_high_k = sum_i P_ik V_i [/ sum_i P_ik]``.

    ``"mean"`` (default) divides by the cluster's mass ``sum_i P_ik`` (clamped at ``eps``):
    a convex combination, so also translation-equivariant. ``"sum"`` is the supplement's
    plain sum: O(n)-equivariant only. A cluster of mass below ``eps`` is pulled towards the
    origin (the ego), instead of dividing by ~0.

    :param P: (B, M, K) soft assignment
    :param V: (B, M, ...) node features (vectors (B, M, C, n) or scalars (B, M, F))
    :param pooling: ``"mean"`` or ``"sum"``
    :return: (B, K, ...)
    """
    pooled = torch.einsum("bik,bif->bkf", P, V.flatten(2)).unflatten(2, V.shape[2:])
    if pooling == "sum":
        return pooled
    if pooling != "mean":
        raise ValueError(f"pooling must be 'mean' or 'sum', got {pooling!r}")
    mass = P.sum(1).clamp_min(eps)  # (B, K)
    return pooled / mass.reshape(*mass.shape, *([1] * (V.dim() - 2)))


def row_normalise(S: Tensor, eps: float = EPS) -> Tensor:
    """Divide each row of ``S`` (..., K, K) by its sum; rows summing to ~0 stay ~0."""
    return S / S.sum(-1, keepdim=True).clamp_min(eps)


def coarsen_adjacency(P: Tensor, A: Tensor, eps: float = EPS) -> Tensor:
    """``A_high = rownorm(P^T A P)`` with a zero diagonal.

    Decision: the diagonal (intra-cluster edge mass) is dropped *before* row normalisation,
    so ``A_high`` obeys the graph contract (zero diagonal, weights in [0, 1]) and each row
    gives the share of cluster k's inter-cluster edges that go to cluster l (rows sum to 1,
    or to 0 for a cluster with no inter-cluster edges). A cluster's own information already
    reaches it through ``phi_h(h_k, .)``.

    :param P: (B, M, K) soft assignment (absent rows 0)
    :param A: (B, M, M) edge weights (absent nodes' rows and columns 0)
    :return: (B, K, K)
    """
    S = P.transpose(1, 2) @ A @ P
    S = S * (1 - torch.eye(S.shape[-1], dtype=S.dtype, device=S.device))
    return row_normalise(S, eps)


def remap(P: Tensor, X_high: Tensor, H_high: Tensor) -> tuple[Tensor, Tensor]:
    """ERM: ``X_map_i = sum_k P_ik X_high_k`` and ``H_map_i = sum_k P_ik H_high_k``.

    :param P: (B, M, K)
    :param X_high: (B, K, C, n)
    :param H_high: (B, K, F)
    :return: X_map (B, M, C, n), H_map (B, M, F); rows of absent nodes are 0
    """
    X_map = torch.einsum("bik,bkf->bif", P, X_high.flatten(2)).unflatten(2, X_high.shape[2:])
    return X_map, P @ H_high


class ClusterOutput(NamedTuple):
    """Output of :class:`EquivariantClusterModule`."""

    X_high: Tensor  # (B, K, C, n)
    H_high: Tensor  # (B, K, hid)
    A_high: Tensor  # (B, K, K)
    P: Tensor  # (B, M, K)


class EquivariantClusterModule(nn.Module):
    """ECM pooling: ``P = softmax(phi_p(H))``, then pool X, H and A into K clusters.

    Every cluster is a present node of ``G_high``.

    :param hidden_dim: size of ``H``
    :param n_clusters: K
    :param pooling: ``"mean"`` (count-normalised, default) or ``"sum"``
    :param eps: guard of divisions by cluster mass and row sums
    """

    def __init__(self, hidden_dim: int, n_clusters: int, pooling: str = "mean", eps: float = EPS) -> None:
        super().__init__()
        if pooling not in ("mean", "sum"):
            raise ValueError(f"pooling must be 'mean' or 'sum', got {pooling!r}")
        self.n_clusters, self.pooling, self.eps = n_clusters, pooling, eps
        self.phi_p = nn.Sequential(nn.Linear(hidden_dim, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, n_clusters))

    def forward(self, X: Tensor, H: Tensor, A: Tensor, mask: Tensor) -> ClusterOutput:
        """
        :param X: (B, M, C, n), :param H: (B, M, hid), :param A: (B, M, M), :param mask: (B, M)
        """
        P = soft_assignment(self.phi_p(H), mask)
        return ClusterOutput(
            X_high=cluster_pool(P, X, self.pooling, self.eps),
            H_high=cluster_pool(P, H, self.pooling, self.eps),
            A_high=coarsen_adjacency(P, edge_weights(A, mask), self.eps),
            P=P,
        )


def affinity(X_pos: Tensor, A: Tensor, mask: Tensor, sigma: float = 1.0) -> Tensor:
    """``W_ij = a_ij exp(-||x_i - x_j||^2 / sigma^2)``, 0 wherever an end is absent.

    :param X_pos: (B, M, n) positions
    :param A: (B, M, M), :param mask: (B, M)
    :return: W (B, M, M)
    """
    X_pos = torch.where(mask[..., None], X_pos, torch.zeros((), dtype=X_pos.dtype, device=X_pos.device))
    sq = (X_pos[:, :, None] - X_pos[:, None, :]).pow(2).sum(-1)
    return edge_weights(A, mask) * torch.exp(-sq / sigma**2)


def partition_loss_terms(
    P: Tensor, X_pos: Tensor, A: Tensor, mask: Tensor, sigma: float = 1.0, eps: float = EPS
) -> tuple[Tensor, Tensor]:
    """Per-graph ``L_cut = ||rownorm(P^T W P) - I||_F`` and
    ``L_orth = ||P^T P / ||P^T P||_F - I / sqrt(K)||_F``.

    :return: L_cut (B,), L_orth (B,)
    """
    K = P.shape[-1]
    eye = torch.eye(K, dtype=P.dtype, device=P.device)
    Pt = P.transpose(1, 2)
    cut = torch.linalg.matrix_norm(row_normalise(Pt @ affinity(X_pos, A, mask, sigma) @ P, eps) - eye)
    S = Pt @ P
    S = S / torch.linalg.matrix_norm(S)[:, None, None].clamp_min(eps)
    orth = torch.linalg.matrix_norm(S - eye / math.sqrt(K))
    return cut, orth


def partition_loss(
    P: Tensor, X_pos: Tensor, A: Tensor, mask: Tensor, sigma: float = 1.0, beta: float = 1.0, reduction: str = "mean"
) -> Tensor:
    """Eq. 11 (reconstruction): ``L_part = L_cut + beta L_orth``.

    :param P: (B, M, K) soft assignment (absent rows 0)
    :param X_pos: (B, M, n) positions (the position channel only)
    :param A: (B, M, M) edge weights, :param mask: (B, M) present nodes
    :param sigma: length scale of the affinity (~ visual range)
    :param beta: weight of the orthogonality (anti-collapse) term
    :param reduction: ``"mean"`` over the batch (scalar) or ``"none"`` (B,)
    """
    cut, orth = partition_loss_terms(P, X_pos, A, mask, sigma)
    loss = cut + beta * orth
    if reduction == "none":
        return loss
    if reduction != "mean":
        raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
    return loss.mean()

"""The hierarchy of HEPN: cluster (ECM, Section 4.1), remap (ERM, Section 4.2), partition loss.

One function per equation of docs/method.md (batched; ``P`` is (B, M, K)):

- :func:`soft_assignment`     ``P_i = softmax_k(logits_i / T)``, rows of absent nodes 0
- :func:`cluster_pool`        ``X_high_k = sum_i P_ik X_i / sum_i P_ik`` (or the plain sum)
- :func:`coarsen_adjacency`   ``A_high = rownorm(offdiag(P^T A P))``
- :func:`remap`               ``X_map_i = sum_k P_ik X_high_k``, ``H_map_i`` likewise
- :func:`affinity`            ``W_ij = a_ij exp(-||x_i - x_j||^2 / sigma^2)``
- :func:`knn_adjacency`       ``A_ij = 1`` if j is among i's k nearest present nodes (or i among j's)
- :func:`task_adjacency`      ``A_ij = 1`` between an agent and its nearest pool, agents sharing one,
  pursuers and the prey
- :func:`normalised_adjacency` ``A~ = D^-1/2 A D^-1/2``
- :func:`orthogonality_loss`  ``L_orth = ||P^T P / ||P^T P||_F - I_K / sqrt(K)||_F``
- :func:`mincut_loss`         ``L_cut = -Tr(P^T A~ P) / Tr(P^T D~ P)`` (MinCutPool)
- :func:`partition_loss`      ``L_cut + beta L_orth`` (Eq. 11, reconstruction) of one of :data:`PARTITIONS`

and the diagnostics of a learned assignment: :func:`assignment_entropy`, :func:`clusters_used`,
:func:`spatial_coherence` (against :func:`random_partition_like`).

**The partition options** (:data:`PARTITIONS`; each O(n)-, translation- and permutation-invariant,
a function of the observed positions, presence and node types alone):

- ``"gaussian"`` (default, the original): ``||rownorm(P^T W P) - I||_F + beta L_orth`` on the dense
  affinity ``W = a_ij exp(-d_ij^2 / sigma^2)``. Over a few nodes within ~sigma of each other
  ``W`` is near uniform, so every partition cuts about as much and ``L_orth`` (balance) decides;
- ``"knn_mincut"``: MinCutPool's normalised cut plus ``beta L_orth`` on the sparse, symmetrised
  k-nearest-neighbour graph of the present nodes: clusters of mutual near neighbours (spatial
  groups), balanced in size;
- ``"task"``: the same on the task's links (an agent with its nearest pool, agents that share a
  nearest pool, pursuers with the prey; obstacles unlinked): clusters of "agents working on the
  same target, with it". A graph with no such link (Rendezvous; no pool or prey observed) uses
  the kNN graph instead;
- ``"none"``: no partition loss; ``P`` is trained by the PPO losses alone.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor, nn

from envs.layout import NODE_TYPES
from sb3_hepn.nn.egn import edge_weights

EPS = 1e-8
#: the partition losses (see the module docstring); ``"gaussian"`` is the original one
PARTITIONS: tuple[str, ...] = ("gaussian", "knn_mincut", "task", "none")
AGENT, PREY, POOL = (NODE_TYPES.index(name) for name in ("agent", "prey", "pool"))


def check_partition_arguments(partition: str, k: int, temperature: float) -> None:
    """One-line ``ValueError`` for an unknown partition, ``k < 1`` or a temperature that is not > 0."""
    if partition not in PARTITIONS:
        raise ValueError(f"partition must be one of {PARTITIONS}, got {partition!r}")
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"partition_k must be an integer >= 1, got {k!r}")
    if isinstance(temperature, bool) or not isinstance(temperature, (int, float)) or not 0 < temperature < math.inf:
        raise ValueError(f"assignment_temperature must be a positive number, got {temperature!r}")


def soft_assignment(logits: Tensor, mask: Tensor, temperature: float = 1.0) -> Tensor:
    """``P = softmax_k(logits / T)``; rows of absent nodes are exactly 0.

    :param logits: (B, M, K) cluster logits ``phi_p(H)``
    :param mask: (B, M) bool, present nodes
    :param temperature: T; below 1 sharper (nearer hard) assignments, above 1 softer; 1.0 is
        the plain softmax, bit for bit (``x / 1.0 == x``)
    :return: P (B, M, K)
    """
    P = torch.softmax(logits / temperature, dim=-1)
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
    :param temperature: T of the soft assignment ``softmax(phi_p(H) / T)``
    """

    def __init__(
        self, hidden_dim: int, n_clusters: int, pooling: str = "mean", eps: float = EPS, temperature: float = 1.0
    ) -> None:
        super().__init__()
        if pooling not in ("mean", "sum"):
            raise ValueError(f"pooling must be 'mean' or 'sum', got {pooling!r}")
        self.n_clusters, self.pooling, self.eps, self.temperature = n_clusters, pooling, eps, temperature
        self.phi_p = nn.Sequential(nn.Linear(hidden_dim, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, n_clusters))

    def assign(self, H: Tensor, mask: Tensor) -> Tensor:
        """``P = softmax(phi_p(H) / T)`` (B, M, K), rows of absent nodes 0."""
        return soft_assignment(self.phi_p(H), mask, self.temperature)

    def forward(self, X: Tensor, H: Tensor, A: Tensor, mask: Tensor) -> ClusterOutput:
        """
        :param X: (B, M, C, n), :param H: (B, M, hid), :param A: (B, M, M), :param mask: (B, M)
        """
        P = self.assign(H, mask)
        return ClusterOutput(
            X_high=cluster_pool(P, X, self.pooling, self.eps),
            H_high=cluster_pool(P, H, self.pooling, self.eps),
            A_high=coarsen_adjacency(P, edge_weights(A, mask), self.eps),
            P=P,
        )


def masked_positions(X_pos: Tensor, mask: Tensor) -> Tensor:
    """``X_pos`` with the rows of absent nodes replaced by 0 (whatever they held)."""
    return torch.where(mask[..., None], X_pos, torch.zeros((), dtype=X_pos.dtype, device=X_pos.device))


def squared_distances(X_pos: Tensor, mask: Tensor) -> Tensor:
    """``||x_i - x_j||^2`` (B, M, M) with absent nodes' positions taken as 0."""
    coords = masked_positions(X_pos, mask).movedim(-1, 0).contiguous()  # (n, B, M)
    # one contiguous coordinate at a time: a sum over a last axis of 2 or 3 is 4x slower
    sq = (coords[0][:, :, None] - coords[0][:, None, :]).square()
    for x in coords[1:]:
        sq = sq + (x[:, :, None] - x[:, None, :]).square()
    return sq


def affinity(X_pos: Tensor, A: Tensor, mask: Tensor, sigma: float = 1.0) -> Tensor:
    """``W_ij = a_ij exp(-||x_i - x_j||^2 / sigma^2)``, 0 wherever an end is absent.

    (The original code, op for op: see :func:`gaussian_loss_terms`.)

    :param X_pos: (B, M, n) positions
    :param A: (B, M, M), :param mask: (B, M)
    :return: W (B, M, M)
    """
    X_pos = masked_positions(X_pos, mask)
    sq = (X_pos[:, :, None] - X_pos[:, None, :]).pow(2).sum(-1)
    return edge_weights(A, mask) * torch.exp(-sq / sigma**2)


def pair_mask(mask: Tensor) -> Tensor:
    """(B, M, M) bool: both ends present and ``i != j``."""
    eye = torch.eye(mask.shape[1], dtype=torch.bool, device=mask.device)
    return mask[:, :, None] & mask[:, None, :] & ~eye


def knn_adjacency(sq: Tensor, mask: Tensor, k: int) -> Tensor:
    """``A_ij = 1`` if j is among the k nearest present nodes of i or i among j's
    (``A = max(A, A^T)``), else 0; no self-loops, absent nodes unlinked.

    A node with fewer than k present others links to all of them, and nodes tied at the k-th
    distance are all linked. Only distances enter, so ``A`` is O(n)-, translation- and
    permutation-invariant (ties included).

    :param sq: (B, M, M) squared distances (:func:`squared_distances`)
    :param mask: (B, M) present nodes
    :param k: neighbours per node
    :return: (B, M, M) bool, symmetric
    """
    pairs = pair_mask(mask)
    k = min(k, mask.shape[1] - 1)
    if k < 1:
        return pairs
    sq = sq.masked_fill(~pairs, math.inf)
    kth = sq.topk(k, dim=-1, largest=False).values[..., -1:]  # (B, M, 1) the k-th nearest
    A = (sq <= kth) & pairs  # an absent k-th (inf) links all present others
    return A | A.transpose(1, 2)


def task_adjacency(sq: Tensor, mask: Tensor, node_types: Tensor) -> Tensor:
    """The task's links, between two present nodes that are

    - an agent and its nearest (present) pool,
    - two agents with the same nearest pool,
    - an agent (a pursuer) and a prey;

    none elsewhere (obstacles, and every node of a graph without pool or prey, are unlinked);
    symmetric, no self-loops. Types are :data:`envs.layout.NODE_TYPES` indices. (Two pools at
    exactly the same distance from an agent: the first in node order is its nearest.)

    :param sq: (B, M, M) squared distances (:func:`squared_distances`)
    :param mask: (B, M) present nodes
    :param node_types: (M,) or (B, M) type index of each node
    :return: (B, M, M) bool
    """
    types = node_types.expand(mask.shape)
    agent, prey, pool = (mask & (types == t) for t in (AGENT, PREY, POOL))
    nearest = sq.masked_fill(~pool[:, None, :], math.inf).argmin(-1)  # (B, M) each node's nearest pool
    served = agent & pool.any(-1, keepdim=True)  # agents with a pool in sight
    N = served[..., None] & (nearest[..., None] == torch.arange(mask.shape[1], device=mask.device))  # i -> its pool
    shared = served[:, :, None] & served[:, None, :] & (nearest[:, :, None] == nearest[:, None, :])
    hunt = agent[:, :, None] & prey[:, None, :]
    return (N | N.transpose(1, 2) | shared | hunt | hunt.transpose(1, 2)) & pair_mask(mask)


def normalised_adjacency(A: Tensor, eps: float = EPS) -> Tensor:
    """``A~ = D^-1/2 A D^-1/2`` with ``D = diag(A 1)``; rows and columns of isolated nodes stay 0.

    :param A: (B, M, M) symmetric, zero diagonal
    """
    d = A.sum(-1)
    inv_sqrt = torch.where(d > 0, d.clamp_min(eps).rsqrt(), torch.zeros((), dtype=d.dtype, device=d.device))
    return inv_sqrt[:, :, None] * A * inv_sqrt[:, None, :]


def orthogonality_loss(P: Tensor, eps: float = EPS) -> Tensor:
    """``L_orth = ||P^T P / ||P^T P||_F - I_K / sqrt(K)||_F`` (B,): 0 for K equal hard clusters,
    up to ``sqrt(2 - 2 / sqrt(K))`` when all nodes fall into one."""
    K = P.shape[-1]
    eye = torch.eye(K, dtype=P.dtype, device=P.device)
    S = P.transpose(1, 2) @ P
    S = S / torch.linalg.matrix_norm(S)[:, None, None].clamp_min(eps)
    return torch.linalg.matrix_norm(S - eye / math.sqrt(K))


def gaussian_loss_terms(
    P: Tensor, X_pos: Tensor, A: Tensor, mask: Tensor, sigma: float = 1.0, eps: float = EPS
) -> tuple[Tensor, Tensor]:
    """The original terms: ``L_cut = ||rownorm(P^T W P) - I_K||_F`` on the :func:`affinity` ``W``,
    and :func:`orthogonality_loss`, (B,) each.

    Kept op for op (one ``P^T`` shared by both terms), so that its gradients, and training
    with it, reproduce earlier runs bit for bit.
    """
    K = P.shape[-1]
    eye = torch.eye(K, dtype=P.dtype, device=P.device)
    Pt = P.transpose(1, 2)
    cut = torch.linalg.matrix_norm(row_normalise(Pt @ affinity(X_pos, A, mask, sigma) @ P, eps) - eye)
    S = Pt @ P
    S = S / torch.linalg.matrix_norm(S)[:, None, None].clamp_min(eps)
    orth = torch.linalg.matrix_norm(S - eye / math.sqrt(K))
    return cut, orth


def mincut_loss(P: Tensor, A: Tensor, eps: float = EPS) -> Tensor:
    """MinCutPool's ``L_cut = -Tr(P^T A~ P) / Tr(P^T D~ P)`` (B,), ``A~`` the :func:`normalised_adjacency`
    of ``A`` and ``D~`` its degrees; in [-1, 0], -1 when no edge runs between clusters, 0 for a
    graph without edges.

    :param P: (B, M, K) soft assignment (absent rows 0)
    :param A: (B, M, M) symmetric adjacency, zero diagonal (absent rows and columns 0)
    """
    A_n = normalised_adjacency(A, eps)
    assoc = (P * (A_n @ P)).sum((1, 2))  # Tr(P^T A~ P)
    volume = (A_n.sum(-1)[..., None] * P.pow(2)).sum((1, 2))  # Tr(P^T D~ P)
    return -assoc / volume.clamp_min(eps)


def partition_adjacency(
    partition: str, X_pos: Tensor, mask: Tensor, node_types: Tensor | None = None, k: int = 2
) -> Tensor:
    """The sparse 0/1 adjacency that ``"knn_mincut"`` or ``"task"`` cuts (B, M, M), in ``X_pos``'s dtype.

    ``"task"``: :func:`task_adjacency`, and :func:`knn_adjacency` for graphs where it has no edge
    (and for all graphs when ``node_types`` is ``None``).
    """
    if partition not in ("knn_mincut", "task"):
        raise ValueError(f"partition_adjacency: 'knn_mincut' or 'task', got {partition!r}")
    sq = squared_distances(X_pos, mask)
    A = knn_adjacency(sq, mask, k)
    if partition == "task" and node_types is not None:
        task = task_adjacency(sq, mask, node_types)
        A = torch.where(task.flatten(1).any(-1)[:, None, None], task, A)
    return A.to(X_pos.dtype)


def partition_loss_terms(
    P: Tensor,
    X_pos: Tensor,
    A: Tensor,
    mask: Tensor,
    sigma: float = 1.0,
    eps: float = EPS,
    partition: str = "gaussian",
    node_types: Tensor | None = None,
    k: int = 2,
) -> tuple[Tensor, Tensor]:
    """Per-graph ``(L_cut, L_orth)`` of ``partition`` (one of :data:`PARTITIONS` but ``"none"``).

    ``"gaussian"``: ``L_cut = ||rownorm(P^T W P) - I||_F`` (:func:`gaussian_loss_terms`);
    ``"knn_mincut"``, ``"task"``: :func:`mincut_loss` on :func:`partition_adjacency` (which does
    not read ``A`` or ``sigma``). ``L_orth``: :func:`orthogonality_loss`.

    :return: L_cut (B,), L_orth (B,)
    """
    if partition == "gaussian":
        return gaussian_loss_terms(P, X_pos, A, mask, sigma, eps)
    return mincut_loss(P, partition_adjacency(partition, X_pos, mask, node_types, k), eps), orthogonality_loss(P, eps)


def partition_loss(
    P: Tensor,
    X_pos: Tensor,
    A: Tensor,
    mask: Tensor,
    sigma: float = 1.0,
    beta: float = 1.0,
    reduction: str = "mean",
    partition: str = "gaussian",
    node_types: Tensor | None = None,
    k: int = 2,
) -> Tensor:
    """Eq. 11 (reconstruction): ``L_part = L_cut + beta L_orth`` (:func:`partition_loss_terms`).

    :param P: (B, M, K) soft assignment (absent rows 0)
    :param X_pos: (B, M, n) positions (the position channel only)
    :param A: (B, M, M) edge weights, :param mask: (B, M) present nodes
    :param sigma: length scale of the ``"gaussian"`` affinity (~ visual range)
    :param beta: weight of the orthogonality (anti-collapse) term
    :param reduction: ``"mean"`` over the batch (scalar) or ``"none"`` (B,)
    :param partition: ``"gaussian"``, ``"knn_mincut"`` or ``"task"`` (module docstring)
    :param node_types: (M,) or (B, M) node type indices (``"task"``; ``None``: the kNN graph)
    :param k: neighbours per node of the kNN graph
    """
    cut, orth = partition_loss_terms(P, X_pos, A, mask, sigma, EPS, partition, node_types, k)
    loss = cut + beta * orth
    if reduction == "none":
        return loss
    if reduction != "mean":
        raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
    return loss.mean()


# ---------------------------------------------------------------- diagnostics
def assignment_entropy(P: Tensor, mask: Tensor) -> Tensor:
    """Mean entropy of the present nodes' assignments in units of ``log K`` (B,): 0 hard, 1 uniform."""
    K = P.shape[-1]
    H = -(P * P.clamp_min(1e-30).log()).sum(-1)  # (B, M), 0 on absent rows
    return H.sum(-1) / mask.sum(-1).clamp_min(1) / max(math.log(K), EPS)


def hard_assignment(P: Tensor, mask: Tensor) -> Tensor:
    """``argmax_k P_ik`` (B, M) long; -1 on absent nodes."""
    return P.argmax(-1).masked_fill(~mask, -1)


def clusters_used(labels: Tensor, K: int) -> Tensor:
    """The number of clusters that hold at least one present node of the hard assignment (B,).

    :param labels: (B, M) from :func:`hard_assignment` (-1: absent)
    """
    counts = torch.nn.functional.one_hot(labels.clamp_min(0), K) * (labels >= 0)[..., None]
    return (counts.sum(1) > 0).sum(-1)


def random_partition_like(labels: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """The labels of each graph's present nodes, shuffled among them (B, M): a random partition
    with the same cluster sizes. Absent nodes stay -1.

    :param labels: (B, M) from :func:`hard_assignment`
    :param generator: seeds the shuffle
    """
    present = labels >= 0
    keys = torch.rand(labels.shape, generator=generator, device=labels.device).masked_fill(~present, math.inf)
    slots = keys.argsort(-1)  # present nodes first, in random order
    own = labels.gather(1, torch.argsort((~present).to(torch.uint8), dim=-1, stable=True))  # present labels first
    return torch.full_like(labels, -1).scatter(1, slots, own).masked_fill(~present, -1)


def spatial_coherence(X_pos: Tensor, labels: Tensor) -> Tensor:
    """Mean distance between two present nodes of the same cluster over the mean distance between
    two of different clusters, pooled over the batch (a scalar; below the score of
    :func:`random_partition_like` labels: spatially coherent clusters). NaN when the batch has no
    pair of one kind.

    :param X_pos: (B, M, n) positions
    :param labels: (B, M) hard assignment (-1: absent)
    """
    present = labels >= 0
    d = squared_distances(X_pos, present).sqrt()
    pairs = pair_mask(present)
    same = pairs & (labels[:, :, None] == labels[:, None, :])
    other = pairs & ~same
    within = (d * same).sum() / same.sum()
    between = (d * other).sum() / other.sum()
    return within / between

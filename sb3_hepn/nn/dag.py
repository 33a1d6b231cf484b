"""Directed acyclic decision graphs over the agents of a team: GCS's graph generator and DAG utilities.

GCS (Ruan et al., "GCS: Graph-Based Coordination Strategy for Multi-Agent Reinforcement
Learning", AAMAS 2022) lets the agents of a team act in the order of a directed acyclic graph
(DAG): an agent acts after its parents, knowing their actions. This module holds the parts that
do not depend on the policy (docs/method.md, "GCS"):

- :class:`DAGGenerator`: the encoder-decoder that turns the team's local observations into edge
  probabilities ``q`` (``q[t, i, j]``: agent ``i`` is a parent of agent ``j``), agent priorities
  ``r`` (an edge needs ``r_i > r_j``: :func:`priority_order`) and the soft adjacency ``P``;
- :func:`dagness` (NOTEARS' ``tr(e^{P o P}) - N``) and :func:`depth_excess` (the expected number
  of decision chains longer than the depth bound): the generator's two constraints, as losses;
- :func:`dag_levels` and :func:`acyclic_structure`: a drawn edge set made acyclic (cycles cut),
  with at most ``max_depth`` decision levels, for every team at once (a loop over the levels,
  never over agents or teams); :func:`is_acyclic` and :func:`dag_depth` check the result;
- :func:`state_uniforms`: uniform numbers computed from the team's state with exact integer
  arithmetic, so that a DAG drawn in a rollout is drawn again, identically, in training.

Conventions: every tensor is batched over teams ``T``; ``E[t, i, j] = 1`` is an edge ``i -> j``
(``i`` acts first); diagonals are 0.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np
import torch as th
from torch import Tensor, nn

__all__ = [
    "DAGGenerator",
    "GeneratorOutput",
    "acyclic_structure",
    "dag_depth",
    "dag_levels",
    "dagness",
    "depth_excess",
    "is_acyclic",
    "priority_order",
    "state_uniforms",
]

#: the temperature of the soft order ``sigmoid((r_i - r_j) / tau)``: priorities a few tenths apart
#: already give a near-binary order, so the constraints are met by ordering rather than by removing edges
ORDER_TEMPERATURE = 0.1

#: the Mersenne prime 2^31 - 1: products of two residues fit in int64 exactly
_PRIME = 2**31 - 1


def off_diagonal(n: int, like: Tensor) -> Tensor:
    """``(n, n)`` ones with a zero diagonal, of ``like``'s dtype and device."""
    return 1.0 - th.eye(n, dtype=like.dtype, device=like.device)


# ---------------------------------------------------------------------- constraints (losses)
def dagness(probs: Tensor) -> Tensor:
    """NOTEARS' acyclicity measure ``h(P) = tr(exp(P o P)) - N`` of each team (``>= 0``, and 0
    exactly when the weighted graph ``P`` has no cycle).

    :param probs: ``(T, N, N)`` edge probabilities (zero diagonal)
    :return: ``(T,)``
    """
    n = probs.shape[-1]
    return th.linalg.matrix_exp(probs * probs).diagonal(dim1=-2, dim2=-1).sum(-1) - n


def depth_excess(probs: Tensor, max_depth: int) -> Tensor:
    """The expected number, per agent, of decision chains of ``max_depth + 1`` agents, one more
    than the depth bound allows: ``sum_ij (P^D)_ij / N`` with ``D = max_depth`` (for independent
    edges, ``(P^D)_ij`` is the expected number of walks of ``D`` edges from ``i`` to ``j``). It is
    0 exactly when no sampled graph can be deeper than ``max_depth``; ``max_depth = 1`` penalises
    every edge.

    :param probs: ``(T, N, N)`` edge probabilities
    :param max_depth: D, the most agents allowed on one chain of decisions
    :return: ``(T,)``
    """
    return th.linalg.matrix_power(probs, max_depth).sum((-2, -1)) / probs.shape[-1]


# ---------------------------------------------------------------------- acyclic structures
def dag_levels(edges: Tensor, max_depth: int, weights: Tensor | None = None) -> Tensor:
    """The decision level (0 .. ``max_depth - 1``) of every agent of every team.

    Kahn's layering, for all teams at once: level ``d`` holds the agents that no remaining agent
    points to. When every remaining agent has a remaining parent (a cycle), the one whose edges
    from remaining agents weigh least (``weights``, e.g. the edge probabilities; the lowest index
    among ties) takes level ``d`` alone, which cuts those edges: the batched analogue of the
    authors' pruning of cycle edges. The agents left after ``max_depth - 1`` levels all take the
    last level. :func:`acyclic_structure` keeps the edges from a lower to a higher level; for a
    DAG of depth at most ``max_depth`` that is every edge.

    :param edges: ``(T, N, N)`` 0/1 edges ``i -> j`` (zero diagonal)
    :param max_depth: the number of levels
    :param weights: ``(T, N, N)`` the cost of cutting each edge (default 1)
    :return: ``(T, N)`` levels, of ``edges``' dtype
    """
    n = edges.shape[-1]
    cost = edges if weights is None else edges * weights
    remaining = th.ones_like(edges[..., 0])
    level = th.zeros_like(remaining)
    index = th.arange(n, device=edges.device)
    for d in range(max_depth - 1):
        live = remaining[..., :, None] * remaining[..., None, :]
        indeg = (edges * live).sum(-2)  # parents still to act
        cut = (cost * live).sum(-2) + (1.0 - remaining) * (cost.sum((-2, -1))[..., None] + 1.0)
        sources = remaining * (indeg < 0.5)
        least = (index == cut.argmin(-1, keepdim=True)).to(edges.dtype) * remaining
        has_source = sources.amax(-1, keepdim=True)
        ready = has_source * sources + (1.0 - has_source) * least
        level = level + d * ready
        remaining = remaining * (1.0 - ready)
    return level + (max_depth - 1) * remaining


def acyclic_structure(edges: Tensor, max_depth: int, weights: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """``edges`` made acyclic with at most ``max_depth`` levels: the edges from a lower to a higher
    level of :func:`dag_levels`.

    :param edges: ``(T, N, N)`` 0/1 edges ``i -> j``
    :param max_depth: the depth bound D (agents on the longest chain of decisions)
    :param weights: ``(T, N, N)`` the cost of cutting each edge to break a cycle (default 1)
    :return: the structure ``(T, N, N)`` (a DAG of depth at most D) and the levels ``(T, N)``
    """
    level = dag_levels(edges, max_depth, weights)
    keep = (level[..., :, None] < level[..., None, :]).to(edges.dtype)
    return edges * keep, level


def is_acyclic(structure: Tensor) -> Tensor:
    """``(T,)`` whether each 0/1 graph ``(T, N, N)`` has no directed cycle (``A^N = 0``)."""
    a = (structure > 0.5).to(th.float64)
    return th.linalg.matrix_power(a, a.shape[-1]).abs().sum((-2, -1)) == 0


def dag_depth(structure: Tensor) -> Tensor:
    """``(T,)`` the number of agents on the longest directed path of each DAG ``(T, N, N)``
    (1 without edges); for a graph with a cycle, ``N + 1``."""
    a = (structure > 0.5).to(th.float64)
    n = a.shape[-1]
    power, depth = a, th.ones(a.shape[:-2], dtype=th.long, device=a.device)
    for k in range(1, n + 1):
        depth = th.where(power.sum((-2, -1)) > 0, k + 1, depth)
        power = power @ a
    return depth


# ---------------------------------------------------------------------- reproducible noise
def _mix(x: Tensor, a: int, b: int) -> Tensor:
    x = (x * a + b) % _PRIME
    return x ^ (x >> 13)


@functools.cache
def _hash_weights(size: int) -> Tensor:
    """``size`` fixed pseudo-random multipliers in ``[1, 2^31 - 1)`` (int64)."""
    return th.as_tensor(np.random.default_rng(20220509).integers(1, _PRIME, size), dtype=th.int64)


def state_uniforms(state: Tensor, n: int) -> Tensor:
    """``(T, n, n)`` numbers in ``[0, 1)``, a pseudo-random function of each team's state ``(T, K)``.

    The float32 bits of the state enter a hash in exact int64 arithmetic (a random linear form
    modulo ``2^31 - 1``, then per edge a few multiply-add-xorshift rounds), so the result is the
    same on every device and for every batch layout: the rows that a rollout stored give back the
    very numbers it drew from. The state changes every step, so over a rollout the numbers behave
    like independent uniforms (:mod:`sb3_hepn.policies.gcs` draws Bernoulli edges ``u < q`` with them).

    :param state: ``(T, K)`` any features that identify the team state (GCS: the agents' ego blocks)
    :param n: agents per team
    """
    bits = state.detach().to(th.float32).contiguous().view(th.int32).to(th.int64) % _PRIME  # (T, K)
    weights = _hash_weights(bits.shape[-1]).to(bits.device)
    key = ((bits * weights) % _PRIME).sum(-1) % _PRIME  # (T,)
    pair = th.arange(n * n, device=bits.device).reshape(n, n)
    x = (key[:, None, None] + pair * 1640531527) % _PRIME
    for a, b in ((1103515245, 12345), (69069, 1), (48271, 11), (16807, 7)):
        x = _mix(x, a, b)
    u = (x % _PRIME).to(th.float64).div(_PRIME).clamp(max=1.0 - 2.0**-24)  # < 1 in float32 too
    return u.to(state.dtype if state.is_floating_point() else th.float32)


# ---------------------------------------------------------------------- the generator
class _AttentionBlock(nn.Module):
    """A post-norm transformer encoder layer over the agents of each team (one head)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.query, self.value = nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.key = nn.Linear(dim, dim, bias=False)  # a key bias shifts every score of a query alike: no effect
        self.out = nn.Linear(dim, dim)
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, 2 * dim), nn.ReLU(), nn.Linear(2 * dim, dim))
        self.scale = 1.0 / math.sqrt(dim)

    def forward(self, h: Tensor) -> Tensor:
        q, k, v = self.query(h), self.key(h), self.value(h)  # (T, N, dim) each
        attention = th.softmax((q @ k.transpose(-1, -2)) * self.scale, -1)  # (T, N, N)
        h = self.norm1(h + self.out(attention @ v))
        return self.norm2(h + self.ffn(h))


class GeneratorOutput(NamedTuple):
    """What :class:`DAGGenerator` outputs for a batch of teams."""

    #: ``(T, N, N)`` ``q_ij``: the probability of an edge ``i -> j`` where the order allows one
    edge: Tensor
    #: ``(T, N)`` ``r_i``: agent i's priority; an edge ``i -> j`` needs ``r_i > r_j``
    priority: Tensor
    #: ``(T, N, N)`` ``sigmoid((r_i - r_j) / tau)``: the soft order
    order: Tensor

    @property
    def adjacency(self) -> Tensor:
        """``(T, N, N)`` ``P_ij = q_ij sigmoid((r_i - r_j) / tau)``: the soft adjacency."""
        return self.edge * self.order

    @property
    def constrained(self) -> Tensor:
        """``P`` with ``q`` detached: the constraints shape the order, only the return shapes ``q``."""
        return self.edge.detach() * self.order


def priority_order(priority: Tensor) -> Tensor:
    """``(T, N, N)`` 1 where ``i`` precedes ``j`` in the strict total order of ``priority`` ``(T, N)``
    (higher first, the lower index first among ties), else 0: edges allowed by it never form a cycle."""
    n = priority.shape[-1]
    index = th.arange(n, device=priority.device)
    before = (priority[..., :, None] > priority[..., None, :]).to(priority.dtype)
    tie = (priority[..., :, None] == priority[..., None, :]).to(priority.dtype) * (index[:, None] < index).to(
        priority.dtype
    )
    return before + tie


class DAGGenerator(nn.Module):
    """GCS's graph generator: the team's local observations -> edge probabilities and an agent order.

    ::

        e_i    = Linear([LayerNorm(o_i), onehot(i)])         agent i's local observation and index
        e      = n_layers attention blocks over the N agents   (the encoder)
        q_ij   = sigmoid(w . relu(W_l e_i + W_r e_j) + b)     (the single-layer decoder), q_ii = 0
        r_i    = u . e_i                                       a priority: i may precede j if r_i > r_j
        P_ij   = q_ij sigmoid(r_i - r_j)                       the soft adjacency

    The encoder and the decoder are those of the authors' code (a GAT or transformer encoder, then
    the decoder of Zhu et al.'s RL-BIC); their encoder also reads each agent's previous action,
    which the rows here do not hold. The priority is our addition: edges drawn from ``q`` and
    masked to the order of ``r`` (:func:`priority_order`) form a DAG by construction, and the
    constraints on ``P`` can be met by separating the priorities rather than by removing every edge.

    :param obs_dim: the length of a local observation row
    :param n_agents: N
    :param hidden_dim: width of the agent embeddings
    :param message_dim: width of the decoder's pairwise layer
    :param n_layers: attention blocks of the encoder
    """

    def __init__(
        self, obs_dim: int, n_agents: int, hidden_dim: int = 64, message_dim: int = 16, n_layers: int = 2
    ) -> None:
        super().__init__()
        self.n_agents = n_agents
        self.norm = nn.LayerNorm(obs_dim)
        self.embed = nn.Linear(obs_dim + n_agents, hidden_dim)
        self.encoder = nn.ModuleList(_AttentionBlock(hidden_dim) for _ in range(n_layers))
        self.left = nn.Linear(hidden_dim, message_dim)
        self.right = nn.Linear(hidden_dim, message_dim, bias=False)
        self.score = nn.Linear(message_dim, 1)
        self.rank = nn.Linear(hidden_dim, 1, bias=False)
        for layer in (self.left, self.right):
            nn.init.xavier_normal_(layer.weight)
        nn.init.xavier_normal_(self.score.weight, gain=0.1)  # q starts near 1/2: every structure is tried
        nn.init.zeros_(self.left.bias)
        nn.init.zeros_(self.score.bias)
        self.register_buffer("ids", th.eye(n_agents), persistent=False)

    def forward(self, local: Tensor) -> GeneratorOutput:
        """``(T, N, obs_dim)`` local rows of whole teams -> :class:`GeneratorOutput`."""
        ids = th.zeros_like(local[..., :1]) + self.ids.to(local.dtype)  # (T, N, N), traceable
        h = self.embed(th.cat([self.norm(local), ids], -1))
        for block in self.encoder:
            h = block(h)
        pair = th.relu(self.left(h)[..., :, None, :] + self.right(h)[..., None, :, :])  # (T, N, N, msg)
        edge = th.sigmoid(self.score(pair)[..., 0]) * off_diagonal(self.n_agents, local)
        priority = self.rank(h)[..., 0]
        order = th.sigmoid((priority[..., :, None] - priority[..., None, :]) / ORDER_TEMPERATURE)
        return GeneratorOutput(edge, priority, order)

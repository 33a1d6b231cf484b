"""The assignment solver of the scripted policies: minimum-cost matching and balanced assignment."""

from __future__ import annotations

from itertools import combinations

import numpy as np

from envs import kernels


def balanced_assignment(cost: np.ndarray) -> np.ndarray:
    """The pool of each agent that minimises the total cost with pool loads differing by at most one.

    :param cost: (N, P) agent-pool costs
    :return: (N,) pool indices
    """
    n, p = cost.shape
    best, best_cost = None, np.inf  # which pools take the n % p extra agents: try each choice
    for extra in _choices(p, n % p):
        capacity = np.full(p, n // p)
        capacity[list(extra)] += 1
        columns = np.repeat(np.arange(p), capacity)  # one column per place at a pool
        rows, cols = hungarian(cost[:, columns])
        total = cost[rows, columns[cols]].sum()
        if total < best_cost:
            best, best_cost = columns[cols][np.argsort(rows)], total
    return best


def _choices(p: int, k: int) -> list[tuple[int, ...]]:
    """Every choice of ``k`` of ``p`` pools."""
    return list(combinations(range(p), k))


def hungarian(cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-cost perfect matching of the rows of a square ``cost`` matrix (Kuhn-Munkres, O(n^3),
    compiled: :func:`envs.kernels.min_cost_matching`).

    :param cost: (n, n) costs
    :return: row indices and the column matched to each
    """
    cost = np.ascontiguousarray(cost, dtype=np.float64)
    return kernels.min_cost_matching(cost), np.arange(cost.shape[0])

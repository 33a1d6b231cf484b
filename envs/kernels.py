"""Compiled inner loops of the engine (numba): one pass per step instead of dozens of
small numpy calls, which on 4-agent arrays cost more in call overhead than in arithmetic."""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def integrate(positions, headings, action, v_max, dt):
    """Clip ``action`` to the box, move ``x += v dt`` and turn headings to the velocity.

    An agent whose speed is (near) zero keeps its previous heading.

    :return: new positions, velocities and headings, each ``(N, 2)``
    """
    n = positions.shape[0]
    pos = np.empty((n, 2))
    vel = np.empty((n, 2))
    head = np.empty((n, 2))
    for i in range(n):
        vx = min(max(action[i, 0], -v_max[0]), v_max[0])
        vy = min(max(action[i, 1], -v_max[1]), v_max[1])
        vel[i, 0], vel[i, 1] = vx, vy
        pos[i, 0] = positions[i, 0] + vx * dt
        pos[i, 1] = positions[i, 1] + vy * dt
        speed = np.sqrt(vx * vx + vy * vy)
        if speed > 1e-9:
            head[i, 0], head[i, 1] = vx / speed, vy / speed
        else:
            head[i, 0], head[i, 1] = headings[i, 0], headings[i, 1]
    return pos, vel, head


@numba.njit(cache=True)
def observe(
    agent_pos, agent_vel, entity_pos, entity_vel, headings, slot_nodes, slot_head, slot_range, global_view, out
):
    """Fill ``out`` (N, 4 + S * D) with every agent's observation row (see envs.layout).

    Node ``j`` of ``slot_nodes`` is agent ``j`` for ``j < N`` and entity ``j - N`` after; ``-1``
    marks an empty slot (all zeros, distance ``inf``).

    Per slot: ``slot_head`` (present, type one-hot), then rel_pos, vel, dist, cos, sin;
    fields after those (the task's extras) are left to the caller. A slot farther than its
    ``slot_range`` is all zeros unless ``global_view``.

    :return: ``(N, S)`` ego-slot distances
    """
    n, s = slot_nodes.shape
    h = slot_head.shape[2]
    d = (out.shape[1] - 4) // s if s > 0 else 0
    dist = np.empty((n, s))
    for i in range(n):
        out[i, 0], out[i, 1] = agent_pos[i, 0], agent_pos[i, 1]
        out[i, 2], out[i, 3] = agent_vel[i, 0], agent_vel[i, 1]
        hx, hy = headings[i, 0], headings[i, 1]
        for k in range(s):
            j = slot_nodes[i, k]
            if j < 0:  # an empty slot (fewer neighbours than slots)
                dist[i, k] = np.inf
                for f in range(d):
                    out[i, 4 + k * d + f] = 0.0
                continue
            pos, vel = (agent_pos, agent_vel) if j < n else (entity_pos, entity_vel)
            j = j if j < n else j - n
            rx = pos[j, 0] - agent_pos[i, 0]
            ry = pos[j, 1] - agent_pos[i, 1]
            r = np.sqrt(rx * rx + ry * ry)
            dist[i, k] = r
            base = 4 + k * d
            if not global_view and r > slot_range[k]:
                for f in range(d):
                    out[i, base + f] = 0.0
                continue
            for f in range(h):
                out[i, base + f] = slot_head[i, k, f]
            out[i, base + h] = rx
            out[i, base + h + 1] = ry
            out[i, base + h + 2] = vel[j, 0]
            out[i, base + h + 3] = vel[j, 1]
            out[i, base + h + 4] = r
            if r > 0.0:
                out[i, base + h + 5] = (hx * rx + hy * ry) / r
                out[i, base + h + 6] = (hx * ry - hy * rx) / r
            else:
                out[i, base + h + 5] = 0.0
                out[i, base + h + 6] = 0.0
    return dist


@numba.njit(cache=True)
def nearest_agents(positions, k, visual_range):
    """Each agent's ``k`` nearest other agents within ``visual_range``, nearest first.

    Ties in distance are broken by agent index (exact ties have probability zero for
    continuous positions); a row with fewer than ``k`` agents in range ends in ``-1``.

    :return: ``(N, k)`` int64 agent indices, ``-1`` for empty slots
    """
    n = positions.shape[0]
    out = np.full((n, k), -1, dtype=np.int64)
    dist = np.empty(n)
    for i in range(n):
        for j in range(n):
            dx = positions[j, 0] - positions[i, 0]
            dy = positions[j, 1] - positions[i, 1]
            r = np.sqrt(dx * dx + dy * dy)
            dist[j] = np.inf if (j == i or r > visual_range) else r
        order = np.argsort(dist, kind="mergesort")  # stable: equal distances keep index order
        for m in range(min(k, n)):
            if dist[order[m]] == np.inf:
                break
            out[i, m] = order[m]
    return out


@numba.njit(cache=True)
def sum_pairwise_distances(positions):
    """``sum_{i<j} ||x_i - x_j||``."""
    n = positions.shape[0]
    total = 0.0
    for i in range(n):
        for j in range(i + 1, n):
            dx = positions[i, 0] - positions[j, 0]
            dy = positions[i, 1] - positions[j, 1]
            total += np.sqrt(dx * dx + dy * dy)
    return total


@numba.njit(cache=True)
def sum_of_norms(vectors):
    """``sum_i ||v_i||``."""
    total = 0.0
    for i in range(vectors.shape[0]):
        total += np.sqrt(vectors[i, 0] ** 2 + vectors[i, 1] ** 2)
    return total


@numba.njit(cache=True)
def distances_to(points, target):
    """``(len(points),)`` distances from each point to ``target`` (2,)."""
    out = np.empty(points.shape[0])
    for i in range(points.shape[0]):
        out[i] = np.sqrt((points[i, 0] - target[0]) ** 2 + (points[i, 1] - target[1]) ** 2)
    return out


@numba.njit(cache=True)
def flee_velocity(prey, pursuers, sense_range, speed):
    """Velocity of ``speed`` along ``sum_j (p - x_j) / ||p - x_j||^2`` over pursuers closer
    than ``sense_range``; zero when none is near (or their pushes cancel)."""
    px, py = 0.0, 0.0
    for j in range(pursuers.shape[0]):
        ax, ay = prey[0] - pursuers[j, 0], prey[1] - pursuers[j, 1]
        d2 = ax * ax + ay * ay
        if d2 < sense_range * sense_range:
            d2 = max(d2, 1e-12)
            px += ax / d2
            py += ay / d2
    norm = np.sqrt(px * px + py * py)
    out = np.zeros(2)
    if norm > 1e-12:
        out[0], out[1] = speed * px / norm, speed * py / norm
    return out


@numba.njit(cache=True)
def resource_terms(agents, pools, obstacles, pool_radius, collision_radius):
    """Resource Collection's reward terms.

    :return: ``sum_i min_r d_ir``, the collision count ``C`` (agent pairs and
        agent-obstacle pairs closer than ``collision_radius``), and ``n_r`` per pool
    """
    n = agents.shape[0]
    nearest_sum = 0.0
    counts = np.zeros(pools.shape[0])
    collisions = 0
    for i in range(n):
        best = np.inf
        for r in range(pools.shape[0]):
            d = np.sqrt((agents[i, 0] - pools[r, 0]) ** 2 + (agents[i, 1] - pools[r, 1]) ** 2)
            best = min(best, d)
            if d <= pool_radius:
                counts[r] += 1.0
        nearest_sum += best
        for j in range(i + 1, n):
            if np.sqrt((agents[i, 0] - agents[j, 0]) ** 2 + (agents[i, 1] - agents[j, 1]) ** 2) < collision_radius:
                collisions += 1
        for o in range(obstacles.shape[0]):
            dx, dy = agents[i, 0] - obstacles[o, 0], agents[i, 1] - obstacles[o, 1]
            if np.sqrt(dx * dx + dy * dy) < collision_radius:
                collisions += 1
    return nearest_sum, collisions, counts


@numba.njit(cache=True)
def min_cost_matching(cost):
    """Minimum-cost perfect matching of the rows of a square ``cost`` matrix to its columns
    (Kuhn-Munkres with potentials, O(n^3); ties go to the lowest column index).

    :return: ``(n,)`` the row matched to each column
    """
    n = cost.shape[0]
    u = np.zeros(n + 1)
    v = np.zeros(n + 1)
    match = np.zeros(n + 1, dtype=np.int64)  # match[j]: the row (1-based) matched to column j
    way = np.zeros(n + 1, dtype=np.int64)
    minv = np.empty(n + 1)
    used = np.zeros(n + 1, dtype=np.bool_)
    for i in range(1, n + 1):
        match[0] = i
        j0 = 0
        minv[:] = np.inf
        used[:] = False
        way[:] = 0
        while match[j0] != 0:
            used[j0] = True
            i0 = match[j0]
            delta, j1 = np.inf, 0
            for j in range(1, n + 1):
                if not used[j]:
                    reduced = cost[i0 - 1, j - 1] - u[i0] - v[j]
                    if reduced < minv[j]:
                        minv[j], way[j] = reduced, j0
                    if minv[j] < delta:
                        delta, j1 = minv[j], j
            for j in range(n + 1):
                if used[j]:
                    u[match[j]] += delta
                    v[j] -= delta
                else:
                    minv[j] -= delta
            j0 = j1
        while j0:
            j1 = way[j0]
            match[j0] = match[j1]
            j0 = j1
    return match[1:] - 1

"""Observation rows -> batched graphs ``(X, H, A, mask)`` for the equivariant networks.

Node 0 is the ego agent, node ``k + 1`` is slot ``k`` of the layout (see :mod:`envs.layout`).

- ``X`` (B, M, 2, 2): channel 0 the position relative to the ego (the ego sits at the
  origin, so the graph is translation-invariant by construction), channel 1 the velocity;
- ``H`` (B, M, F): invariant scalars ``[is_ego, type one-hot, dist, cos, speed, extras]``
  (and ``sin`` when ``use_sin``: a pseudo-scalar, which makes the network SO(2)- but not
  O(2)-equivariant);
- ``A`` (B, M, M): 1 between two present nodes, 0 elsewhere and on the diagonal;
- ``mask`` (B, M): present nodes.

:func:`node_type_indices` gives the type of every node (the same in every row of a layout).

:func:`team_graph` builds the critic's graph of a whole team state instead: the same nodes,
centred on their centroid and without the ego-relative scalars, so that one evaluation
serves every agent of the team (read out at each agent's node).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from envs.layout import EGO_DIM, NODE_TYPES, GraphLayout


class Graph(NamedTuple):
    """A batch of padded graphs."""

    X: torch.Tensor
    H: torch.Tensor
    A: torch.Tensor
    mask: torch.Tensor


def node_feature_dim(layout: GraphLayout, use_sin: bool = False, team: bool = False) -> int:
    """``F``, the width of ``H`` built from ``layout`` (by :func:`team_graph` if ``team``)."""
    type_dim = layout.offsets()["type"].stop - layout.offsets()["type"].start
    if team:
        return type_dim + 1
    return 1 + type_dim + 2 + int(use_sin) + 1 + layout.n_extra


def node_type_indices(layout: GraphLayout) -> torch.Tensor:
    """(M,) long: the :data:`~envs.layout.NODE_TYPES` index of each node of ``layout``'s graphs
    (node 0, the ego, an agent; node ``k + 1`` slot ``k``'s type), for :func:`observation_to_graph`
    and :func:`team_graph` alike."""
    return torch.tensor([NODE_TYPES.index(t) for t in ("agent", *layout.slot_types)], dtype=torch.long)


def observation_to_graph(part: torch.Tensor, layout: GraphLayout, use_sin: bool = False) -> Graph:
    """Build the graph of every row of ``part`` (B, layout.size)."""
    f = layout.offsets()
    ego, slots = layout.split(part)
    batch = part.shape[0]
    present = slots[..., f["present"].start] > 0.5
    mask = torch.cat([present.new_ones(batch, 1), present], dim=1)

    ego_x = torch.stack([torch.zeros_like(ego[:, 0:2]), ego[:, 2:EGO_DIM]], dim=1)  # (B, 2, 2)
    slot_x = torch.stack([slots[..., f["rel_pos"]], slots[..., f["vel"]]], dim=2)  # (B, S, 2, 2)
    X = torch.cat([ego_x[:, None], slot_x], dim=1)

    type_dim = f["type"].stop - f["type"].start
    ego_type = part.new_zeros(batch, 1, type_dim)
    ego_type[..., 0] = 1.0  # the ego is an agent
    scalars = [slots[..., f["dist"]], slots[..., f["cos"]]] + ([slots[..., f["sin"]]] if use_sin else [])
    slot_h = torch.cat(
        [
            part.new_zeros(batch, layout.n_slots, 1),
            slots[..., f["type"]],
            *scalars,
            slot_x[:, :, 1].norm(dim=-1, keepdim=True),
            slots[..., f["extra"]],
        ],
        dim=-1,
    )
    ego_h = torch.cat(
        [
            part.new_ones(batch, 1, 1),
            ego_type,
            part.new_zeros(batch, 1, len(scalars)),
            ego_x[:, None, 1].norm(dim=-1, keepdim=True),
            part.new_zeros(batch, 1, layout.n_extra),
        ],
        dim=-1,
    )
    H = torch.cat([ego_h, slot_h], dim=1)

    m = mask.to(part.dtype)
    A = m[:, :, None] * m[:, None, :] * (1.0 - torch.eye(mask.shape[1], dtype=part.dtype, device=part.device))
    return Graph(X, H, A, mask)


def team_graph(part: torch.Tensor, layout: GraphLayout) -> Graph:
    """The graph of the team state in each row of ``part``, the same for every agent's row.

    Nodes and ``X`` as in :func:`observation_to_graph`, but the positions are centred on the
    centroid of the present nodes and ``H`` holds only ``[type one-hot, speed]``: nothing
    refers to the ego. Rows of two agents of one team state therefore give the same graph,
    up to the order of the nodes (and float rounding), and a permutation-equivariant network
    read out at agent ``a``'s node gives agent ``a``'s output from any agent's row.
    """
    X, _, A, mask = observation_to_graph(part, layout)
    f = layout.offsets()
    _, slots = layout.split(part)
    m = mask.to(part.dtype)
    centroid = (X[:, :, 0] * m[..., None]).sum(1) / m.sum(1, keepdim=True)  # (B, n)
    X = torch.stack([X[:, :, 0] - centroid[:, None], X[:, :, 1]], dim=2)
    type_dim = f["type"].stop - f["type"].start
    ego_type = part.new_zeros(part.shape[0], 1, type_dim)
    ego_type[..., 0] = 1.0
    types = torch.cat([ego_type, slots[..., f["type"]]], dim=1)
    H = torch.cat([types, X[:, :, 1].norm(dim=-1, keepdim=True)], dim=-1)
    return Graph(X, H, A, mask)

"""Group actions on observation rows: rotate/reflect and translate a whole observation.

Used by the ESP baseline (augmentation) and by the tests of the symmetry contract. Under an
orthogonal ``Q`` and a translation ``t``, in every graph part of a row: the ego position
``x -> Q x + t``; the ego velocity and each slot's ``rel_pos`` and ``vel`` ``v -> Q v``;
``sin`` flips sign when ``det Q < 0``; every other field is unchanged.
"""

from __future__ import annotations

import torch

from envs.layout import EGO_DIM, GraphLayout, ObservationLayout


def _transform_part(part: torch.Tensor, layout: GraphLayout, q: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    f = layout.offsets()
    ego, slots = layout.split(part)
    ego, slots = ego.clone(), slots.clone()
    ego[:, 0:2] = torch.einsum("bij,bj->bi", q, ego[:, 0:2]) + t
    ego[:, 2:EGO_DIM] = torch.einsum("bij,bj->bi", q, ego[:, 2:EGO_DIM])
    for name in ("rel_pos", "vel"):
        slots[..., f[name]] = torch.einsum("bij,bsj->bsi", q, slots[..., f[name]])
    slots[..., f["sin"]] = slots[..., f["sin"]] * torch.linalg.det(q).sign()[:, None, None]
    return torch.cat([ego, slots.flatten(-2)], dim=-1)


def transform_observation(
    obs: torch.Tensor, layout: ObservationLayout, q: torch.Tensor, t: torch.Tensor | None = None
) -> torch.Tensor:
    """Apply ``x -> Q x + t`` to rows ``obs`` (B, layout.size).

    :param obs: observation rows
    :param layout: where the graph parts sit in a row
    :param q: ``(2, 2)``, or one ``(B, 2, 2)`` orthogonal matrix per row
    :param t: ``(2,)`` or ``(B, 2)`` translation of positions (default: none)
    """
    batch = obs.shape[0]
    q = q.to(obs.dtype).expand(batch, 2, 2)
    t = obs.new_zeros(batch, 2) if t is None else t.to(obs.dtype).expand(batch, 2)
    parts = [_transform_part(obs[:, layout.actor_slice], layout.actor, q, t)]
    if layout.critic is not None:
        parts.append(_transform_part(obs[:, layout.critic_slice], layout.critic, q, t))
    return torch.cat(parts, dim=-1)


def random_orthogonal(batch: int, generator: torch.Generator | None = None, reflections: bool = True) -> torch.Tensor:
    """``(batch, 2, 2)`` uniformly random rotations, each composed with a reflection w.p. 1/2."""
    phi = torch.rand(batch, generator=generator) * 2 * torch.pi
    c, s = torch.cos(phi), torch.sin(phi)
    q = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)
    if reflections:
        flip = torch.rand(batch, generator=generator) < 0.5
        q[flip, :, 1] = -q[flip, :, 1]
    return q

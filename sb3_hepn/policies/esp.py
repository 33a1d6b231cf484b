"""ESP (Yu et al., ECAI 2023): the MAPPO MLP with O(2) augmentation and a consistency loss."""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import Schedule
from torch import Tensor, nn

from envs.layout import GraphLayout, ObservationLayout
from sb3_hepn.common.symmetry import random_orthogonal, transform_observation
from sb3_hepn.policies.mlp import MAPPOMlpPolicy

__all__ = ["ESPPolicy", "ESPActor", "ESPCritic"]


class _ESPModule(nn.Module):
    """An MLP on one graph part plus a consistency loss on a randomly transformed copy.

    ``coef`` only switches the loss on (> 0); the trainer weights it (``loss_name``'s weight)."""

    loss_name: str

    def __init__(
        self, net: nn.Module, layout: GraphLayout, coef: float, translation_std: float, reflections: bool
    ) -> None:
        super().__init__()
        self.net = net
        self.part_layout = ObservationLayout(actor=layout)  # a row holding this part only
        self.coef, self.translation_std, self.reflections = float(coef), float(translation_std), reflections

    def _transformed(self, part: Tensor) -> tuple[Tensor, Tensor]:
        batch = part.shape[0]
        q = random_orthogonal(batch, reflections=self.reflections).to(device=part.device, dtype=part.dtype)
        t = self.translation_std * th.randn(batch, 2, device=part.device, dtype=part.dtype)
        return transform_observation(part, self.part_layout, q, t), q

    def _consistency(self, out: Tensor, out_t: Tensor, q: Tensor) -> Tensor:
        raise NotImplementedError

    def forward(self, part: Tensor) -> Tensor:
        return self.net(part)

    def forward_with_losses(self, part: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """The output and, with gradients enabled and ``coef > 0``, the unweighted consistency loss."""
        out = self.net(part)
        if not (self.coef > 0 and th.is_grad_enabled()):
            return out, {}
        part_t, q = self._transformed(part)
        return out, {self.loss_name: self._consistency(out, self.net(part_t), q)}


class ESPActor(_ESPModule):
    """ESP actor: ``mu(s)``; with gradients enabled also ``consistency_loss =
    mean_rows ||mu(T s) - Q mu(s)||^2``, ``T s = Q s + t`` with one random ``Q`` in O(2)
    (rotations, and reflections if ``reflections``) and ``t`` per row. Gradients flow through
    both terms."""

    loss_name = "consistency_loss"

    def _consistency(self, out: Tensor, out_t: Tensor, q: Tensor) -> Tensor:
        return (out_t - th.einsum("bij,bj->bi", q, out)).pow(2).sum(-1).mean()


class ESPCritic(_ESPModule):
    """ESP critic: ``V(s)``; with gradients enabled also
    ``value_consistency_loss = mean_rows (V(T s) - V(s))^2`` (normalised value units)."""

    loss_name = "value_consistency_loss"

    def _consistency(self, out: Tensor, out_t: Tensor, q: Tensor) -> Tensor:
        return (out_t - out).pow(2).sum(-1).mean()


class ESPPolicy(MAPPOMlpPolicy):
    """ESP (Yu et al., ECAI 2023): the MAPPO MLP (same architecture and defaults) with a
    symmetry-consistency loss on random O(2) and translation augmentations of the observation.

    In each forward pass with gradients enabled (the trainer's), the actor also evaluates a
    randomly rotated/reflected and translated copy ``T s`` of its observation (one random
    transformation per row, :func:`~sb3_hepn.common.symmetry.transform_observation`); its
    ``consistency_loss`` is ``mean ||mu(T s) - Q mu(s)||^2`` and the critic's
    ``value_consistency_loss`` is ``mean (V(T s) - V(s))^2``, weighted in the PPO loss by
    ``consistency_coef`` and ``value_consistency_coef`` (:meth:`auxiliary_loss_weights`).
    Rollouts (no gradients) cost nothing extra. The augmented copies enter the consistency
    terms only; PPO's losses use the real data.

    :param observation_space: a 1-D ``Box`` of length ``layout.size``
    :param action_space: a 2-D ``Box`` (planar velocity)
    :param lr_schedule: learning-rate schedule of the actor
    :param layout: the observation layout (required)
    :param consistency_coef: weight of the actor's equivariance consistency loss (0: none)
    :param value_consistency_coef: weight of the critic's invariance consistency loss (0: none)
    :param translation_std: standard deviation of the random translation of positions
        (world units; 0: rotations/reflections only)
    :param reflections: augment with reflections as well as rotations
    :param kwargs: the remaining arguments of :class:`MAPPOMlpPolicy` (``net_arch`` ...)
    """

    needs_raw_observations = True

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        layout: ObservationLayout | None = None,
        consistency_coef: float = 1.0,
        value_consistency_coef: float = 1.0,
        translation_std: float = 1.0,
        reflections: bool = True,
        **kwargs: Any,
    ) -> None:
        if action_space.shape != (2,):
            raise ValueError(f"ESPPolicy needs planar actions of shape (2,), got {action_space.shape}")
        for name, value in (
            ("consistency_coef", consistency_coef),
            ("value_consistency_coef", value_consistency_coef),
            ("translation_std", translation_std),
        ):
            if not value >= 0:
                raise ValueError(f"{name} must be >= 0, got {value!r}")
        self.consistency_coef, self.value_consistency_coef = float(consistency_coef), float(value_consistency_coef)
        self.translation_std, self.reflections = float(translation_std), bool(reflections)
        super().__init__(observation_space, action_space, lr_schedule, layout=layout, **kwargs)

    def _build_actor_critic(self) -> tuple[nn.Module, nn.Module]:
        actor_net, critic_net = super()._build_actor_critic()
        critic_layout = self.layout.critic if self.layout.critic is not None else self.layout.actor
        augment = (self.translation_std, self.reflections)
        return (
            ESPActor(actor_net, self.layout.actor, self.consistency_coef, *augment),
            ESPCritic(critic_net, critic_layout, self.value_consistency_coef, *augment),
        )

    def auxiliary_loss_weights(self) -> dict[str, float]:
        return {"consistency_loss": self.consistency_coef, "value_consistency_loss": self.value_consistency_coef}

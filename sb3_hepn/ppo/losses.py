"""The MAPPO loss of one chunk of a minibatch, term by term (the loss of :class:`~sb3_hepn.HEPNPPO`).

:func:`mappo_losses` reads only what it is given: the policy's :class:`~sb3_hepn.policies.base.PolicyEvaluation`
of the chunk, the chunk's samples and one :class:`LossWeights`, the home of every weight.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING

import torch as th
from torch.nn import functional as F

if TYPE_CHECKING:
    from sb3_hepn.policies.base import PolicyEvaluation
    from sb3_hepn.ppo.buffers import TeamRolloutSamples


@dataclass(frozen=True)
class LossWeights:
    """Every weight of HEPNPPO's loss, at one update (schedules already evaluated)::

        loss = policy_loss + ent_coef * entropy_loss + vf_coef * value_loss
               + sum_k auxiliary[k] * auxiliary_loss_k + imitation_coef * imitation_loss

    :param ent_coef: weight of the entropy bonus
    :param vf_coef: weight of the value loss
    :param imitation_coef: weight of the imitation term (0: none)
    :param auxiliary: the weight of each auxiliary loss by name (``"partition_loss"``: the
        algorithm's ``partition_coef``; the policy's own, e.g. ESP's ``"consistency_loss"``)
    """

    ent_coef: float
    vf_coef: float
    imitation_coef: float = 0.0
    auxiliary: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "auxiliary", MappingProxyType(dict(self.auxiliary)))  # frozen all the way down

    def of(self, name: str) -> float:
        """The weight of auxiliary loss ``name`` (a ``KeyError`` naming the known ones if it has none)."""
        if name not in self.auxiliary:
            raise KeyError(
                f"the policy returned an auxiliary loss {name!r} that has no weight "
                f"(weights are given for {sorted(self.auxiliary)})"
            )
        return self.auxiliary[name]


def value_error_loss(error: th.Tensor, huber_delta: float | None) -> th.Tensor:
    """Per-row value loss of ``error = target - prediction``: Huber with ``huber_delta``, or
    ``0.5 * error ** 2`` when it is ``None``."""
    if huber_delta is None:
        return 0.5 * error.pow(2)
    return F.huber_loss(error, th.zeros_like(error), reduction="none", delta=huber_delta)


def mappo_losses(
    evaluation: PolicyEvaluation,
    samples: TeamRolloutSamples,
    advantages: th.Tensor,
    weights: LossWeights,
    clip_range: float,
    clip_range_vf: float | None,
    huber_delta: float | None,
) -> dict[str, th.Tensor]:
    """The named losses of one chunk of rows; ``"loss"`` is their weighted total (see :class:`LossWeights`).

    :param evaluation: the policy's evaluation of the chunk's observations and actions
    :param samples: the chunk's samples, ``returns`` and ``old_values`` in the critic's
        **normalised** units
    :param advantages: the chunk's (normalised) advantages
    :param weights: every weight of the loss
    :param clip_range: PPO's clipping parameter
    :param clip_range_vf: value clipping in normalised units (``None``: none)
    :param huber_delta: delta of the Huber value loss (``None``: ``0.5 * error ** 2``)
    """
    values = evaluation.values.flatten()

    # clipped surrogate policy loss
    log_ratio = evaluation.log_prob - samples.old_log_prob
    ratio = th.exp(log_ratio)
    policy_loss = -th.min(advantages * ratio, advantages * th.clamp(ratio, 1 - clip_range, 1 + clip_range)).mean()

    # Deviation from PPO: Huber value loss on normalised targets, with MAPPO's max(unclipped, clipped)
    value_loss = value_error_loss(samples.returns - values, huber_delta)
    if clip_range_vf is not None:
        values_clipped = samples.old_values + th.clamp(values - samples.old_values, -clip_range_vf, clip_range_vf)
        value_loss = th.max(value_loss, value_error_loss(samples.returns - values_clipped, huber_delta))
    value_loss = value_loss.mean()

    # entropy bonus (the log-probabilities' estimate where the entropy has no closed form)
    entropy = evaluation.entropy
    entropy_loss = -th.mean(-evaluation.log_prob) if entropy is None else -th.mean(entropy)

    # auxiliary losses (partition, consistency, DAG), each with its own weight
    auxiliary = dict(evaluation.auxiliary_losses)
    loss = policy_loss + weights.ent_coef * entropy_loss + weights.vf_coef * value_loss
    for name, aux_loss in auxiliary.items():
        loss = loss + weights.of(name) * aux_loss

    # Deviation from MAPPO: the expert's commands as regression targets of the action means
    if weights.imitation_coef > 0:
        imitation_loss = (evaluation.mean_actions - samples.expert_actions).pow(2).sum(-1).mean()
        auxiliary["imitation_loss"] = imitation_loss
        loss = loss + weights.imitation_coef * imitation_loss

    with th.no_grad():
        clip_fraction = th.mean((th.abs(ratio - 1) > clip_range).float())
        approx_kl = th.mean((ratio - 1) - log_ratio)
    return {
        "loss": loss,
        "policy_gradient_loss": policy_loss,
        "value_loss": value_loss,
        "entropy_loss": entropy_loss,
        **auxiliary,
        "clip_fraction": clip_fraction,
        "approx_kl": approx_kl,
    }

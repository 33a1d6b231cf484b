"""The MAPPO loss of one chunk of a minibatch, term by term (the loss of :class:`~sb3_hepn.HEPNPPO`)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch as th
from torch.nn import functional as F

if TYPE_CHECKING:
    from sb3_hepn.ppo.buffers import TeamRolloutSamples
    from sb3_hepn.ppo.ppo import HEPNPPO


def value_error_loss(error: th.Tensor, huber_delta: float | None) -> th.Tensor:
    """Per-row value loss of ``error = target - prediction``: Huber with ``huber_delta``, or
    ``0.5 * error ** 2`` when it is ``None``."""
    if huber_delta is None:
        return 0.5 * error.pow(2)
    return F.huber_loss(error, th.zeros_like(error), reduction="none", delta=huber_delta)


def mappo_losses(model: HEPNPPO, batch: TeamRolloutSamples, rows: slice, advantages: th.Tensor,
                 clip_range: float, clip_range_vf: float | None, team_size: int | None,
                 imitation_coef: float = 0.0) -> dict[str, th.Tensor]:
    """The named losses of minibatch rows ``rows``; ``"loss"`` is their weighted total::

        loss = policy_loss + ent_coef * entropy_loss + vf_coef * value_loss
               + partition_coef * partition_loss + (any other auxiliary loss)
               + imitation_coef * imitation_loss

    :param model: the algorithm (its policy and loss coefficients)
    :param batch: the minibatch
    :param rows: the chunk of its rows to evaluate
    :param advantages: the minibatch's (normalised) advantages
    :param clip_range: PPO's clipping parameter
    :param clip_range_vf: value clipping in normalised units (``None``: none)
    :param team_size: the rows come in whole teams of this many agents (``None``: row by row)
    :param imitation_coef: weight of the squared distance between the action means and the
        expert's commands (``batch.expert_actions``); 0: no imitation term
    """
    policy = model.policy
    values, log_prob, entropy = policy.evaluate_actions_normalized(batch.observations[rows], batch.actions[rows],
                                                                   team_size)
    values = values.flatten()
    # Deviation from PPO: old values are stored de-normalised (for GAE) and re-normalised here
    returns = policy.normalize_values(batch.returns[rows])
    old_values = policy.normalize_values(batch.old_values[rows])

    # clipped surrogate policy loss
    log_ratio = log_prob - batch.old_log_prob[rows]
    ratio = th.exp(log_ratio)
    adv = advantages[rows]
    policy_loss = -th.min(adv * ratio, adv * th.clamp(ratio, 1 - clip_range, 1 + clip_range)).mean()

    # Deviation: Huber value loss on normalised targets, with MAPPO's max(unclipped, clipped)
    value_loss = value_error_loss(returns - values, model.huber_delta)
    if clip_range_vf is not None:
        values_clipped = old_values + th.clamp(values - old_values, -clip_range_vf, clip_range_vf)
        value_loss = th.max(value_loss, value_error_loss(returns - values_clipped, model.huber_delta))
    value_loss = value_loss.mean()

    entropy_loss = -th.mean(-log_prob) if entropy is None else -th.mean(entropy)

    # auxiliary losses: the partition loss weighted by partition_coef, any other as it is
    auxiliary = policy.auxiliary_losses()
    loss = policy_loss + model.ent_coef * entropy_loss + model.vf_coef * value_loss
    for name, aux_loss in auxiliary.items():
        loss = loss + (model.partition_coef if name == "partition_loss" else 1.0) * aux_loss

    # Deviation from MAPPO: the expert's commands as regression targets of the action means
    if imitation_coef > 0:
        imitation_loss = (policy.last_mean_actions - batch.expert_actions[rows]).pow(2).sum(-1).mean()
        auxiliary = {**auxiliary, "imitation_loss": imitation_loss}
        loss = loss + imitation_coef * imitation_loss

    with th.no_grad():
        clip_fraction = th.mean((th.abs(ratio - 1) > clip_range).float())
        approx_kl = th.mean((ratio - 1) - log_ratio)
    return {"loss": loss, "policy_gradient_loss": policy_loss, "value_loss": value_loss,
            "entropy_loss": entropy_loss, **auxiliary, "clip_fraction": clip_fraction, "approx_kl": approx_kl}

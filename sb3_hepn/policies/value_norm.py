"""Running normalisation of value targets (MAPPO's ``ValueNorm``).

The critic learns to predict *normalised* returns ``(G - mu) / sigma``, where ``mu`` and
``sigma`` are running estimates over the value targets seen so far. GAE and bootstrapping
need values in reward units, so the policy de-normalises the critic's output before it
leaves :meth:`~sb3_hepn.policies.MAPPOPolicy.forward` or
:meth:`~sb3_hepn.policies.MAPPOPolicy.predict_values`.

The statistics follow the MAPPO reference (``onpolicy/utils/valuenorm.py``): exponential
moving averages of the mean and of the mean of squares with weight ``beta`` per update,
debiased as in Adam, and a floor on the variance. They are registered buffers, so they
travel with the policy's ``state_dict`` (``policy.pth`` in an SB3 zip).
"""

from __future__ import annotations

import torch as th
from torch import nn


class ValueNorm(nn.Module):
    """Running mean and standard deviation of scalar value targets.

    ``update(x)`` moves the statistics towards the batch's mean and mean of squares::

        m   <- beta * m   + (1 - beta) * mean(x)
        m2  <- beta * m2  + (1 - beta) * mean(x ** 2)
        d   <- beta * d   + (1 - beta)                 (debiasing term)
        mu  = m / max(d, epsilon),  var = max(m2 / max(d, epsilon) - mu ** 2, min_var)

    With ``beta`` close to 1 (MAPPO's 0.99999) and K updates, K << 1 / (1 - beta), the
    debiased estimates are the plain average over the updates of the batch statistics.
    Before the first update ``mu = 0`` and ``var = min_var``.

    The statistics are kept in float64 (buffers ``running_mean``, ``running_mean_sq``,
    ``debiasing_term``); inputs of any floating dtype come back in their own dtype, and
    gradients flow through :meth:`normalize` and :meth:`denormalize` (both are affine).

    :param beta: weight of the old statistics in each update (MAPPO: 0.99999)
    :param epsilon: floor on the debiasing term (MAPPO: 1e-5)
    :param min_var: floor on the variance (MAPPO: 1e-2), so that near-constant targets
        are not blown up
    """

    running_mean: th.Tensor
    running_mean_sq: th.Tensor
    debiasing_term: th.Tensor

    def __init__(self, beta: float = 0.99999, epsilon: float = 1e-5, min_var: float = 1e-2) -> None:
        super().__init__()
        if not 0.0 < beta < 1.0:
            raise ValueError(f"beta must be in (0, 1), got {beta!r}")
        if not epsilon > 0.0:
            raise ValueError(f"epsilon must be > 0, got {epsilon!r}")
        if not min_var > 0.0:
            raise ValueError(f"min_var must be > 0, got {min_var!r}")
        self.beta = float(beta)
        self.epsilon = float(epsilon)
        self.min_var = float(min_var)
        self.register_buffer("running_mean", th.zeros((), dtype=th.float64))
        self.register_buffer("running_mean_sq", th.zeros((), dtype=th.float64))
        self.register_buffer("debiasing_term", th.zeros((), dtype=th.float64))

    @th.no_grad()
    def update(self, x: th.Tensor) -> None:
        """Fold one batch of value targets (any shape, all elements count) into the statistics.

        :param x: value targets (e.g. the rollout's returns)
        """
        x = th.as_tensor(x).detach().to(device=self.running_mean.device, dtype=th.float64).reshape(-1)
        if x.numel() == 0:
            return
        if not bool(th.isfinite(x).all()):
            raise ValueError("ValueNorm.update got non-finite value targets")
        w = self.beta
        self.running_mean.mul_(w).add_(x.mean() * (1.0 - w))
        self.running_mean_sq.mul_(w).add_((x * x).mean() * (1.0 - w))
        self.debiasing_term.mul_(w).add_(1.0 - w)

    def mean_var(self) -> tuple[th.Tensor, th.Tensor]:
        """Debiased running mean and variance (float64 scalars)."""
        debias = self.debiasing_term.clamp(min=self.epsilon)
        mean = self.running_mean / debias
        mean_sq = self.running_mean_sq / debias
        var = (mean_sq - mean * mean).clamp(min=self.min_var)
        return mean, var

    def mean_std(self) -> tuple[float, float]:
        """Debiased running mean and standard deviation, as Python floats."""
        mean, var = self.mean_var()
        return float(mean), float(var.sqrt())

    def normalize(self, x: th.Tensor) -> th.Tensor:
        """``(x - mu) / sigma``, in ``x``'s dtype.

        :param x: values in reward units
        """
        mean, var = self.mean_var()
        return ((x.to(th.float64) - mean) / var.sqrt()).to(x.dtype)

    def denormalize(self, x: th.Tensor) -> th.Tensor:
        """``x * sigma + mu``, in ``x``'s dtype: the inverse of :meth:`normalize`.

        :param x: values in normalised units (e.g. the critic's output)
        """
        mean, var = self.mean_var()
        return (x.to(th.float64) * var.sqrt() + mean).to(x.dtype)

    def extra_repr(self) -> str:
        return f"beta={self.beta}, epsilon={self.epsilon}, min_var={self.min_var}"

"""Action distributions with an O(n)-equivariant bound: a radially squashed isotropic Gaussian.

Per-axis clipping (or SB3's per-axis tanh squash) of an isotropic Gaussian breaks its
symmetry: the executed command of a box ``[-v, v]^2`` reaches speed ``sqrt(2) v`` along the
diagonals only. :class:`RadialSquashedGaussian` squashes the **norm** instead, so the action
lies in the closed disc of radius ``v`` and ``pi(Q a | Q mean) = pi(a | mean)`` for every
orthogonal ``Q``.

**The map.** ``u ~ N(mean, sigma^2 I)`` in ``R^n`` and

    ``a = f(u) = g(|u|) u / |u|``,  ``g(r) = v tanh(r / v)``,

the identity to first order at 0 (``f(u) = u + O(|u|^3)``), with ``|f(u)| < v``.

**Its log-determinant.** For a radial map ``f(u) = g(r) u / r``, the Jacobian has the
eigenvalue ``g'(r)`` along ``u`` and ``g(r) / r`` on the ``n - 1`` directions orthogonal to
it, so with ``x = r / v``

    ``log |det J(u)| = log g'(r) + (n - 1) log(g(r) / r)
    = log(1 - tanh(x)^2) + (n - 1) log(tanh(x) / x)``

and ``log pi(a) = log N(u; mean, sigma^2 I) - log |det J(u)|`` with ``u = f^{-1}(a) =
v atanh(|a| / v) a / |a|``. Near 0 (``x < 1e-2``) every term uses its Taylor series in ``x^2``
(finite values and gradients at ``u = 0``); the inverse clamps ``|a| / v`` to ``1 - eps``
(the dtype's machine epsilon), as SB3's ``TanhBijector.inverse`` does.
"""

from __future__ import annotations

import math
from typing import TypeVar

import torch as th
from stable_baselines3.common.distributions import DiagGaussianDistribution

__all__ = ["RadialSquashedGaussian", "radial_tanh", "radial_atanh", "radial_tanh_log_det"]

SelfRadialSquashedGaussian = TypeVar("SelfRadialSquashedGaussian", bound="RadialSquashedGaussian")

#: below this ``|u| / v`` (or ``|a| / v``), the series in ``x^2`` replace the closed forms
SERIES_BELOW = 1e-2


def _split(vectors: th.Tensor, radius: float) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """``(small, norm_safe, s_safe)`` of vectors ``(..., n)``: rows of norm below ``SERIES_BELOW *
    radius``, their norm ``(..., 1)`` with 1 in place of the small ones, and ``|vectors|^2 /
    radius^2`` ``(..., 1)`` with 0 in place of the others. Each branch of a ``th.where`` gets only
    inputs where it is finite, so that the branch not taken adds no NaN to the gradient."""
    squared = vectors.pow(2).sum(-1, keepdim=True)
    small = squared < (SERIES_BELOW * radius) ** 2
    norm_safe = th.sqrt(th.where(small, th.ones_like(squared), squared))
    return small, norm_safe, th.where(small, squared, th.zeros_like(squared)) / radius**2


def radial_tanh(u: th.Tensor, radius: float) -> th.Tensor:
    """``f(u) = radius * tanh(|u| / radius) * u / |u|`` over the last axis (``f(0) = 0``).

    Computed as ``(radius * tanh(x)) * (u / |u|)``, so that no component exceeds ``radius``
    (``|u_i| <= |u|`` holds in floating point): clipping to the box ``[-radius, radius]^n``
    never changes ``f(u)``; the norm may exceed ``radius`` by rounding only.

    :param u: pre-squash vectors ``(..., n)``
    :param radius: the bound ``v > 0``
    """
    small, norm_safe, s = _split(u, radius)
    big = (radius * th.tanh(norm_safe / radius)) * (u / norm_safe)
    series = u * (1.0 - s / 3.0 + 2.0 * s.pow(2) / 15.0)  # tanh(x) / x
    return th.where(small, series, big)


def radial_atanh(a: th.Tensor, radius: float) -> th.Tensor:
    """The inverse of :func:`radial_tanh`: ``radius * atanh(|a| / radius) * a / |a|``, with
    ``|a| / radius`` clamped to ``1 - eps`` (actions on or beyond the bound map to a finite ``u``).

    :param a: actions ``(..., n)``
    :param radius: the bound ``v > 0``
    """
    small, norm_safe, s = _split(a, radius)
    y = (norm_safe / radius).clamp(max=1.0 - th.finfo(a.dtype).eps)
    big = (radius * th.atanh(y)) * (a / norm_safe)
    series = a * (1.0 + s / 3.0 + s.pow(2) / 5.0)  # atanh(y) / y
    return th.where(small, series, big)


def radial_tanh_log_det(u: th.Tensor, radius: float) -> th.Tensor:
    """``log |det J(u)|`` of :func:`radial_tanh`: ``log(1 - tanh(x)^2) + (n - 1) log(tanh(x) / x)``
    with ``x = |u| / radius``.

    :param u: pre-squash vectors ``(..., n)``
    :param radius: the bound ``v > 0``
    :return: ``(...)``
    """
    small, norm_safe, s = _split(u, radius)
    x = norm_safe / radius
    # log(1 - tanh^2 x) = 2 (log 2 - x - softplus(-2x)), stable for large x (as SB3's SAC)
    log_sech2 = th.where(small, -s + s.pow(2) / 6.0, 2.0 * (math.log(2.0) - x - th.nn.functional.softplus(-2.0 * x)))
    log_h = th.where(small, -s / 3.0 + 7.0 * s.pow(2) / 90.0, th.log(th.tanh(x)) - th.log(x))
    return (log_sech2 + (u.shape[-1] - 1) * log_h).squeeze(-1)


def _log_det_of_action(a: th.Tensor, radius: float) -> th.Tensor:
    """``log |det J(f^{-1}(a))|`` from the action itself (``tanh(x) = |a| / radius``, clamped as
    in :func:`radial_atanh`): no round trip through ``tanh``."""
    small, norm_safe, s = _split(a, radius)
    y = (norm_safe / radius).clamp(max=1.0 - th.finfo(a.dtype).eps)
    log_sech2 = th.where(small, th.log1p(-s), th.log1p(-y) + th.log1p(y))
    log_h = th.where(small, -s / 3.0 - 13.0 * s.pow(2) / 90.0, th.log(y) - th.log(th.atanh(y)))
    return (log_sech2 + (a.shape[-1] - 1) * log_h).squeeze(-1)


class RadialSquashedGaussian(DiagGaussianDistribution):
    """An isotropic Gaussian ``u ~ N(mean, sigma^2 I)`` squashed radially into the closed ball of radius ``radius``.

    ``a = radius * tanh(|u| / radius) * u / |u|`` (:func:`radial_tanh`; the module docstring
    gives the map, its exact log-determinant and the numerics). The density is invariant,
    ``pi(Q a | Q mean) = pi(a | mean)`` for every orthogonal ``Q``, when ``log_std`` is one
    shared value (shape ``(1,)``), as :class:`~sb3_hepn.policies.base.MAPPOPolicy` has it.

    - :meth:`mode` is ``f(mean)``, the deterministic action;
    - :meth:`sample` draws ``u`` with the reparametrisation trick and returns ``f(u)`` (the
      pre-squash sample is kept in :attr:`gaussian_actions`, as SB3's squashed Gaussian does);
    - :meth:`log_prob` inverts the actions (clamped at the bound) unless ``gaussian_actions``
      is given: a stored action gets the same log-probability in rollouts and in training;
    - :meth:`entropy` is ``None``: there is no closed form (as for SB3's
      ``SquashedDiagGaussianDistribution``); the PPO loss then uses ``-log_prob``.

    :param action_dim: ``n``, the dimension of the actions
    :param radius: ``v``, the bound on the action's norm (``v_max``)
    """

    def __init__(self, action_dim: int, radius: float = 1.0) -> None:
        super().__init__(action_dim)
        if not (math.isfinite(radius) and radius > 0):
            raise ValueError(f"radius must be a positive finite number, got {radius!r}")
        self.radius = float(radius)
        self.gaussian_actions: th.Tensor | None = None

    def squash(self, u: th.Tensor) -> th.Tensor:
        """``f(u)``, :func:`radial_tanh` with this distribution's radius."""
        return radial_tanh(u, self.radius)

    def unsquash(self, actions: th.Tensor) -> th.Tensor:
        """``f^{-1}(a)``, :func:`radial_atanh` with this distribution's radius."""
        return radial_atanh(actions, self.radius)

    def log_prob(self, actions: th.Tensor, gaussian_actions: th.Tensor | None = None) -> th.Tensor:
        """``log N(u; mean, sigma^2 I) - log |det J(u)|`` of actions ``(B, n)``.

        :param actions: actions in the ball
        :param gaussian_actions: their pre-squash ``u`` if known (a fresh sample); ``None``:
            ``u = f^{-1}(a)``, with the log-determinant computed from ``a`` directly
        :return: ``(B,)``
        """
        if gaussian_actions is None:
            gaussian_actions = self.unsquash(actions)
            log_det = _log_det_of_action(actions, self.radius)
        else:
            log_det = radial_tanh_log_det(gaussian_actions, self.radius)
        return super().log_prob(gaussian_actions) - log_det

    def entropy(self) -> th.Tensor | None:
        """``None``: no closed form (estimate it with ``-log_prob``)."""
        return None

    def sample(self) -> th.Tensor:
        """``f(u)`` of a reparametrised ``u ~ N(mean, sigma^2 I)``."""
        self.gaussian_actions = super().sample()
        return self.squash(self.gaussian_actions)

    def mode(self) -> th.Tensor:
        """``f(mean)``: the deterministic action."""
        self.gaussian_actions = super().mode()
        return self.squash(self.gaussian_actions)

    def log_prob_from_params(self, mean_actions: th.Tensor, log_std: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """A sample of the distribution ``(mean_actions, log_std)`` and its log-probability (from its exact ``u``)."""
        actions = self.actions_from_params(mean_actions, log_std)
        return actions, self.log_prob(actions, self.gaussian_actions)

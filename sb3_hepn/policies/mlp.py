"""MAPPO's MLP baseline (HARL's ``MLPBase``): not equivariant, the yardstick of the graph policies."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.type_aliases import Schedule
from torch import nn

from envs.layout import ObservationLayout
from sb3_hepn.policies.base import MAPPOPolicy

__all__ = ["MAPPOMlpPolicy"]


def _mlp(
    in_dim: int, hidden: list[int], activation_fn: type[nn.Module], feature_norm: bool, hidden_layer_norm: bool
) -> tuple[nn.Sequential, int]:
    layers: list[nn.Module] = [nn.LayerNorm(in_dim)] if feature_norm else []
    last = in_dim
    for size in hidden:
        layers += [nn.Linear(last, size), activation_fn()]
        if hidden_layer_norm:
            layers.append(nn.LayerNorm(size))
        last = size
    return nn.Sequential(*layers), last


def _init_linear(module: nn.Module, gain: float) -> None:
    if isinstance(module, nn.Linear):
        nn.init.orthogonal_(module.weight, gain=gain)
        nn.init.zeros_(module.bias)


class MAPPOMlpPolicy(MAPPOPolicy):
    """The MLP baseline of MAPPO (HARL's ``MLPBase``): not equivariant.

    Actor: ``LayerNorm(inputs)`` (Table 1, "use feature normalization") then the hidden layers
    ``Linear -> activation -> LayerNorm`` then ``Linear(act_dim)``. Critic: the same on the
    critic's part, then ``Linear(1)``. ReLU by default, as in HARL and the MAPPO reference
    (SB3's PPO uses Tanh). Orthogonal initialisation as in SB3: gain sqrt(2) for hidden layers,
    0.01 for the action output, 1 for the value output, zero biases.

    :param observation_space: a 1-D ``Box`` of length ``layout.size``
    :param action_space: a 1-D ``Box``
    :param lr_schedule: learning-rate schedule of the actor
    :param layout: the observation layout (required)
    :param net_arch: hidden sizes, for both networks (a list) or per network
        (``dict(pi=[...], vf=[...])``); default ``[128, 128]`` (Table 1, "hidden size 128")
    :param activation_fn: activation of the hidden layers
    :param ortho_init: use orthogonal initialisation
    :param feature_norm: LayerNorm on the network inputs
    :param hidden_layer_norm: LayerNorm after each hidden activation (HARL's MLP layer)
    :param kwargs: the remaining arguments of :class:`MAPPOPolicy`
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        layout: ObservationLayout | None = None,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        ortho_init: bool = True,
        feature_norm: bool = True,
        hidden_layer_norm: bool = True,
        **kwargs: Any,
    ) -> None:
        if net_arch is None:
            net_arch = [128, 128]
        if isinstance(net_arch, dict):
            if set(net_arch) != {"pi", "vf"}:
                raise ValueError(f"net_arch as a dict needs exactly the keys 'pi' and 'vf', got {sorted(net_arch)}")
            self._pi_arch, self._vf_arch = list(net_arch["pi"]), list(net_arch["vf"])
        else:
            self._pi_arch = self._vf_arch = list(net_arch)
        self.net_arch, self.activation_fn, self.ortho_init = net_arch, activation_fn, ortho_init
        self.feature_norm, self.hidden_layer_norm = feature_norm, hidden_layer_norm
        super().__init__(observation_space, action_space, lr_schedule, layout=layout, **kwargs)

    def _build_actor_critic(self) -> tuple[nn.Module, nn.Module]:
        actor_in = self.layout.actor.size
        critic_in = actor_in if self.layout.critic is None else self.layout.critic.size
        norms = (self.feature_norm, self.hidden_layer_norm)
        actor_body, actor_out = _mlp(actor_in, self._pi_arch, self.activation_fn, *norms)
        critic_body, critic_out = _mlp(critic_in, self._vf_arch, self.activation_fn, *norms)
        action_net = nn.Linear(actor_out, self.action_dim)
        value_net = nn.Linear(critic_out, 1)
        if self.ortho_init:
            gains = ((actor_body, np.sqrt(2)), (critic_body, np.sqrt(2)), (action_net, 0.01), (value_net, 1.0))
            for module, gain in gains:
                module.apply(lambda m, gain=gain: _init_linear(m, gain))
        return nn.Sequential(actor_body, action_net), nn.Sequential(critic_body, value_net)

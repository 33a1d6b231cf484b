"""A toy multi-agent VecEnv and toy MAPPO policies for the policy and trainer tests."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv
from torch import nn

from envs.layout import GraphLayout, ObservationLayout
from sb3_hepn.policies.base import MAPPOPolicy
from sb3_hepn.policies.mlp import MAPPOMlpPolicy
from sb3_hepn.ppo import HEPNPPO

LAYOUT = ObservationLayout(actor=GraphLayout(slot_types=("agent",) * 2), critic=GraphLayout(slot_types=("agent",) * 3))


class PointEnv(gym.Env):
    """One point that should move to the origin; the rest of the row is noise.

    The ego block of both parts holds ``(x, y, 0, 0)``; reward ``-||x||``; 20 steps, then
    truncation. ``reward_scale`` multiplies the reward.
    """

    def __init__(self, layout: ObservationLayout = LAYOUT, horizon: int = 20, reward_scale: float = 1.0) -> None:
        self.layout = layout
        self.horizon = horizon
        self.reward_scale = reward_scale
        self.observation_space = spaces.Box(-np.inf, np.inf, (layout.size,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def _obs(self) -> np.ndarray:
        obs = 0.1 * self.np_random.normal(size=self.layout.size).astype(np.float32)
        obs[self.layout.actor_slice][:4] = (*self.pos, 0.0, 0.0)
        if self.layout.critic is not None:
            obs[self.layout.critic_slice][:4] = (*self.pos, 0.0, 0.0)
        return obs

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(-2.0, 2.0, size=2)
        self.t = 0
        return self._obs(), {}

    def step(self, action: np.ndarray):
        self.pos = self.pos + 0.2 * np.clip(action, -1.0, 1.0)
        self.t += 1
        return self._obs(), -self.reward_scale * float(np.linalg.norm(self.pos)), False, self.t >= self.horizon, {}


def make_env(n: int = 4, layout: ObservationLayout = LAYOUT, reward_scale: float = 1.0) -> DummyVecEnv:
    return DummyVecEnv([lambda: PointEnv(layout, reward_scale=reward_scale) for _ in range(n)])


def make_model(env=None, policy=MAPPOMlpPolicy, layout: ObservationLayout = LAYOUT, **kwargs) -> HEPNPPO:
    policy_kwargs: dict = {"layout": layout}
    if issubclass(policy, MAPPOMlpPolicy):
        policy_kwargs["net_arch"] = [32, 32]
    policy_kwargs.update(kwargs.pop("policy_kwargs", {}))
    kwargs.setdefault("n_steps", 16)
    kwargs.setdefault("seed", 0)
    return HEPNPPO(policy, env if env is not None else make_env(), policy_kwargs=policy_kwargs, **kwargs)


def collect(model: HEPNPPO) -> None:
    """Fill the model's rollout buffer once (what ``learn`` does before ``train``)."""
    model._setup_learn(model.n_steps * model.n_envs, callback=None)
    model.collect_rollouts(model.env, model._init_callback(None), model.rollout_buffer, model.n_steps)


def params(module: nn.Module) -> dict[str, th.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


class _AuxModule(nn.Module):
    """Wraps a network; its auxiliary loss ``name`` is ``mean_rows(obs_0 ** 2) * sum(aux ** 2)``.

    ``aux`` enters nothing but the auxiliary loss, so it moves only through that term.
    """

    def __init__(self, net: nn.Module, name: str = "partition_loss") -> None:
        super().__init__()
        self.net = net
        self.aux = nn.Parameter(th.tensor([1.0, -2.0]))
        self.name = name

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.net(x)

    def forward_with_losses(self, x: th.Tensor) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        return self.net(x), {self.name: (x[:, 0] ** 2).mean() * (self.aux**2).sum()}


class AuxPolicy(MAPPOMlpPolicy):
    """The MLP policy with a partition loss on both the actor and the critic."""

    aux_name = "partition_loss"

    def _build_actor_critic(self) -> tuple[nn.Module, nn.Module]:
        actor, critic = super()._build_actor_critic()
        return _AuxModule(actor, self.aux_name), _AuxModule(critic, self.aux_name)


class OtherAuxPolicy(AuxPolicy):
    """The same with an auxiliary loss of another name, weighted by the policy (3.0), not by partition_coef."""

    aux_name = "consistency_loss"
    aux_weight = 3.0

    def auxiliary_loss_weights(self) -> dict[str, float]:
        return {self.aux_name: self.aux_weight}


class SharedPolicy(MAPPOPolicy):
    """Violates the contract: actor and critic share a layer."""

    def _build_actor_critic(self) -> tuple[nn.Module, nn.Module]:
        shared = nn.Linear(self.layout.actor.size, 8)
        return nn.Sequential(shared, nn.Linear(8, self.action_dim)), nn.Sequential(shared, nn.Linear(8, 1))

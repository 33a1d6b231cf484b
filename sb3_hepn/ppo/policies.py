"""Policy aliases of :class:`~sb3_hepn.ppo.HEPNPPO` (sb3-contrib style): ``HEPNPPO("<alias>", env)``."""

from __future__ import annotations

from stable_baselines3.common.policies import BasePolicy

from sb3_hepn.baselines import EGNNPolicy, ESPPolicy, GNNPolicy
from sb3_hepn.policies import HEPNPolicy, MAPPOMlpPolicy, MAPPOPolicy

MlpPolicy = MAPPOMlpPolicy

POLICY_ALIASES: dict[str, type[BasePolicy]] = {
    "MlpPolicy": MAPPOMlpPolicy,
    "HEPNPolicy": HEPNPolicy,
    "EGNNPolicy": EGNNPolicy,
    "GNNPolicy": GNNPolicy,
    "ESPPolicy": ESPPolicy,
}

__all__ = ["POLICY_ALIASES", "MlpPolicy", "MAPPOMlpPolicy", "MAPPOPolicy", "HEPNPolicy", "EGNNPolicy", "GNNPolicy", "ESPPolicy"]

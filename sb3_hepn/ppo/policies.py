"""Policy aliases of :class:`~sb3_hepn.ppo.HEPNPPO` (sb3-contrib style): ``HEPNPPO("<alias>", env)``."""

from __future__ import annotations

from stable_baselines3.common.policies import BasePolicy

from sb3_hepn.policies.esp import ESPPolicy
from sb3_hepn.policies.gcs import GCSPolicy
from sb3_hepn.policies.graph import EGNNPolicy, GNNPolicy, HEPNPolicy
from sb3_hepn.policies.mlp import MAPPOMlpPolicy

MlpPolicy = MAPPOMlpPolicy

#: alias -> policy class: the one list of the policies ``HEPNPPO`` trains
POLICY_ALIASES: dict[str, type[BasePolicy]] = {
    "MlpPolicy": MAPPOMlpPolicy,
    "HEPNPolicy": HEPNPolicy,
    "EGNNPolicy": EGNNPolicy,
    "GNNPolicy": GNNPolicy,
    "ESPPolicy": ESPPolicy,
    "GCSPolicy": GCSPolicy,
}

__all__ = ["POLICY_ALIASES", "MlpPolicy"]

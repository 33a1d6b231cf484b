"""sb3-hepn: Hierarchical Equivariant Policy Networks for multi-agent RL on Stable-Baselines3.

Public names are imported lazily, so that ``import sb3_hepn`` stays cheap and the
environment-side tools (wrappers, vectorisation) do not pull in every policy.
"""

from __future__ import annotations

import importlib
from typing import Any

from sb3_hepn import legacy_paths

legacy_paths.install()

__version__ = "0.1.0"

_EXPORTS = {
    "CentralisedCriticWrapper": "sb3_hepn.common.wrappers",
    "DifferenceRewardWrapper": "sb3_hepn.common.wrappers",
    "make_vec_env": "sb3_hepn.common.vec_env",
    "SwarmVecEnv": "sb3_hepn.common.vec_env",
    "ValueNorm": "sb3_hepn.policies.value_norm",
    "HEPNPPO": "sb3_hepn.ppo",
    "HEPNSAC": "sb3_hepn.sac",
    "HEPNPolicy": "sb3_hepn.policies",
    "EGNNPolicy": "sb3_hepn.policies",
    "GNNPolicy": "sb3_hepn.policies",
    "MAPPOPolicy": "sb3_hepn.policies.base",
    "MAPPOMlpPolicy": "sb3_hepn.policies.mlp",
    "ESPPolicy": "sb3_hepn.policies.esp",
    "GCSPolicy": "sb3_hepn.policies.gcs",
    "Controller": "sb3_hepn.deploy.controller",
    "load_model": "sb3_hepn.run.models",
    "evaluate_policy": "sb3_hepn.common.evaluation",
    "EvalCallback": "sb3_hepn.common.callbacks",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'sb3_hepn' has no attribute {name!r}")

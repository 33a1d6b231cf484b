"""Policy aliases of :class:`~sb3_hepn.ppo.HEPNPPO` (sb3-contrib style).

``POLICY_ALIASES`` maps the names accepted as ``HEPNPPO("<alias>", env)`` to classes of
:mod:`sb3_hepn.policies`. An alias whose class does not exist (yet) in that module is left
out, so adding ``HEPNPolicy`` to :mod:`sb3_hepn.policies` registers ``"HEPNPolicy"`` with
no change here. Other classes can be registered at run time with
``HEPNPPO.policy_aliases["Name"] = cls``.
"""

from __future__ import annotations

from stable_baselines3.common.policies import BasePolicy

from sb3_hepn import policies as _policies
from sb3_hepn.policies import MAPPOMlpPolicy, MAPPOPolicy

#: alias -> name of the class in :mod:`sb3_hepn.policies`
_ALIAS_NAMES: dict[str, str] = {
    "MlpPolicy": "MAPPOMlpPolicy",
    "HEPNPolicy": "HEPNPolicy",
}

POLICY_ALIASES: dict[str, type[BasePolicy]] = {
    alias: getattr(_policies, name) for alias, name in _ALIAS_NAMES.items() if hasattr(_policies, name)
}

MlpPolicy = MAPPOMlpPolicy

__all__ = ["POLICY_ALIASES", "MlpPolicy", "MAPPOMlpPolicy", "MAPPOPolicy"]
if "HEPNPolicy" in POLICY_ALIASES:
    HEPNPolicy = POLICY_ALIASES["HEPNPolicy"]
    __all__.append("HEPNPolicy")

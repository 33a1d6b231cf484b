"""HEPNSAC: off-policy SAC for parameter-sharing teams (whole-team replay, equivariant actors, graph Q critics)."""

from sb3_hepn.sac.buffers import TeamReplayBuffer
from sb3_hepn.sac.policies import POLICY_ALIASES, EGNNSACPolicy, HEPNSACPolicy, MlpSACPolicy, TeamSACPolicy
from sb3_hepn.sac.sac import HEPNSAC

__all__ = [
    "HEPNSAC",
    "POLICY_ALIASES",
    "EGNNSACPolicy",
    "HEPNSACPolicy",
    "MlpSACPolicy",
    "TeamReplayBuffer",
    "TeamSACPolicy",
]

"""Policies: the MAPPO actor-critic base and every method's policy (MLP, ESP, GCS, GNN, EGNN, HEPN)."""

from sb3_hepn.policies.base import MAPPOPolicy
from sb3_hepn.policies.esp import ESPActor, ESPCritic, ESPPolicy
from sb3_hepn.policies.gcs import GCSActor, GCSPolicy
from sb3_hepn.policies.graph import EGNNPolicy, GNNPolicy, GraphPolicy, HEPNPolicy
from sb3_hepn.policies.mlp import MAPPOMlpPolicy
from sb3_hepn.policies.team_critic import TeamCritic
from sb3_hepn.policies.value_norm import ValueNorm

__all__ = [
    "EGNNPolicy",
    "ESPActor",
    "ESPCritic",
    "ESPPolicy",
    "GCSActor",
    "GCSPolicy",
    "GNNPolicy",
    "GraphPolicy",
    "HEPNPolicy",
    "MAPPOMlpPolicy",
    "MAPPOPolicy",
    "TeamCritic",
    "ValueNorm",
]

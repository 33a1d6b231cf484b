"""Neural-network core of HEPN: EGN layers, the hierarchy (ECM, ERM, partition loss), HEPN."""

from sb3_hepn.nn.egn import EGN, EGNLayer
from sb3_hepn.nn.hepn import HEPN, ActionModule, HEPNOutput, QHead, equivariant_action
from sb3_hepn.nn.hierarchy import (
    ClusterOutput,
    EquivariantClusterModule,
    affinity,
    cluster_pool,
    coarsen_adjacency,
    partition_loss,
    partition_loss_terms,
    remap,
    soft_assignment,
)

__all__ = [
    "EGN",
    "EGNLayer",
    "HEPN",
    "ActionModule",
    "HEPNOutput",
    "QHead",
    "equivariant_action",
    "ClusterOutput",
    "EquivariantClusterModule",
    "affinity",
    "cluster_pool",
    "coarsen_adjacency",
    "partition_loss",
    "partition_loss_terms",
    "remap",
    "soft_assignment",
]

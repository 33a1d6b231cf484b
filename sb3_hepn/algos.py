"""The methods the harness can train, by the name used in ``make train ALGO=...``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from sb3_hepn.ppo import HEPNPPO


@dataclass(frozen=True)
class AlgoSpec:
    """An algorithm and its default policy, plus settings the method fixes.

    :param algorithm: the SB3 algorithm class (every method uses HEPN-PPO's trainer)
    :param policy: default policy alias of ``algorithm``
    :param fixed: constructor arguments that define the method (not overridable by a config)
    :param description: one line for ``--help``
    """

    algorithm: type
    policy: str
    fixed: dict[str, Any] = field(default_factory=dict)
    description: str = ""


ALGOS: dict[str, AlgoSpec] = {
    "hepn": AlgoSpec(HEPNPPO, "HEPNPolicy", description="HEPN actor and critic, partition loss"),
    "mlp": AlgoSpec(HEPNPPO, "MlpPolicy", description="MAPPO's MLP actor and critic (not equivariant)"),
    "egnn": AlgoSpec(HEPNPPO, "EGNNPolicy", description="flat EGN actor and critic: HEPN without the hierarchy"),
    "gnn": AlgoSpec(HEPNPPO, "GNNPolicy", description="message-passing GNN on raw coordinates (not equivariant)"),
    "esp": AlgoSpec(HEPNPPO, "ESPPolicy", description="MLP with O(2) augmentation and a consistency loss (ESP)"),
    "hepn-nopart": AlgoSpec(HEPNPPO, "HEPNPolicy", fixed={"partition_coef": 0.0},
                            description="HEPN without the partition loss"),
}

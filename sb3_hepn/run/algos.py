"""The methods the harness can train, by the name used in ``make train ALGO=...``: the one method registry."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from stable_baselines3 import PPO
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from sb3_hepn.policies.base import MAPPOPolicy
from sb3_hepn.policies.graph import GraphPolicy
from sb3_hepn.ppo import HEPNPPO
from sb3_hepn.run.schema import ALGO_FIELDS, POLICY_FIELDS, SAC_FIELDS, SAC_POLICY_FIELDS, Field
from sb3_hepn.sac import HEPNSAC
from sb3_hepn.sac.policies import HEPNSACPolicy, TeamSACPolicy

#: each trainer's declared config keys (sb3_hepn.run.schema): its constructor's and its policies'
TRAINER_FIELDS: dict[type, tuple[dict[str, Field], dict[str, Field]]] = {
    HEPNPPO: (ALGO_FIELDS, POLICY_FIELDS),
    PPO: (ALGO_FIELDS, POLICY_FIELDS),
    HEPNSAC: (SAC_FIELDS, SAC_POLICY_FIELDS),
}


@dataclass(frozen=True)
class AlgoSpec:
    """An algorithm and its default policy, plus settings the method fixes.

    :param algorithm: the SB3 algorithm class: ``HEPNPPO`` (on-policy), ``HEPNSAC`` (off-policy)
        or SB3's own ``PPO`` (a key of :data:`TRAINER_FIELDS`)
    :param policy: default policy alias of ``algorithm``
    :param fixed: constructor arguments that define the method (not overridable by a config)
    :param description: one line for ``--help`` and the benchmark reports
    :param policy_fixed: policy arguments that define the method (not overridable by a config)
    :param centralised_critic: the rows carry the global state for the critic; False: each row is
        the agent's local observation alone (SB3's own policies read the whole row)
    """

    algorithm: type
    policy: str
    fixed: dict[str, Any] = field(default_factory=dict)
    description: str = ""
    policy_fixed: dict[str, Any] = field(default_factory=dict)
    centralised_critic: bool = True

    @property
    def policy_class(self) -> type:
        """The policy class of :attr:`policy`."""
        return self.algorithm.policy_aliases[self.policy]

    @property
    def takes_layout(self) -> bool:
        """The policy reads the observation layout (this project's policies; not SB3's own)."""
        return issubclass(self.policy_class, (MAPPOPolicy, TeamSACPolicy))

    @property
    def is_graph(self) -> bool:
        """A graph policy: its weights do not depend on the team size (they transfer to other N);
        HEPNSAC's graph policies too (graph actor and graph Q critics)."""
        return issubclass(self.policy_class, (GraphPolicy, HEPNSACPolicy))

    @property
    def off_policy(self) -> bool:
        """An off-policy trainer (a replay buffer, no rollouts: HEPNSAC)."""
        return issubclass(self.algorithm, OffPolicyAlgorithm)

    @property
    def algo_fields(self) -> dict[str, Field]:
        """The declared fields of the trainer's constructor arguments."""
        return TRAINER_FIELDS[self.algorithm][0]

    @property
    def policy_fields(self) -> dict[str, Field]:
        """The declared fields of the policies' arguments."""
        return TRAINER_FIELDS[self.algorithm][1]


#: method name -> spec, baselines first
ALGOS: dict[str, AlgoSpec] = {
    "mlp": AlgoSpec(HEPNPPO, "MlpPolicy", description="MAPPO's MLP actor and critic (not equivariant)"),
    # the outside anchor: SB3's PPO("MlpPolicy") on each agent's own observation, parameter-shared
    # through SuperSuit, as PettingZoo's SB3 tutorial trains it (no centralised critic, SB3's defaults)
    "sb3-ppo": AlgoSpec(
        PPO,
        "MlpPolicy",
        description="SB3's own PPO('MlpPolicy') on each agent's local observation (PettingZoo's tutorial)",
        centralised_critic=False,
    ),
    "esp": AlgoSpec(HEPNPPO, "ESPPolicy", description="MLP with O(2) augmentation and a consistency loss (ESP)"),
    "gnn": AlgoSpec(HEPNPPO, "GNNPolicy", description="message-passing GNN on raw coordinates (not equivariant)"),
    "egnn": AlgoSpec(HEPNPPO, "EGNNPolicy", description="flat EGN actor and critic: HEPN without the hierarchy"),
    "gcs": AlgoSpec(
        HEPNPPO,
        "GCSPolicy",
        description="GCS: a DAG generator and an MLP actor that acts after its parents (not equivariant)",
    ),
    "hepn-nopart": AlgoSpec(
        HEPNPPO, "HEPNPolicy", fixed={"partition_coef": 0.0}, description="HEPN without the partition loss"
    ),
    "hepn-knn": AlgoSpec(
        HEPNPPO,
        "HEPNPolicy",
        policy_fixed={"partition": "knn_mincut"},
        description="HEPN with MinCutPool's normalised cut on the k-nearest-neighbour graph as its partition loss",
    ),
    "hepn-task": AlgoSpec(
        HEPNPPO,
        "HEPNPolicy",
        policy_fixed={"partition": "task"},
        description="HEPN with the normalised cut on the task's links (agent-pool, agent-prey) as its partition loss",
    ),
    "hepn-nbr": AlgoSpec(
        HEPNPPO,
        "HEPNPolicy",
        policy_fixed={"partition": "knn_mincut", "readout": "neighbours"},
        description="HEPN with the kNN normalised cut and the flat EGN's neighbour readout, the clusters added",
    ),
    "hepn-res": AlgoSpec(
        HEPNPPO,
        "HEPNPolicy",
        policy_fixed={"partition": "knn_mincut", "readout": "neighbours", "residual_hierarchy": True},
        description="hepn-nbr with the hierarchy as a residual from 0 (gated clusters, detached partition loss)",
    ),
    "hepn-res-vec": AlgoSpec(
        HEPNPPO,
        "HEPNPolicy",
        policy_fixed={
            "partition": "knn_mincut",
            "readout": "neighbours",
            "residual_hierarchy": True,
            "cluster_scalars": False,
        },
        description="hepn-res with the cluster vectors alone (no cluster scalars in the readout, one gate)",
    ),
    "hepn": AlgoSpec(HEPNPPO, "HEPNPolicy", description="HEPN actor and critic, partition loss"),
    # off-policy: HEPNSAC (whole-team replay, the radially squashed Gaussian, twin team Q critics)
    "mlp-sac": AlgoSpec(HEPNSAC, "MlpPolicy", description="SAC with an MLP actor and MLP Q critics (not equivariant)"),
    "egnn-sac": AlgoSpec(
        HEPNSAC,
        "EGNNPolicy",
        policy_fixed={"network": "egnn", "q_form": "graph"},
        description="SAC with a flat EGN actor and action-graph EGN Q critics: HEPN-SAC without the hierarchy",
    ),
    "hepn-sac-norm": AlgoSpec(
        HEPNSAC,
        "HEPNPolicy",
        policy_fixed={"network": "hepn", "q_form": "norm"},
        description="SAC with a HEPN actor and the supplement's Q critic phi_Q(H_out, ||a||) (blind to directions)",
    ),
    "hepn-sac": AlgoSpec(
        HEPNSAC,
        "HEPNPolicy",
        policy_fixed={"network": "hepn"},
        description="SAC with a HEPN actor and HEPN Q critics reading the actions as a vector channel",
    ),
}

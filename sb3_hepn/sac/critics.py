"""The Q networks of :class:`~sb3_hepn.sac.HEPNSAC`'s critics, and the twin critic that holds them.

Every Q network maps the critic parts of observation rows ``(B, part)`` and the agents' actions
``(B, n)`` (SB3's scaled units, ``[-1, 1]``) to each row's ``Q_i (B, 1)``, through
``forward_with_losses(part, actions) -> (q, {name: auxiliary loss})``:

- :class:`ActionGraphQ` (``q_form="graph"``, the default): the team graph of the global state
  (:func:`~sb3_hepn.nn.graph.team_graph`) with the agents' actions as one more vector channel at
  their nodes (a zero vector at the other nodes) and the norm of each node's action as one more
  invariant scalar, read out at every agent's node by a value head (HEPN or EGNN). One graph
  per team, so the rows must come in whole teams (checked). ``Q(g s, g a) = Q(s, a)`` for
  every orthogonal ``g`` acting on the state and all actions together, while turning one
  agent's action alone changes the invariants between the channels, and Q with them.
- :class:`NormQ` (``q_form="norm"``): the supplement's ``Q_i = phi_Q(H_out_i, ||a_i||_2)``
  (:class:`~sb3_hepn.nn.hepn.HEPN` with ``out="q"``): invariant, but it sees the norm of the
  agent's own action only, blind to its direction and to the other agents' actions. HEPN reads
  ``phi_Q`` at node 0 only, so it evaluates the team graph of each row (node 0 that row's agent):
  ``N`` graphs per team.
- :class:`MlpQ`: the MLP baseline's ``Q_i = MLP([critic part_i, a_i])`` (not invariant).

Why the norm scalar: EGN layers, the cluster pooling and the heads see a vector channel only
through differences between nodes (each channel is translation-invariant, as the velocities
are, whose norm the team graph's scalars carry for the same reason). Without it, a change of
every agent's action by the same vector would be invisible where every node is an agent
(Rendezvous).
"""

from __future__ import annotations

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.common.torch_layers import create_mlp
from torch import Tensor, nn

from envs.layout import GraphLayout
from sb3_hepn.nn.graph import Graph, node_feature_dim, node_type_indices, team_graph
from sb3_hepn.nn.heads import EGNNHead, GraphHead, HEPNHead
from sb3_hepn.nn.hepn import HEPN
from sb3_hepn.policies.base import AuxiliaryLosses, merge_losses, outputs_and_losses
from sb3_hepn.policies.team_critic import check_team_rows, team_size_of

__all__ = [
    "Q_FORMS",
    "ActionEGNNHead",
    "ActionGraphQ",
    "ActionHEPNHead",
    "MlpQ",
    "NormQ",
    "TwinQCritic",
    "action_graph",
]

#: the values of ``q_form``
Q_FORMS = ("graph", "norm")


class _ActionNormFeature(GraphHead):
    """A graph head whose node features ``H`` carry one more invariant scalar, last: the norm of
    the node's action (:func:`action_graph`). Placed before :class:`~sb3_hepn.nn.heads.GraphHead`
    in the method resolution order of a head, it widens the head's input before the head builds
    its networks."""

    def __init__(self, layout: GraphLayout, out: str, use_sin: bool = False, team: bool = False) -> None:
        super().__init__(layout, out, use_sin, team)
        self.in_dim += 1


class ActionHEPNHead(HEPNHead, _ActionNormFeature):
    """:class:`~sb3_hepn.nn.heads.HEPNHead` on :func:`action_graph` graphs (pass ``n_channels=3``)."""


class ActionEGNNHead(EGNNHead, _ActionNormFeature):
    """:class:`~sb3_hepn.nn.heads.EGNNHead` on :func:`action_graph` graphs (pass ``n_channels=3``)."""


def action_graph(graph: Graph, actions: Tensor) -> Graph:
    """``graph`` with the actions at its first ``N`` nodes as one more vector channel (last; zero
    at the other nodes) and each node's action norm as one more scalar (last).

    :param graph: team graphs ``X (T, M, C, n)``, ``H (T, M, F)``; nodes ``0..N-1`` the agents
    :param actions: ``(T, N, n)`` the actions of agents ``0..N-1`` of each team
    :return: ``X (T, M, C + 1, n)``, ``H (T, M, F + 1)``, the same ``A`` and ``mask``
    """
    X, H, A, mask = graph
    T, M = X.shape[:2]
    at_nodes = th.cat([actions.to(X.dtype), X.new_zeros(T, M - actions.shape[1], X.shape[-1])], 1)
    X = th.cat([X, at_nodes[:, :, None]], 2)
    H = th.cat([H, th.linalg.vector_norm(at_nodes, dim=-1, keepdim=True)], -1)
    return Graph(X, H, A, mask)


class ActionGraphQ(nn.Module):
    """``q_form="graph"``: a value head on the team graph with the actions as a vector channel
    (see the module docstring). Rows must come in whole teams, in agent order (row ``t * N + a``:
    agent ``a`` of team ``t``), which :func:`~sb3_hepn.policies.team_critic.check_team_rows` checks.

    :param head: a value head on team graphs with the action-norm feature and ``n_channels=3``
        (:class:`ActionHEPNHead`, :class:`ActionEGNNHead`)
    :param layout: the global layout the critic reads (other agents first)
    """

    def __init__(self, head: GraphHead, layout: GraphLayout) -> None:
        super().__init__()
        if head.out != "value" or head.in_dim != node_feature_dim(layout, team=True) + 1:
            raise ValueError(
                "ActionGraphQ needs a value head on team graphs with the action norm (ActionHEPNHead, ...)"
            )
        self.head, self.layout = head, layout
        self.team_size = team_size_of(layout)
        if set(layout.slot_types[: self.team_size - 1]) - {"agent"}:
            raise ValueError(f"the global layout must list the other agents first, got {layout.slot_types}")

    def graph(self, part: Tensor, actions: Tensor) -> Graph:
        """The action graph of each team: ``(B, layout.size)``, ``(B, n)`` rows of whole teams."""
        n = self.team_size
        check_team_rows(part, self.layout, n)
        return action_graph(team_graph(part[::n], self.layout), actions.reshape(-1, n, actions.shape[-1]))

    def forward_with_losses(self, part: Tensor, actions: Tensor) -> tuple[Tensor, AuxiliaryLosses]:
        """``(B, 1)`` Q of every row (agent ``a``'s at its node of its team's graph) and the head's losses."""
        q, losses = self.head.node_values_and_losses(self.graph(part, actions), self.team_size)
        return q.reshape(-1, 1), losses

    def forward(self, part: Tensor, actions: Tensor) -> Tensor:
        """:meth:`forward_with_losses` without the losses."""
        return self.forward_with_losses(part, actions)[0]


class NormQ(nn.Module):
    """``q_form="norm"``: ``Q_i = phi_Q(H_out_i, ||a_i||_2)`` of HEPN (``out="q"``; supplement Eq. 2,
    docs/method.md, "Action module") on the team graph of row ``i`` (node 0: row ``i``'s agent).
    Rows need not come in teams.

    :param layout: the global layout the critic reads
    :param hepn_kwargs: the arguments of :class:`~sb3_hepn.nn.hepn.HEPN` after ``node_in_dim``
        and ``out``
    """

    def __init__(self, layout: GraphLayout, **hepn_kwargs) -> None:
        super().__init__()
        self.layout = layout
        self.network = HEPN(node_feature_dim(layout, team=True), out="q", **hepn_kwargs)
        self.register_buffer("node_types", node_type_indices(layout), persistent=False)

    def forward_with_losses(self, part: Tensor, actions: Tensor) -> tuple[Tensor, AuxiliaryLosses]:
        """``(B, 1)`` Q of every row and HEPN's partition loss (while gradients are enabled)."""
        out = self.network(*team_graph(part, self.layout), action=actions, node_types=self.node_types)
        return out.value, ({} if out.partition_loss is None else {"partition_loss": out.partition_loss})

    def forward(self, part: Tensor, actions: Tensor) -> Tensor:
        """:meth:`forward_with_losses` without the losses."""
        return self.forward_with_losses(part, actions)[0]


class MlpQ(nn.Module):
    """``Q_i = MLP([part_i, a_i])``: ``LayerNorm`` on the inputs (``feature_norm``), then SB3's
    ``create_mlp`` to one output. Not invariant; the MLP baseline's critic.

    :param part_dim: size of the critic part of a row
    :param action_dim: size of an action
    :param net_arch: hidden sizes
    :param activation_fn: activation of the hidden layers
    :param feature_norm: LayerNorm on the inputs
    """

    def __init__(
        self,
        part_dim: int,
        action_dim: int,
        net_arch: list[int],
        activation_fn: type[nn.Module] = nn.ReLU,
        feature_norm: bool = True,
    ) -> None:
        super().__init__()
        in_dim = part_dim + action_dim
        layers: list[nn.Module] = [nn.LayerNorm(in_dim)] if feature_norm else []
        self.q_net = nn.Sequential(*layers, *create_mlp(in_dim, 1, net_arch, activation_fn))

    def forward(self, part: Tensor, actions: Tensor) -> Tensor:
        """``(B, part_dim), (B, action_dim) -> (B, 1)``."""
        return self.q_net(th.cat([part, actions.to(part.dtype)], -1))


class TwinQCritic(BaseModel):
    """SB3's ``ContinuousCritic`` for teams: ``n_critics`` independent Q networks on the critic
    parts of observation rows (``critic_slice``) and the rows' actions.

    Deviation from ``ContinuousCritic``: no features extractor (the rows are flat vectors, read by
    slice, in the dtype they come in), and each Q network may return auxiliary losses
    (:meth:`forward_with_losses`).

    :param observation_space: the observation space
    :param action_space: the action space
    :param q_networks: the Q networks (``forward_with_losses(part, actions)`` or ``forward(part, actions)``)
    :param critic_slice: where the critic part sits in a row
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        q_networks: list[nn.Module],
        critic_slice: slice,
    ) -> None:
        super().__init__(observation_space, action_space)
        self.q_networks = nn.ModuleList(q_networks)
        self.n_critics = len(q_networks)
        self.critic_slice = critic_slice

    def forward_with_losses(self, obs: Tensor, actions: Tensor) -> tuple[tuple[Tensor, ...], AuxiliaryLosses]:
        """Every Q network's ``(B, 1)`` values, and their auxiliary losses summed by name."""
        part = obs[:, self.critic_slice]
        outputs = [outputs_and_losses(q_net, part, actions) for q_net in self.q_networks]
        return tuple(q for q, _ in outputs), merge_losses(*(losses for _, losses in outputs))

    def forward(self, obs: Tensor, actions: Tensor) -> tuple[Tensor, ...]:
        """Every Q network's ``(B, 1)`` values (SB3's ``ContinuousCritic.forward``)."""
        return self.forward_with_losses(obs, actions)[0]

    def q1_forward(self, obs: Tensor, actions: Tensor) -> Tensor:
        """The first Q network's values only."""
        return outputs_and_losses(self.q_networks[0], obs[:, self.critic_slice], actions)[0]

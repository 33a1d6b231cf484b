"""A centralised graph critic that evaluates one graph per team state, not one per agent.

With a centralised critic, the ``N`` agents of one env copy observe the same global state,
each with itself first (:class:`~sb3_hepn.CentralisedCriticWrapper`). A graph critic that
reads that state through :func:`~sb3_hepn.nn.graph.team_graph` (centred on the centroid,
no ego-relative scalars) is a permutation-equivariant function of the team, so agent
``a``'s value is the network's output at agent ``a``'s node, *whichever* agent's row the
graph was built from. :class:`TeamCritic` uses that to evaluate the ``N`` rows of a team
with one graph (``N`` times fewer edges), when the caller says that the rows come in whole
teams (``team_size``); row by row otherwise, with the same values up to float rounding.

Rows in whole teams: row ``k * N + a`` is agent ``a`` of team state ``k``, the order of
:func:`~sb3_hepn.make_vec_env`'s rows and of the rollout buffer's ``(step, row)`` layout.
:func:`check_team_rows` verifies it on every call (cheaply), so a wrong order is an error,
never silently wrong values.
"""

from __future__ import annotations

from torch import Tensor, nn

from envs.layout import GraphLayout
from sb3_hepn.nn.graph import Graph, team_graph


def team_size_of(layout: GraphLayout) -> int:
    """Agents in a team state of the global ``layout``: the ego plus its agent slots."""
    return 1 + layout.slot_types.count("agent")


def check_team_rows(part: Tensor, layout: GraphLayout, team_size: int, atol: float = 1e-4) -> None:
    """Raise ``ValueError`` unless the rows of ``part`` come in whole teams of ``team_size``.

    Checks that agent ``a``'s row (its ego block: position and velocity) is what the first
    row of its team sees in slot ``a - 1`` (the global view lists the other agents in index
    order).

    :param part: (B, layout.size) critic parts of the rows
    :param layout: the global layout
    :param team_size: N
    :param atol: tolerance on positions, relative to ``1 + |x|``
    """
    if team_size != team_size_of(layout):
        raise ValueError(f"team_size={team_size}, but the global layout has {team_size_of(layout)} agents")
    if part.shape[0] % team_size:
        raise ValueError(f"{part.shape[0]} rows are not whole teams of {team_size} agents")
    ego, slots = layout.split(part.reshape(-1, team_size, layout.size))
    f = layout.offsets()
    seen = slots[:, 0, : team_size - 1]  # (T, N-1, slot) row 0's agent slots
    position = ego[:, :1, :2] + seen[..., f["rel_pos"]]
    ok = (ego[:, 1:, :2] - position).abs() <= atol * (1 + position.abs())
    ok &= (ego[:, 1:, 2:4] - seen[..., f["vel"]]).abs() <= atol * (1 + seen[..., f["vel"]].abs())
    if not bool(ok.all()):
        raise ValueError(
            "rows are not grouped by team: row k*N + a must be agent a of team state k "
            "(the VecEnv order of sb3_hepn.make_vec_env); pass team_size=None to evaluate row by row"
        )


class TeamCritic(nn.Module):
    """A graph value network evaluated once per team state (see the module docstring).

    :param network: a module with ``node_values(graph: Graph, n_readout: int) -> (B, R, 1)``,
        the values at the first ``n_readout`` nodes of each graph, permutation-equivariant
        in the nodes, and ``node_values_and_losses`` (the same with its auxiliary losses, means over graphs)
    :param layout: the global layout the critic reads
    """

    def __init__(self, network: nn.Module, layout: GraphLayout) -> None:
        super().__init__()
        self.network, self.layout = network, layout
        self.team_size = team_size_of(layout)
        if set(layout.slot_types[: self.team_size - 1]) - {"agent"}:
            raise ValueError(f"the global layout must list the other agents first, got {layout.slot_types}")

    def graph(self, part: Tensor) -> Graph:
        """The team graph of each row (node 0: the row's own agent)."""
        return team_graph(part, self.layout)

    def forward_with_losses(self, part: Tensor, team_size: int | None = None) -> tuple[Tensor, dict[str, Tensor]]:
        """``(B, layout.size) -> (B, 1)`` normalised values, and the network's auxiliary losses.

        :param part: critic parts of the rows
        :param team_size: ``None``: one graph per row; N: the rows come in whole teams
            (checked), one graph per team
        """
        if team_size is None:
            values, losses = self.network.node_values_and_losses(self.graph(part), 1)
            return values[:, 0], losses
        check_team_rows(part, self.layout, team_size)
        values, losses = self.network.node_values_and_losses(self.graph(part[::team_size]), team_size)
        return values.reshape(-1, 1), losses

    def forward(self, part: Tensor, team_size: int | None = None) -> Tensor:
        """:meth:`forward_with_losses` without the losses."""
        return self.forward_with_losses(part, team_size)[0]

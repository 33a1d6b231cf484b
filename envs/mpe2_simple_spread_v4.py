"""MPE2's ``simple_spread_v4`` (package ``mpe2``, an optional extra: ``pip install '.[mpe]'``) as a graph task.

N agents cover N landmarks: every step each agent gets ``(1 - local_ratio)`` times the team term
``-sum_l min_i ||x_i - x_l||`` plus ``local_ratio`` times ``-1`` per agent it collides with. Actions
are MPE's continuous ``[no-op, -x, +x, -y, +y]`` through :class:`~envs.declared.MPEAction`.

An agent's row is ``[self_vel, self_pos, landmark_rel_positions, other_agent_rel_positions,
communication]``; :func:`simple_spread_layout` declares it: the landmarks are ``pool`` nodes, the
others ``agent`` nodes, without velocities (MPE does not show them), and the communication columns
(silent agents: always 0) are not read. MPE's absolute ``self_pos`` goes into the ego block only,
which no graph policy reads, so the graph policies are translation-invariant here too, as MPE's
dynamics are (no walls). With ``visual_range``, MPE hides the bodies farther away (its ``radius``
with ``knn_mode="masked"``: stable slots, zeros when hidden), and the layout reads an all-zero
slot as empty.

Metrics (:meth:`SimpleSpread.step_metrics`): ``covered``, the landmarks with an agent within 0.1,
and ``collisions``, the colliding pairs. The reference (:class:`~envs.scripted.AssignLandmarks`)
assigns agents to landmarks one to one (Hungarian) at reset and steers each to its landmark.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from envs.declared import DeclaredEnv, MPEAction
from envs.layout import DeclaredLayout, Slot

#: an agent occupies a landmark within this distance (MPE's ``CAPTURE_RADIUS``)
COVER_RADIUS = 0.1


def simple_spread_layout(n_agents: int, partial: bool = False) -> DeclaredLayout:
    """The :class:`~envs.layout.DeclaredLayout` of ``simple_spread_v4``'s rows for ``n_agents`` agents.

    :param n_agents: N (agents and landmarks)
    :param partial: MPE hides far bodies (zeros): an all-zero slot is empty
    """
    landmarks = tuple(Slot("pool", (4 + 2 * k, 5 + 2 * k)) for k in range(n_agents))
    first_agent = 4 + 2 * n_agents
    agents = tuple(Slot("agent", (first_agent + 2 * k, first_agent + 2 * k + 1)) for k in range(n_agents - 1))
    return DeclaredLayout(
        obs_dim=4 + 2 * n_agents + 4 * (n_agents - 1),
        slots=agents + landmarks,  # the other agents first, as in this project's tasks
        position=(2, 3),
        velocity=(0, 1),
        absent_when="zero" if partial else "never",
    )


class SimpleSpread(DeclaredEnv):
    """``simple_spread_v4`` through its declared layout, with its metrics and the state the
    scripted reference reads (``agent_positions``, ``landmark_positions``, ``v_max``)."""

    entity_types: tuple[str, ...]
    #: the policy's command box (MPE's net force per axis, before its sensitivity)
    v_max = np.ones(2)
    #: episode metric -> the name of its mean in an evaluation summary (default ``<metric>_mean``)
    metric_summaries: dict[str, str] = {}

    def __init__(self, env, n_agents: int, partial: bool, max_cycles: int) -> None:
        super().__init__(env, simple_spread_layout(n_agents, partial), MPEAction())
        self.entity_types = ("pool",) * n_agents
        self.max_cycles = max_cycles

    @property
    def world(self) -> Any:
        return self.env.unwrapped.world

    @property
    def agent_positions(self) -> np.ndarray:
        return np.array([a.state.p_pos for a in self.world.agents])

    @property
    def agent_velocities(self) -> np.ndarray:
        return np.array([a.state.p_vel for a in self.world.agents])

    @property
    def landmark_positions(self) -> np.ndarray:
        return np.array([lm.state.p_pos for lm in self.world.landmarks])

    def step_metrics(self) -> dict[str, float]:
        """``covered`` (landmarks with an agent within :data:`COVER_RADIUS`), ``collisions``
        (pairs of agents closer than the sum of their sizes) and ``distance`` (``sum_l min_i d_il``)."""
        agents = self.agent_positions
        d = np.linalg.norm(self.landmark_positions[:, None] - agents[None], axis=-1)  # (L, N)
        gaps = np.linalg.norm(agents[:, None] - agents[None], axis=-1)
        sizes = np.array([a.size for a in self.world.agents])
        touching = np.triu(gaps < sizes[:, None] + sizes[None], k=1)
        return {
            "covered": float((d.min(1) < COVER_RADIUS).sum()),
            "collisions": float(touching.sum()),
            "distance": float(d.min(1).sum()),
        }

    def episode_metrics(self, trace: dict[str, np.ndarray]) -> dict[str, float]:
        """``final_covered``, ``collisions`` summed over the steps and ``final_distance``."""
        return {
            "final_covered": float(trace["covered"][-1]),
            "collisions": float(trace["collisions"].sum()),
            "final_distance": float(trace["distance"][-1]),
        }


def parallel_env(
    n_agents: int = 3,
    local_ratio: float = 0.5,
    max_cycles: int = 25,
    visual_range: float | None = None,
    render_mode: str | None = None,
) -> SimpleSpread:
    """``simple_spread_v4`` with continuous actions, read through its declared layout.

    :param n_agents: N, agents and landmarks (MPE's ``N``)
    :param local_ratio: the weight of the collision term (MPE's)
    :param max_cycles: steps per episode
    :param visual_range: hide bodies farther than this (MPE's ``radius``); ``None``: see everything
    :param render_mode: MPE's (``"rgb_array"``)
    """
    try:
        from mpe2 import simple_spread_v4
    except ImportError as error:
        raise ImportError("the task mpe2_simple_spread needs mpe2: pip install '.[mpe]'") from error
    if isinstance(n_agents, bool) or not isinstance(n_agents, int) or n_agents < 2:
        raise ValueError(f"n_agents: expected an integer >= 2, got {n_agents!r}")
    if isinstance(max_cycles, bool) or not isinstance(max_cycles, int) or max_cycles < 1:
        raise ValueError(f"max_cycles: expected an integer >= 1, got {max_cycles!r}")
    if isinstance(local_ratio, bool) or not isinstance(local_ratio, (int, float)) or not 0 <= local_ratio <= 1:
        raise ValueError(f"local_ratio: expected a number in [0, 1], got {local_ratio!r}")
    if visual_range is not None and not (
        isinstance(visual_range, (int, float)) and not isinstance(visual_range, bool) and 0 < visual_range < np.inf
    ):
        raise ValueError(f"visual_range: expected None or a positive number, got {visual_range!r}")
    partial = visual_range is not None
    extra = dict(radius=float(visual_range), knn_mode="masked") if partial else {}
    env = simple_spread_v4.parallel_env(
        N=n_agents,
        local_ratio=local_ratio,
        max_cycles=max_cycles,
        continuous_actions=True,
        render_mode=render_mode,
        **extra,
    )
    return SimpleSpread(env, n_agents, partial, max_cycles)

"""The declared spaces of a swarm env: finite bounds that follow from its constructor arguments.

With ``T = max_cycles``:

- the *start bound* ``R = spawn_radius + T dt |v_max|`` (the farthest a spawned agent can get)
  bounds every start position, spawned or given in the reset options (agents, prey, pools,
  obstacles), so that real states (a Controller's robots) are legal well outside the spawn disc;
- a node type moving at most at speed ``s`` stays within ``R + T dt s`` of the origin: agents
  within ``spawn_radius + 2 T dt |v_max|``, the prey within ``R + T dt prey_speed``, static
  pools and obstacles within ``R``. These must stay below
  :data:`envs.validation.MAGNITUDE_LIMIT` (1e6), and each task's reward bound below
  :data:`envs.validation.REWARD_LIMIT`;
- observation fields: position ``x, y`` and velocity ``vx, vy`` of the ego within those bounds;
  per slot ``present``, ``type`` and the extras in ``[0, 1]``, ``cos`` and ``sin`` in
  ``[-1, 1]``, ``vel`` within the node's speed bound per axis (``v_max`` for agents; a node that
  never moves gets ``[-1, 1]``, as a zero-width interval cannot be normalised), and ``rel_pos``
  and ``dist`` within the slot's visual range if it is finite, else within the sum of both
  ends' position bounds. The bounds are float32, rounded outwards.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from envs.validation import MAGNITUDE_LIMIT, check_limit


def float32_box(low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``[low, high]`` as float32, rounded outwards, so that it contains every float64 value inside.

    :return: float32 ``(low, high)``
    """
    lo, hi = low.astype(np.float32), high.astype(np.float32)
    lo = np.where(lo > low, np.nextafter(lo, np.float32(-np.inf)), lo)
    hi = np.where(hi < high, np.nextafter(hi, np.float32(np.inf)), hi)
    return lo, hi


def _widen(half_width: np.ndarray) -> np.ndarray:
    """Zero half-widths (nodes that never move) become 1: a zero-width interval cannot be normalised."""
    return np.where(half_width > 0, half_width, 1.0)


class BoundedSpaces:
    """The bounds and spaces of :class:`envs.engine.SwarmEnv` (a mixin: it reads the env's
    arguments, ``v_max``, ``dt``, ``max_cycles``, ``spawn_radius``, the slot tables and ranges)."""

    def _resolve_task_defaults(self) -> None:
        """Set task parameters whose defaults depend on the engine's (checked) arguments."""

    def _check_limits(self) -> None:
        """Check the bounds derived from several arguments (tasks add theirs, e.g. the reward's)."""
        check_limit(
            "spawn_radius, max_cycles, dt, v_max",
            "the agents' position bound spawn_radius + 2 * max_cycles * dt * |v_max|",
            self.position_bound("agent"),
            MAGNITUDE_LIMIT,
        )

    def _velocity_bound(self, node_type: str) -> tuple[np.ndarray, float]:
        """Bounds on a node type's velocity: ``((2,) per axis, speed)``; agents ``v_max``, entities static."""
        if node_type == "agent":
            return self.v_max, float(np.linalg.norm(self.v_max))
        return np.zeros(2), 0.0

    @property
    def start_bound(self) -> float:
        """``R = spawn_radius + max_cycles * dt * |v_max|``: the largest norm of a start position.

        Spawned nodes start within ``spawn_radius``; positions given in the reset options
        (agents, prey, pools, obstacles) may lie anywhere within ``R``.
        """
        return self.spawn_radius + self.max_cycles * self.dt * self._velocity_bound("agent")[1]

    def position_bound(self, node_type: str) -> float:
        """The largest norm of a node type's position in an episode: ``R + max_cycles * dt * speed``.

        :param node_type: one of :data:`envs.layout.NODE_TYPES` that this task has
        :return: the bound
        """
        return self.start_bound + self.max_cycles * self.dt * self._velocity_bound(node_type)[1]

    def observation_bounds(self, global_view: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """float32 ``(low, high)`` of an observation row (see the module docstring).

        :param global_view: the bounds of :meth:`global_observations` (every slot present, no
            visual range) instead of the local observation's
        :return: two ``(layout.size,)`` arrays (shared: don't modify them)
        """
        return self._bounds[bool(global_view)]

    def _row_bounds(self, global_view: bool) -> tuple[np.ndarray, np.ndarray]:
        view, f = self._views[bool(global_view)], self._fields
        types = view.layout.slot_types
        kinds = set(types) | {"agent"}
        position = {t: self.position_bound(t) for t in kinds}
        velocity = {t: self._velocity_bound(t)[0] for t in kinds}
        reach = np.array([position["agent"] + position[t] for t in types]).reshape(-1)  # (S,)
        if not global_view:
            reach = np.minimum(reach, view.ranges)
        high = np.ones((len(types), view.layout.slot_dim))  # present, type, cos, sin, extras
        low = np.zeros_like(high)
        low[:, f["rel_pos"]], high[:, f["rel_pos"]] = -reach[:, None], reach[:, None]
        vel = _widen(np.array([velocity[t] for t in types]).reshape(-1, 2))
        low[:, f["vel"]], high[:, f["vel"]] = -vel, vel
        high[:, f["dist"]] = reach[:, None]
        low[:, f["cos"]] = low[:, f["sin"]] = -1.0
        ego = np.r_[position["agent"], position["agent"], self.v_max]
        return float32_box(np.r_[-ego, low.ravel()], np.r_[ego, high.ravel()])

    def _state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        nodes = ("agent",) * self.n_agents + tuple(self.entity_types)
        kinds = set(nodes)
        position = {t: self.position_bound(t) for t in kinds}
        velocity = {t: _widen(self._velocity_bound(t)[0]) for t in kinds}
        positions = np.repeat([position[t] for t in nodes], 2)  # x, y per node, as in state()
        high = np.concatenate([positions, np.concatenate([velocity[t] for t in nodes])])
        return float32_box(-high, high)

    def _build_spaces(self) -> None:
        """Observation and state spaces from the current bounds (again when ``max_cycles`` changes)."""
        self._bounds = {view: self._row_bounds(view) for view in (False, True)}
        obs_space = spaces.Box(*self._bounds[False], dtype=np.float32)
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        self.state_space = spaces.Box(*self._state_bounds(), dtype=np.float32)

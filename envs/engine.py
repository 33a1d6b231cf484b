"""The shared kinematic engine of the swarm tasks (supplement, section 4).

Point agents under velocity control, ``x(t + dt) = x(t) + v(t) dt``, with Box actions
``|vx| <= v_max_x``, ``|vy| <= v_max_y``. Every task is a :class:`SwarmEnv` subclass that
adds its entities (prey, pools, obstacles), its reward and its termination.

Everything here is batched numpy over agents and nodes. The world has no walls, so each
task keeps its exact O(2) symmetry (apart from the box-shaped action limits, which are
symmetric only when the action stays inside the disc of radius ``min(v_max)``).

**Bounds.** Every argument is checked (:mod:`envs.validation`), and the observation and state
spaces are finite boxes that follow from the arguments (:mod:`envs.bounds`).
"""

from __future__ import annotations

import warnings
from typing import Any, NamedTuple

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from envs import kernels
from envs.bounds import BoundedSpaces
from envs.layout import EGO_DIM, NODE_TYPES, GraphLayout
from envs.validation import (
    MAX_AGENTS,
    MAX_CYCLES,
    SIGNED,
    check_choice,
    check_int,
    check_norms,
    check_real,
    check_speed_box,
    describe,
    real_array,
)

SPAWNS = ("disc", "half_plane")


class SlotView(NamedTuple):
    """The slot tables of one view (the local observation or the global state's rows)."""

    layout: GraphLayout
    nodes: np.ndarray  #: (N, S) node of each slot; with ``nearest``, the entity slots only
    nearest: int | None  #: the agent slots hold the nearest this many agents, chosen each step
    template: np.ndarray  #: (N, S, 1 + T) the constant leading fields: present = 1, type one-hot
    ranges: np.ndarray  #: (S,) the observation range of each slot


def sample_spawn(rng: np.random.Generator, n: int, radius: float, spawn: str, spawn_angle: float) -> np.ndarray:
    """``n`` points uniform in the disc of ``radius``, or in its half ``<x, u(angle)> >= 0``."""
    r = radius * np.sqrt(rng.random(n))
    if spawn == "disc":
        phi = rng.uniform(-np.pi, np.pi, n)
    else:
        phi = spawn_angle + rng.uniform(-np.pi / 2, np.pi / 2, n)
    return np.stack([r * np.cos(phi), r * np.sin(phi)], axis=-1)


class SwarmEnv(BoundedSpaces, ParallelEnv):
    """Base class of the swarm tasks: agents, entities, observations, spaces and rendering.

    A subclass sets :attr:`entity_types` (one entry per entity node) and implements
    :meth:`_spawn_entities`, :meth:`_reward` and, if it needs them, :meth:`_move_entities`,
    :meth:`_terminated`, :meth:`_slot_extras` and :attr:`extra_names`. It reports its own
    success metrics through :meth:`step_metrics`, :meth:`episode_metrics` and
    :attr:`metric_summaries`, and names its reset options in :attr:`option_keys` and
    :attr:`required_state`. A task with moving entities bounds their velocity in
    :meth:`_velocity_bound`; a task adds its own derived limits (its :meth:`reward_bound`) in
    :meth:`_check_limits`.

    Every argument is checked (a ``ValueError`` that starts with its name); real numbers are
    ``int``/``float`` (numpy scalars allowed), never ``bool``, ``str`` or ``complex``. "Positive"
    means in ``[1e-6, 1e6]`` (:data:`envs.validation.POSITIVE`); derived bounds must stay below
    the limits of :mod:`envs.validation` (see the module docstring).

    :param n_agents: number of agents, an integer in ``[1, 1024]``
    :param max_cycles: episode length (truncation after this many steps), an integer in
        ``[1, 1e6]``; may be set after construction (the spaces follow)
    :param dt: integration time step, positive
    :param v_max: speed limit per axis, a positive number or a pair ``(v_max_x, v_max_y)``;
        ``spawn_radius + 2 * max_cycles * dt * |v_max|`` (the agents' position bound) must
        not exceed 1e6
    :param visual_range: agents (and obstacles) farther than this are not observed; positive
        or ``inf``
    :param max_neighbours: ``None`` (default): an agent's observation has one slot per other
        agent, in index order. An integer ``k`` in ``[1, 1024]``: only ``min(k, N - 1)`` agent
        slots, holding its ``k`` nearest agents within ``visual_range``, nearest first (empty
        slots last); the entity slots and the global state are unchanged. Observations then
        have a size independent of ``N`` and a graph policy's cost per agent is O(k^2), not
        O(N^2). Exact ties in distance (probability zero for continuous positions) are broken
        by agent index
    :param spawn: ``"disc"`` (uniform in the disc of ``spawn_radius``) or ``"half_plane"``
        (the half of that disc in direction ``spawn_angle``, for generalisation tests)
    :param spawn_radius: radius of the start disc, positive
    :param spawn_angle: direction (radians) of the half-plane start, a real in ``[-1e6, 1e6]``
    :param render_mode: ``None``, ``"rgb_array"`` or ``"human"``
    """

    metadata = {"render_modes": ["human", "rgb_array"], "name": "swarm_v0", "render_fps": 20}
    #: node type of each entity node (set by subclasses)
    entity_types: tuple[str, ...] = ()
    #: names of the task's extra invariant scalars per slot
    extra_names: tuple[str, ...] = ()
    #: reset option keys accepted by every task (subclasses add theirs)
    base_option_keys: tuple[str, ...] = ("agent_positions", "agent_velocities", "agent_headings")
    #: the task's own reset option keys (its entities' positions and velocities)
    option_keys: tuple[str, ...] = ()
    #: name under which an evaluation reports the mean over episodes of an episode metric,
    #: for the metrics not reported as ``<key>_mean``
    metric_summaries: dict[str, str] = {}

    def __init__(
        self,
        n_agents: int = 4,
        max_cycles: int = 200,
        dt: float = 0.1,
        v_max: float | tuple[float, float] = 1.0,
        visual_range: float = 1.0,
        max_neighbours: int | None = None,
        spawn: str = "disc",
        spawn_radius: float = 1.0,
        spawn_angle: float = 0.0,
        render_mode: str | None = None,
    ) -> None:
        self.n_agents = check_int("n_agents", n_agents, 1, MAX_AGENTS)
        self._max_cycles = check_int("max_cycles", max_cycles, 1, MAX_CYCLES)
        self.dt = check_real("dt", dt)
        self.v_max = check_speed_box("v_max", v_max)
        self.visual_range = check_real("visual_range", visual_range, allow_inf=True)
        self.max_neighbours = (
            None if max_neighbours is None else check_int("max_neighbours", max_neighbours, 1, MAX_AGENTS)
        )
        self.spawn = check_choice("spawn", spawn, SPAWNS)
        self.spawn_radius = check_real("spawn_radius", spawn_radius)
        self.spawn_angle = check_real("spawn_angle", spawn_angle, SIGNED)
        self.render_mode = check_choice(
            "render_mode", render_mode, tuple(self.metadata["render_modes"]), allow_none=True
        )
        self._resolve_task_defaults()
        self._check_limits()

        self.possible_agents = [f"agent_{i}" for i in range(self.n_agents)]
        self.agents: list[str] = []
        self._fields = GraphLayout((), self.extra_names).offsets()
        self._views = {False: self._slot_view(global_view=False), True: self._slot_view(global_view=True)}
        self.observation_layout = self._views[False].layout
        self.global_layout = self._views[True].layout
        act_space = spaces.Box(-self.v_max.astype(np.float32), self.v_max.astype(np.float32), dtype=np.float32)
        self.action_spaces = {a: act_space for a in self.possible_agents}
        self._build_spaces()
        self._rng = np.random.default_rng()
        self._renderer = None
        #: (N, 3) RGB colours of the agents in rendered frames (``None``: the agent colour), e.g. by cluster
        self.agent_colours: np.ndarray | None = None
        self._warned_options = False
        # true state, filled by reset()
        self.agent_positions = np.zeros((self.n_agents, 2))
        self.agent_velocities = np.zeros((self.n_agents, 2))
        self.agent_headings = np.tile([1.0, 0.0], (self.n_agents, 1))
        self.entity_positions = np.zeros((len(self.entity_types), 2))
        self.entity_velocities = np.zeros((len(self.entity_types), 2))
        self.timestep = 0
        #: the latest observations as one ``(N, layout.size)`` array, row ``i`` for agent ``i``
        self.observation_rows = np.zeros((self.n_agents, self.observation_layout.size), np.float32)

    @property
    def max_cycles(self) -> int:
        """Episode length; setting it re-checks the limits and rebuilds the observation and state spaces."""
        return self._max_cycles

    @max_cycles.setter
    def max_cycles(self, value: int) -> None:
        previous, self._max_cycles = self._max_cycles, check_int("max_cycles", value, 1, MAX_CYCLES)
        try:
            self._check_limits()
        except ValueError:
            self._max_cycles = previous
            raise
        self._build_spaces()

    # ------------------------------------------------------------------ tables
    def _slot_view(self, global_view: bool) -> SlotView:
        """The slot tables of the local observation (``global_view=False``) or of the global view."""
        n, e = self.n_agents, len(self.entity_types)
        nearest = None if global_view or self.max_neighbours is None else min(self.max_neighbours, n - 1)
        n_agent_slots = n - 1 if nearest is None else nearest
        k = np.arange(n - 1)
        others = k[None, :] + (k[None, :] >= np.arange(n)[:, None])  # (N, N-1): every j != i, in order
        entities = np.broadcast_to(np.arange(n, n + e), (n, e))
        types = ("agent",) * n_agent_slots + tuple(self.entity_types)
        onehot = np.zeros((len(types), len(NODE_TYPES)))
        onehot[np.arange(len(types)), [NODE_TYPES.index(t) for t in types]] = 1.0
        return SlotView(
            layout=GraphLayout(types, self.extra_names),
            nodes=np.ascontiguousarray(np.concatenate([others, entities], axis=1) if nearest is None else entities),
            nearest=nearest,
            # the constant leading fields of every slot: present = 1 and the type one-hot
            template=np.ascontiguousarray(
                np.broadcast_to(np.c_[np.ones(len(types)), onehot], (n, len(types), 1 + len(NODE_TYPES)))
            ),
            ranges=np.array([self._range_of(t) for t in types]),
        )

    def _range_of(self, node_type: str) -> float:
        """Observation range of a node type; agents and obstacles use ``visual_range``."""
        return self.visual_range

    # ------------------------------------------------------------------ reset options
    @property
    def accepted_options(self) -> tuple[str, ...]:
        """Every key :meth:`reset` accepts in ``options``.

        :return: the engine's :attr:`base_option_keys` followed by the task's :attr:`option_keys`
        """
        return self.base_option_keys + self.option_keys

    @property
    def required_state(self) -> tuple[str, ...]:
        """The entity option keys without which a given state's observations are undefined.

        A state that sets the agents but not these entities would get randomly spawned ones.
        Velocities are never required: they default to zero.

        :return: a subset of :attr:`option_keys` (empty for a task without entities)
        """
        return ()

    # ------------------------------------------------------------------ PettingZoo API
    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        """Start an episode.

        :param seed: seeds the spawn (and the action spaces' sampling)
        :param options: a start state, any of :attr:`accepted_options`: ``(N, 2)``
            ``agent_positions`` (each of norm at most :attr:`start_bound`), ``agent_velocities``
            (clipped to the action box, as commands are; a moving agent heads along its clipped
            velocity) and ``agent_headings`` (non-zero; used for agents at rest), and the task's
            entities (positions within :attr:`start_bound`, velocities clipped to the entity's
            bound). Every value is a finite real array of the right shape. Unknown keys are
            ignored, with one ``UserWarning`` per env instance.
        :raises ValueError: a bad value of a known key (the message names the key)
        """
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            for i, agent in enumerate(self.possible_agents):
                self.action_spaces[agent].seed(seed + i)
        options = self._known_options(options)
        n = self.n_agents
        # check every option before changing the state: a bad one leaves the env as it was
        positions = self._option_positions(options, "agent_positions", (n, 2))
        if positions is None:
            positions = sample_spawn(self._rng, n, self.spawn_radius, self.spawn, self.spawn_angle)
        velocities = self._option_velocities(options, "agent_velocities", (n, 2), "agent")
        phi = self._rng.uniform(-np.pi, np.pi, n)
        headings = np.stack([np.cos(phi), np.sin(phi)], axis=-1)
        if "agent_headings" in options:
            h = self._option_array(options, "agent_headings", (n, 2))
            scale = np.abs(h).max(axis=-1, keepdims=True)  # normalise in two steps: no overflow or underflow
            if np.any(scale == 0):
                raise ValueError("options['agent_headings']: headings must be non-zero vectors")
            h = h / scale
            headings = h / np.linalg.norm(h, axis=-1, keepdims=True)
        entity_positions, entity_velocities = self._spawn_entities(options)
        speed = np.linalg.norm(velocities, axis=-1, keepdims=True)
        self.agent_headings = np.where(speed > 1e-9, velocities / np.maximum(speed, 1e-12), headings)
        self.agent_positions, self.agent_velocities = positions, velocities
        self.entity_positions, self.entity_velocities = entity_positions, entity_velocities
        self.timestep = 0
        self.agents = list(self.possible_agents)
        self.observation_rows = obs = self._observations()
        return dict(zip(self.agents, obs)), {a: {} for a in self.agents}

    def _known_options(self, options: dict[str, Any] | None) -> dict[str, Any]:
        """``options`` without the keys this env does not know (warned about once per instance)."""
        if options is None:
            return {}
        if not isinstance(options, dict):
            raise ValueError(f"options must be a dict or None, got {describe(options)}")
        accepted = self.accepted_options
        unknown = [key for key in options if key not in accepted]
        if unknown and not self._warned_options:
            self._warned_options = True
            warnings.warn(
                f"options: ignoring unknown keys {unknown}; accepted: {list(accepted)} (warned once per env)",
                UserWarning,
                stacklevel=3,
            )
        return {key: value for key, value in options.items() if key in accepted}

    def step(self, actions: dict[str, np.ndarray]):
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        self.agent_positions, self.agent_velocities, self.agent_headings = kernels.integrate(
            self.agent_positions, self.agent_headings, self._action_array(actions), self.v_max, self.dt
        )
        action = self.agent_velocities
        self._move_entities()
        self.timestep += 1
        reward = float(self._reward(action))
        terminated = bool(self._terminated())
        truncated = self.timestep >= self.max_cycles and not terminated
        self.observation_rows = obs = self._observations()
        agents = self.agents
        observations = dict(zip(agents, obs))
        rewards = dict.fromkeys(agents, reward)
        terminations = dict.fromkeys(agents, terminated)
        truncations = dict.fromkeys(agents, truncated)
        infos = {a: {} for a in agents}
        if terminated or truncated:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """Global state: all positions then all velocities, agents first then entities."""
        pos = np.concatenate([self.agent_positions, self.entity_positions])
        vel = np.concatenate([self.agent_velocities, self.entity_velocities])
        return np.concatenate([pos.ravel(), vel.ravel()]).astype(np.float32)

    def render(self):
        if self.render_mode is None:
            return None
        from envs.render import Renderer

        if self._renderer is None:
            self._renderer = Renderer()
        frame = self._renderer.frame(self)
        if self.render_mode == "human":
            self._renderer.show(frame)
            return None
        return frame

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ------------------------------------------------------------------ observations
    def _observations(self, global_view: bool = False) -> np.ndarray:
        """``(N, layout.size)`` float32 rows for all agents (see :func:`envs.kernels.observe`)."""
        n, f, view = self.n_agents, self._fields, self._views[bool(global_view)]
        nodes = view.nodes
        if view.nearest is not None:  # this step's nearest agents, then the entities
            near = kernels.nearest_agents(self.agent_positions, view.nearest, self.visual_range)
            nodes = np.ascontiguousarray(np.concatenate([near, view.nodes], axis=1))
        out = np.empty((n, view.layout.size), dtype=np.float32)
        dist = kernels.observe(
            self.agent_positions,
            self.agent_velocities,
            self.entity_positions,
            self.entity_velocities,
            self.agent_headings,
            nodes,
            view.template,
            view.ranges,
            global_view,
            out,
        )
        if self.extra_names:
            slots = out[:, EGO_DIM:].reshape(n, view.layout.n_slots, -1)
            visible = np.ones_like(dist) if global_view else (dist <= view.ranges)
            slots[..., f["extra"]] = self._slot_extras(dist) * visible[..., None]
        return out

    def global_observations(self) -> np.ndarray:
        """``(N, global_layout.size)``: each agent's view of the whole state, ego first, all present."""
        return self._observations(global_view=True)

    # ------------------------------------------------------------------ helpers
    def _action_array(self, actions: dict[str, np.ndarray]) -> np.ndarray:
        """Stack and validate the actions (clipping to the box happens in :func:`kernels.integrate`)."""
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict from agent name to action, got {describe(actions)}")
        if actions.keys() != set(self.agents):
            missing = [a for a in self.agents if a not in actions]
            if missing:
                raise ValueError(f"actions: missing an action for {missing}")
            raise ValueError(f"actions: {[a for a in actions if a not in self.agents]} not in env.agents")
        try:
            rows = [np.asarray(actions[a]) for a in self.agents]
        except (ValueError, TypeError):  # ragged: diagnosed below
            rows = None
        if rows is None or any(row.dtype.kind not in "iuf" or row.shape != (2,) for row in rows):
            for agent in self.agents:  # the first bad one raises, naming the agent
                real_array(f"actions[{agent!r}]", actions[agent], (2,))
        action = np.array(rows, dtype=np.float64)
        finite = np.isfinite(action).all(axis=1)  # not the sum: huge finite actions may overflow it
        if not finite.all():
            bad = [a for a, ok in zip(self.agents, finite) if not ok]
            raise ValueError(f"actions: NaN or inf in the action of {bad}")
        return action

    @staticmethod
    def _option_array(
        options: dict, key: str, shape: tuple[int, ...], default: np.ndarray | None = None
    ) -> np.ndarray | None:
        """A reset option as a finite real float64 array of ``shape`` (``default`` if absent)."""
        return real_array(f"options[{key!r}]", options[key], shape) if key in options else default

    def _option_positions(
        self, options: dict, key: str, shape: tuple[int, ...], default: np.ndarray | None = None
    ) -> np.ndarray | None:
        """Start positions from the reset options, each of norm at most :attr:`start_bound`."""
        value = self._option_array(options, key, shape)
        if value is None:
            return default
        return check_norms(
            f"options[{key!r}]",
            value,
            self.start_bound,
            "the start bound R = spawn_radius + max_cycles * dt * |v_max|",
            "a larger spawn_radius or max_cycles widens it",
        )

    def _option_velocities(self, options: dict, key: str, shape: tuple[int, ...], node_type: str) -> np.ndarray:
        """Start velocities from the reset options (zero if absent), clipped per axis to the node
        type's :meth:`_velocity_bound`, as every command is clipped to the action box: measured
        velocities of real robots may exceed ``v_max`` a little."""
        value = self._option_array(options, key, shape, np.zeros(shape))
        per_axis = self._velocity_bound(node_type)[0]
        return np.clip(value, -per_axis, per_axis)

    # ------------------------------------------------------------------ task hooks
    def _spawn_entities(self, options: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """The task's entities' start positions and velocities, each ``(E, 2)`` (from ``options`` where
        given, checked with :meth:`_option_positions` and :meth:`_option_velocities`)."""
        return np.zeros((0, 2)), np.zeros((0, 2))

    def _move_entities(self) -> None:
        """Advance entities one step (after the agents moved)."""

    def _reward(self, action: np.ndarray) -> float:
        raise NotImplementedError

    def reward_bound(self) -> float:
        """The largest ``|reward|`` one step can give, from the position bounds (at most
        :data:`envs.validation.REWARD_LIMIT`)."""
        raise NotImplementedError

    def _terminated(self) -> bool:
        return False

    def _slot_extras(self, dist: np.ndarray) -> np.ndarray:
        """``(N, S, len(extra_names))`` task scalars per slot, from the ego-slot distances (the
        entity slots are always the last ``len(entity_types)``; empty slots have distance ``inf``)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ metric hooks
    def step_metrics(self) -> dict[str, float]:
        """Per-step quantities an evaluation records after every :meth:`step`.

        :return: metric name to value at the current state (none by default)
        """
        return {}

    def episode_metrics(self, trace: dict[str, np.ndarray]) -> dict[str, float]:
        """One episode's success metrics, read once the episode has ended.

        :param trace: for each key of :meth:`step_metrics`, its values over the episode's steps
            (array of shape ``(steps,)``)
        :return: metric name to value, from ``trace`` and the final state (none by default)
        """
        return {}


__all__ = ["SwarmEnv", "sample_spawn"]

"""Any PettingZoo swarm env as a graph task: a declared observation layout and an action adapter.

:class:`DeclaredEnv` wraps a ``ParallelEnv`` whose agents share one observation shape. A
:class:`~envs.layout.DeclaredLayout` says which columns of a row are the observer's position and
velocity and which are the other bodies (:class:`~envs.layout.Slot`); the wrapper turns every row
into the row format of :class:`~envs.layout.GraphLayout` (ego block, then per slot ``present``, type
one-hot, ``rel_pos``, ``vel``, ``dist``, ``cos``, ``sin``, scalars), which every policy of this
project reads. An action adapter maps the policy's planar velocity command to the env's action and
back (:class:`VelocityAction`, :class:`MPEAction`).

What the conversion keeps: a row is rebuilt from the declared vectors and scalars alone, so a
rotation or reflection of the world acts on it as on this project's own rows (``rel_pos`` and
``vel`` turn, ``dist`` and ``cos`` stay, ``sin`` flips under reflections), and the observer's
absolute position enters only the ego block, which no graph policy reads (their graphs are relative
to the observer). ``cos`` and ``sin`` are measured from the observer's heading: the direction of its
velocity, kept while it stands still, and 0 until it first moves.

The global state for a centralised critic (:meth:`DeclaredEnv.global_observations`) lists, for
agent ``i``: itself, every other agent in index order (from the others' own position and velocity
columns: ``position`` must be declared), then the non-agent bodies of agent ``i``'s own row. Under
partial observability the critic therefore sees every agent, and the other bodies its agent sees.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo.utils.wrappers import BaseParallelWrapper

from envs.layout import EGO_DIM, NODE_TYPES, DeclaredLayout, GraphLayout

#: below this speed the heading is kept (as the engine of this project's tasks does)
STILL = 1e-9


# ---------------------------------------------------------------------- action adapters
@dataclass(frozen=True)
class VelocityAction:
    """The env's action is the planar velocity itself: a ``Box`` of shape (2,), symmetric about 0.

    The policy's command box is the env's. Equivariant as the env's dynamics are.
    """

    def policy_space(self, env_space: spaces.Space) -> spaces.Box:
        """The policy's ``Box(2)`` for the env's action space ``env_space`` (checked)."""
        if not isinstance(env_space, spaces.Box) or env_space.shape != (2,):
            raise ValueError(f"VelocityAction: the env's actions must be a Box of shape (2,), got {env_space}")
        if not np.array_equal(env_space.low, -env_space.high) or not np.all(np.isfinite(env_space.high)):
            raise ValueError(f"VelocityAction: the env's action box must be finite and symmetric, got {env_space}")
        return spaces.Box(env_space.low.astype(np.float32), env_space.high.astype(np.float32), dtype=np.float32)

    def to_env(self, velocity: np.ndarray) -> np.ndarray:
        """``(..., 2)`` commands -> the env's actions (the same)."""
        return np.asarray(velocity, dtype=np.float32)

    def from_env(self, action: np.ndarray) -> np.ndarray:
        """The env's actions -> ``(..., 2)`` commands."""
        return np.asarray(action, dtype=np.float32)


@dataclass(frozen=True)
class MPEAction:
    """MPE's continuous action ``[no-op, -x, +x, -y, +y]`` in ``Box(0, 1, (5,))``, whose net
    force is ``(a[2] - a[1], a[4] - a[3])``.

    A command ``(vx, vy)`` in ``[-1, 1]^2`` becomes ``[0, max(-vx, 0), max(vx, 0), max(-vy, 0),
    max(vy, 0)]``: MPE's force is then exactly ``(vx, vy)`` (times its sensitivity), with no
    clipping, and :meth:`from_env` inverts it. A command in the unit disc is exactly equivariant.
    """

    def policy_space(self, env_space: spaces.Space) -> spaces.Box:
        if not isinstance(env_space, spaces.Box) or env_space.shape != (5,):
            raise ValueError(
                f"MPEAction: the env's actions must be MPE's continuous Box of shape (5,), got {env_space}"
            )
        if not (np.all(env_space.low == 0.0) and np.all(env_space.high == 1.0)):
            raise ValueError(f"MPEAction: expected MPE's box [0, 1]^5, got {env_space}")
        return spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)

    def to_env(self, velocity: np.ndarray) -> np.ndarray:
        v = np.clip(np.asarray(velocity, dtype=np.float32), -1.0, 1.0)
        zero = np.zeros_like(v[..., :1])
        return np.concatenate([zero, np.maximum(-v[..., :1], 0), np.maximum(v[..., :1], 0),
                               np.maximum(-v[..., 1:], 0), np.maximum(v[..., 1:], 0)], axis=-1)  # fmt: skip

    def from_env(self, action: np.ndarray) -> np.ndarray:
        a = np.asarray(action, dtype=np.float32)
        return np.stack([a[..., 2] - a[..., 1], a[..., 4] - a[..., 3]], axis=-1)


ACTION_ADAPTERS = {"velocity": VelocityAction, "mpe": MPEAction}


# ---------------------------------------------------------------------- rows
def _slot_block(layout: GraphLayout, n_rows: int) -> tuple[np.ndarray, dict[str, slice]]:
    """An all-zero ``(n_rows, S, slot_dim)`` slot block of ``layout`` and its field offsets."""
    return np.zeros((n_rows, layout.n_slots, layout.slot_dim), dtype=np.float64), layout.offsets()


def _fill_geometry(slots: np.ndarray, f: dict[str, slice], rel: np.ndarray, vel: np.ndarray, heading: np.ndarray,
                   present: np.ndarray, types: np.ndarray) -> None:  # fmt: skip
    """Write ``present``, type, ``rel_pos``, ``vel``, ``dist``, ``cos``, ``sin`` of present slots.

    :param rel: (N, S, 2) relative positions, :param vel: (N, S, 2) velocities,
    :param heading: (N, 2) unit headings (or 0), :param present: (N, S) bool, :param types: (S,) type indices
    """
    dist = np.linalg.norm(rel, axis=-1)
    safe = np.where(dist > 0, dist, 1.0)
    cos = np.where(dist > 0, (rel * heading[:, None]).sum(-1) / safe, 0.0)
    sin = np.where(dist > 0, (heading[:, None, 0] * rel[..., 1] - heading[:, None, 1] * rel[..., 0]) / safe, 0.0)
    on = present.astype(np.float64)
    slots[..., f["present"].start] = on
    slots[:, np.arange(len(types)), f["type"].start + types] = on
    slots[..., f["rel_pos"]] = rel * on[..., None]
    slots[..., f["vel"]] = vel * on[..., None]
    slots[..., f["dist"].start] = dist * on
    slots[..., f["cos"].start] = cos * on
    slots[..., f["sin"].start] = sin * on


class ForwardsAgents:
    """A PettingZoo wrapper's ``agents``, read and written through to the env it wraps (a value set
    on the wrapper itself would hide the env's)."""

    env: Any

    @property
    def agents(self) -> list[str]:
        return self.env.agents

    @agents.setter
    def agents(self, value: list[str]) -> None:
        self.env.agents = value


class DeclaredEnv(ForwardsAgents, BaseParallelWrapper):
    """A ``ParallelEnv`` read through a :class:`~envs.layout.DeclaredLayout`: rows in the
    :class:`~envs.layout.GraphLayout` format, actions through an adapter (see the module docstring).

    It provides what :class:`sb3_hepn.CentralisedCriticWrapper` and :func:`sb3_hepn.make_vec_env`
    need of a swarm env (``observation_layout``, ``global_layout``, ``observation_rows``,
    ``global_observations()``, ``observation_bounds()``). Agents must all share one observation
    shape, and must not leave the episode one by one.

    :param env: the ``ParallelEnv``
    :param layout: what its observation columns are
    :param action: the action adapter (:data:`ACTION_ADAPTERS`: ``"velocity"``, ``"mpe"``, or an instance)
    """

    def __init__(self, env, layout: DeclaredLayout, action: Any = "velocity") -> None:
        super().__init__(env)
        if not isinstance(layout, DeclaredLayout):
            raise ValueError(f"layout: expected a DeclaredLayout, got {type(layout).__name__}")
        if isinstance(action, str):
            if action not in ACTION_ADAPTERS:
                raise ValueError(f"action: expected one of {tuple(ACTION_ADAPTERS)} or an adapter, got {action!r}")
            action = ACTION_ADAPTERS[action]()
        self.declared, self.adapter = layout, action
        agents = list(env.possible_agents)
        shapes = {env.observation_space(a).shape for a in agents}
        if len(shapes) != 1:
            raise ValueError(f"env: its agents' observations differ in shape ({sorted(shapes)}); a layout needs one")
        (shape,) = shapes
        if shape != (layout.obs_dim,):
            raise ValueError(f"layout.obs_dim: {layout.obs_dim}, but the env's observations have shape {shape}")
        self._policy_action_space = action.policy_space(env.action_space(agents[0]))
        self.possible_agents = agents
        self.n_agents = len(agents)
        self.observation_layout = layout.graph_layout()
        self._types = np.array([NODE_TYPES.index(s.node_type) for s in layout.slots])
        self._entities = [k for k, s in enumerate(layout.slots) if s.node_type != "agent"]
        # row i: the other agents in index order (the global view's agent slots)
        index = np.arange(self.n_agents)
        self._others = np.stack([np.delete(index, i) for i in index]).reshape(self.n_agents, self.n_agents - 1)
        self.global_layout = (
            None
            if layout.position is None
            else GraphLayout(
                ("agent",) * (self.n_agents - 1) + tuple(layout.slots[k].node_type for k in self._entities),
                self.observation_layout.extra_names,
            )
        )
        self._space = spaces.Box(*self.observation_bounds(), dtype=np.float32)
        self._headings = np.zeros((self.n_agents, 2))
        self._raw = np.zeros((self.n_agents, layout.obs_dim))
        self.observation_rows = np.zeros((self.n_agents, self.observation_layout.size), dtype=np.float32)

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> spaces.Box:
        return self._space

    def action_space(self, agent: str) -> spaces.Box:
        return self._policy_action_space

    def observation_bounds(self, global_view: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """float32 ``(low, high)`` of a row: flags in [0, 1], ``cos`` and ``sin`` in [-1, 1],
        ``dist`` >= 0, vectors and scalars unbounded (the env declares nothing about them)."""
        layout = self.global_layout if global_view else self.observation_layout
        if layout is None:
            raise ValueError("layout.position: the global state needs the observer's position columns")
        f = layout.offsets()
        low = np.full((layout.n_slots, layout.slot_dim), -np.inf)
        high = np.full_like(low, np.inf)
        for name in ("present", "type"):
            low[:, f[name]], high[:, f[name]] = 0.0, 1.0
        for name in ("cos", "sin"):
            low[:, f[name]], high[:, f[name]] = -1.0, 1.0
        low[:, f["dist"]] = 0.0
        ego = np.full(EGO_DIM, np.inf)
        return (np.r_[-ego, low.ravel()].astype(np.float32), np.r_[ego, high.ravel()].astype(np.float32))

    # ------------------------------------------------------------------ rows
    def _columns(self, raw: np.ndarray, columns: tuple[int, int] | None) -> np.ndarray:
        return np.zeros((len(raw), 2)) if columns is None else raw[:, list(columns)]

    def _present(self, raw: np.ndarray) -> np.ndarray:
        """(N, S) bool: which slots of each row are observed."""
        d = self.declared
        present = np.ones((len(raw), len(d.slots)), dtype=bool)
        for k, slot in enumerate(d.slots):
            if slot.present is not None:
                present[:, k] = raw[:, slot.present] > 0.5
            elif d.absent_when == "zero":
                cols = [*slot.rel_pos, *(slot.rel_vel or ()), *(c for _, c in slot.scalars)]
                present[:, k] = np.any(raw[:, cols] != 0.0, axis=1)
        return present

    def _rows(self, raw: np.ndarray) -> np.ndarray:
        """(N, observation_layout.size) rows of the raw observations ``raw`` (N, obs_dim)."""
        d, layout = self.declared, self.observation_layout
        ego_vel = self._columns(raw, d.velocity)
        slots, f = _slot_block(layout, len(raw))
        rel = np.stack([raw[:, list(s.rel_pos)] for s in d.slots], axis=1)
        vel = np.stack([self._columns(raw, s.rel_vel) + ego_vel if s.rel_vel else np.zeros_like(ego_vel)
                        for s in d.slots], axis=1)  # fmt: skip
        present = self._present(raw)
        _fill_geometry(slots, f, rel, vel, self._headings, present, self._types)
        names = layout.extra_names
        for k, slot in enumerate(d.slots):
            for name, column in slot.scalars:
                slots[:, k, f["extra"].start + names.index(name)] = raw[:, column] * present[:, k]
        ego = np.concatenate([self._columns(raw, d.position), ego_vel], axis=1)
        return np.concatenate([ego, slots.reshape(len(raw), -1)], axis=1).astype(np.float32)

    def global_observations(self) -> np.ndarray:
        """``(N, global_layout.size)``: every agent's view of the team, itself first (module docstring)."""
        if self.global_layout is None:
            raise ValueError("layout.position: the global state needs the observer's position columns")
        d, layout, raw, n = self.declared, self.global_layout, self._raw, self.n_agents
        pos, vel = self._columns(raw, d.position), self._columns(raw, d.velocity)
        others = self._others
        rel_agents = pos[others] - pos[:, None]  # (N, N-1, 2)
        local = self.observation_rows[:, EGO_DIM:].reshape(n, -1, self.observation_layout.slot_dim)
        f = layout.offsets()
        ent = local[:, self._entities]
        rel = np.concatenate([rel_agents, ent[..., f["rel_pos"]]], axis=1)
        velocities = np.concatenate([vel[others], ent[..., f["vel"]]], axis=1)
        present = np.concatenate([np.ones((n, n - 1), dtype=bool), ent[..., f["present"].start] > 0.5], axis=1)
        types = np.r_[np.zeros(n - 1, dtype=np.int64), self._types[self._entities]]
        slots, _ = _slot_block(layout, n)
        _fill_geometry(slots, f, rel, velocities, self._headings, present, types)
        slots[:, n - 1 :, f["extra"]] = ent[..., f["extra"]]
        ego = np.concatenate([pos, vel], axis=1)
        return np.concatenate([ego, slots.reshape(n, -1)], axis=1).astype(np.float32)

    def _observe(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if not obs:
            return obs
        agents = list(obs)
        if agents != list(self.possible_agents):
            raise RuntimeError(f"DeclaredEnv needs every agent in every step, got {agents}")
        self._raw = np.stack([np.asarray(obs[a], dtype=np.float64) for a in agents])
        vel = self._columns(self._raw, self.declared.velocity)
        speed = np.linalg.norm(vel, axis=1, keepdims=True)
        self._headings = np.where(speed > STILL, vel / np.maximum(speed, STILL), self._headings)
        self.observation_rows = self._rows(self._raw)
        return dict(zip(agents, self.observation_rows))

    # ------------------------------------------------------------------ the env API
    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        self._headings = np.zeros((self.n_agents, 2))
        return self._observe(obs), infos

    def step(self, actions: dict[str, np.ndarray]):
        env_actions = {agent: self.adapter.to_env(np.asarray(a)) for agent, a in actions.items()}
        obs, rewards, terminations, truncations, infos = self.env.step(env_actions)
        return self._observe(obs), rewards, terminations, truncations, infos

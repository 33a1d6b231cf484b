"""The scripted policies of the swarm tasks and their registry: the normalised score's references and the teachers.

Each scripted policy acts on the **true state** of a swarm env (positions of every body), one batch
of velocity commands for all agents per call; :data:`SCRIPTED` names them all, :data:`REFERENCES`
the one per task that scores 1.0 in ``(R - R_random) / (R_reference - R_random)`` (:mod:`envs.scoring`):

- Rendezvous, :class:`Centroid`: every agent heads for the team's centroid at full speed,
  slowing down so as not to overshoot it; :class:`LocalCentroid` is its decentralised variant
  (the centroid of the agents each one sees, itself included);
- Pursuit, :class:`Chase`: every pursuer runs at full speed straight at the prey (measured here:
  closing in on it from evenly spread directions first captures it later, at N = 4);
- Resource Collection, :class:`AssignAndGo`: a balanced assignment of agents to pools (minimum
  total distance, pool loads differing by at most one, solved exactly: :mod:`envs.assignment`),
  each agent heading for its own spot near its pool's centre, with repulsion from obstacles and
  other agents; :class:`NearestPool` is the same without the agreement (each agent takes its
  nearest pool), :class:`LocalAssignAndGo` its decentralised variant (the assignment of the agents
  each one sees), :class:`ReactiveAssignAndGo` a decentralised variant that replans at every step;
- MPE2 simple_spread, :class:`AssignLandmarks`: agents matched one to one to landmarks, each
  steering to its own with MPE's force.

A scripted policy is an object with ``reset(env)`` (at the start of every episode) and
``act(env) -> (N, 2)`` (:class:`Reference`); :func:`envs.scoring.run_episode` plays one episode
with it. Commands keep their direction and are scaled into the action box (clipping each axis
would turn them).

The teachers: :data:`TEACHERS` names the decentralised scripted policy of each task, and
:data:`EXPERTS` the ones that also plan from one agent's local observation row alone (no state),
so they can label every row of a rollout, whatever the VecEnv around the task: the targets of
:class:`~sb3_hepn.HEPNPPO`'s imitation term. With ``imitation_coef > 0`` the trainer adds
``imitation_coef * ||mean(o) - expert(o)||^2`` (averaged over rows) to the loss: DAgger's labels
(Ross et al., 2011) on PPO's own on-policy states, so the policy learns from the team reward and
from the expert at once (docs/method.md, "Expert guidance"). :func:`make_expert` builds an
:class:`ObservationExpert` for a config; it pickles with its task's constants, so
``HEPNPPO.load`` restores it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import numpy as np

from envs import make_parallel_env
from envs.assignment import balanced_assignment, hungarian
from envs.layout import GraphLayout, ObservationLayout


class Reference(Protocol):
    """A scripted policy: ``reset(env)`` at the start of every episode, then ``act(env)``, the
    ``(N, 2)`` commands of all agents at the env's true state."""

    def reset(self, env: Any) -> None: ...

    def act(self, env: Any) -> np.ndarray: ...


def _into_box(velocity: np.ndarray, v_max: np.ndarray) -> np.ndarray:
    """Scale each (2,) command down, keeping its direction, until it lies in the action box."""
    excess = np.max(np.abs(velocity) / v_max, axis=-1, keepdims=True)
    return velocity / np.maximum(excess, 1.0)


def _towards(positions: np.ndarray, targets: np.ndarray, env: Any, gain: float | None = None) -> np.ndarray:
    """Full speed towards ``targets``, but no farther than reaches them within one step; with a
    ``gain``, the command ``gain * (targets - positions)`` (in the box): a smooth approach."""
    return _into_box((targets - positions) * (1.0 / env.dt if gain is None else gain), env.v_max)


class Centroid:
    """Rendezvous: every agent heads for the centroid of the whole team (true state)."""

    def reset(self, env: Any) -> None:
        pass

    def act(self, env: Any) -> np.ndarray:
        positions = env.agent_positions
        return _towards(positions, np.broadcast_to(positions.mean(0), positions.shape), env)


class LocalCentroid(Centroid):
    """Rendezvous, decentralised: each agent heads for the centroid of the agents it sees
    (within ``visual_range``, itself included), from nothing but its own observation."""

    def act(self, env: Any) -> np.ndarray:
        positions = env.agent_positions
        seen = np.linalg.norm(positions[:, None] - positions[None], axis=-1) <= env.visual_range  # (N, N)
        targets = seen @ positions / seen.sum(1, keepdims=True)
        return _towards(positions, targets, env)


class Chase:
    """Pursuit: every pursuer runs at full speed straight at the prey."""

    def reset(self, env: Any) -> None:
        pass

    def act(self, env: Any) -> np.ndarray:
        positions = env.agent_positions
        return _towards(positions, np.broadcast_to(env.prey_position, positions.shape), env)


class AssignAndGo:
    """Resource Collection: a balanced assignment of agents to pools, then go, avoiding collisions.

    At reset each agent gets a pool (:func:`balanced_assignment` on the distances) and a spot
    near the pool's centre: the agents of one pool sit on a small ring, ``spacing`` times the
    collision radius apart, so the distance term stays small without collisions. On the way each
    agent is pushed away from obstacles and other agents closer than ``margin`` collision radii.

    :param spacing: distance between the spots of one pool, in collision radii
    :param margin: range of the repulsion, in collision radii
    :param push: strength of the repulsion, in units of the top speed at contact
    :param gain: the approach to the spot, ``gain * offset`` (per second) up to full speed;
        ``None``: reach it within one step (``1 / dt``)
    """

    gain: float | None = None  # the class default, for instances pickled before it existed

    def __init__(
        self, spacing: float = 1.45, margin: float = 1.25, push: float = 1.0, gain: float | None = None
    ) -> None:
        self.spacing, self.margin, self.push, self.gain = spacing, margin, push, gain
        self.spots: np.ndarray | None = None

    def assign(self, distances: np.ndarray) -> np.ndarray:
        """Each agent's pool from the ``(N, pools)`` distances: the balanced assignment."""
        return balanced_assignment(distances)

    def reset(self, env: Any) -> None:
        self.spots = self._plan(env, env.agent_positions)

    def _plan(self, env: Any, positions: np.ndarray) -> np.ndarray:
        """The ``(len(positions), 2)`` spots of the agents at ``positions`` under their assignment."""
        pools = env.pool_positions
        pool = self.assign(np.linalg.norm(positions[:, None] - pools[None], axis=-1))
        spots = pools[pool].copy()
        for r in np.unique(pool):
            members = np.flatnonzero(pool == r)
            offset = positions[members] - pools[r]
            order = np.argsort(np.arctan2(offset[:, 1], offset[:, 0]))  # keep the members' angular order
            spots[members[order]] = self._ring(env, pools[r], len(members))
        return spots

    def _ring(self, env: Any, centre: np.ndarray, k: int, obstacles: np.ndarray | None = None) -> np.ndarray:
        """``k`` spots near ``centre``, ``spacing`` collision radii apart, as far from the obstacles
        (default: all of the env's) as a few rings and rotations inside the pool allow (then as close
        to the centre as possible)."""
        return self._rings(env, centre[None], k, env.obstacle_positions if obstacles is None else obstacles)[0]

    def _rings(self, env: Any, centres: np.ndarray, k: int, obstacles: np.ndarray) -> np.ndarray:
        """:meth:`_ring` of each of the ``(P, 2)`` ``centres`` at once: ``(P, k, 2)`` spots."""
        cr = env.collision_radius
        smallest = 0.0 if k == 1 else self.spacing * cr / (2 * np.sin(np.pi / k))
        radii = np.unique(np.clip([smallest, 0.5 * env.pool_radius, 0.9 * env.pool_radius], smallest, None))
        turns = np.linspace(0, 2 * np.pi, 16, endpoint=False)
        angles = turns[:, None] + 2 * np.pi * np.arange(k) / k  # (T, k)
        offsets = radii[:, None, None, None] * np.stack([np.cos(angles), np.sin(angles)], -1)  # (R, T, k, 2)
        rings = centres[:, None, None] + offsets.reshape(1, -1, k, 2)  # (P, R * T, k, 2)
        clearance = (
            np.full(rings.shape[:2], np.inf)
            if len(obstacles) == 0
            else np.linalg.norm(rings[:, :, :, None] - obstacles[None, None, None], axis=-1).min(axis=(2, 3))
        )  # (P, R * T)
        safe = np.minimum(clearance, self.margin * cr)  # beyond the margin, more clearance does not matter
        radius = np.repeat(radii, len(turns))
        best = [np.lexsort((radius, -safe[p]))[0] for p in range(len(centres))]
        return rings[np.arange(len(centres)), best]

    def act(self, env: Any) -> np.ndarray:
        if self.spots is None:
            self.reset(env)
        positions = env.agent_positions
        velocity = _towards(positions, self.spots, env, self.gain)
        others = np.concatenate([positions, env.obstacle_positions])
        return _into_box(velocity + self._repulsion(env, positions[:, None] - others[None]), env.v_max)

    def _repulsion(self, env: Any, away: np.ndarray) -> np.ndarray:
        """The push ``(..., 2)`` from the bodies at offsets ``away`` ``(..., bodies, 2)`` (from each
        body to the agent): full speed at contact, fading to 0 at ``margin`` collision radii, added
        on top of the (boxed) attraction."""
        distance = np.linalg.norm(away, axis=-1)
        reach = self.margin * env.collision_radius
        near = (distance < reach) & (distance > 1e-9)
        push = np.where(near, (reach - distance) / (reach - env.collision_radius / 2) / np.maximum(distance, 1e-9), 0.0)
        return self.push * env.v_max.min() * (push[..., None] * away).sum(-2)


class NearestPool(AssignAndGo):
    """Resource Collection without agreement: :class:`AssignAndGo`, but each agent takes its
    nearest pool, whatever the others do (what a policy that ignores the balance term does best)."""

    def assign(self, distances: np.ndarray) -> np.ndarray:
        return np.argmin(distances, axis=1)


class LocalAssignAndGo(AssignAndGo):
    """Resource Collection, decentralised: :class:`AssignAndGo`, but at the start each agent plans
    the balanced assignment of the agents it sees (within ``visual_range``, itself included) and
    keeps its own spot of that plan; the repulsion acts within ``margin`` collision radii, inside
    any visual range. Agents that see the same team agree; the others may not."""

    def reset(self, env: Any) -> None:
        positions = env.agent_positions
        seen = np.linalg.norm(positions[:, None] - positions[None], axis=-1) <= env.visual_range  # (N, N)
        self.spots = np.stack(
            [self._plan(env, positions[seen[i]])[np.flatnonzero(seen[i]) == i][0] for i in range(len(positions))]
        )


class ReactiveAssignAndGo(AssignAndGo):
    """Resource Collection, decentralised, replanned at every step from what each agent sees.

    Every pool has ``ceil(N / pools)`` places (the team size ``N`` is known to every agent), laid
    out as :meth:`AssignAndGo._ring` lays them out around the obstacles the agent sees. At every
    step each agent matches the agents it sees (itself included) to places at minimum total
    distance (:func:`hungarian`) and heads for its own place, with :class:`AssignAndGo`'s
    repulsion from the agents and obstacles it sees. Agents that see the same agents and
    obstacles agree; as they gather at the pools they come to see one another, so their plans
    converge and no pool is left with more than its places. A pool's ring depends only on the
    obstacles within its largest radius plus ``margin`` collision radii of the pool, so all the
    agents close enough to see those obstacles lay it out alike.

    Each command is a function of one agent's view alone (:meth:`command`): :meth:`act` builds
    the views from the true state, :meth:`act_on_observations` from observation rows; the two
    give the same commands up to the observations' float32 rounding.
    """

    def reset(self, env: Any) -> None:
        self.spots = None

    def act(self, env: Any) -> np.ndarray:
        positions, pools, obstacles = env.agent_positions, env.pool_positions, env.obstacle_positions
        sees = np.linalg.norm(positions[:, None] - positions[None], axis=-1) <= env.visual_range  # (N, N)
        np.fill_diagonal(sees, False)
        sees_obstacle = np.linalg.norm(positions[:, None] - obstacles[None], axis=-1) <= env.visual_range  # (N, O)
        return np.stack(
            [
                self.command(env, positions[i], positions[sees[i]], pools, obstacles[sees_obstacle[i]], len(positions))
                for i in range(len(positions))
            ]
        )  # a scripted reference

    def act_on_observations(self, env: Any, rows: np.ndarray, layout: Any, n_agents: int) -> np.ndarray:
        """The commands of the agents whose local observations are ``rows``.

        :param env: the task's constants (``collision_radius``, ``pool_radius``, ``dt``, ``v_max``)
        :param rows: ``(B, layout.size)`` local observation rows (:mod:`envs.layout`)
        :param layout: their :class:`~envs.layout.GraphLayout`
        :param n_agents: the team size ``N``
        :return: ``(B, 2)`` commands
        """
        ego, slots = layout.split(np.asarray(rows, dtype=np.float64))
        fields, types = layout.offsets(), np.array(layout.slot_types)
        present = slots[..., fields["present"]][..., 0] > 0.5  # (B, S)
        bodies = ego[:, None, :2] + slots[..., fields["rel_pos"]]  # (B, S, 2) absolute positions
        pool_slots = types == "pool"
        if not present[:, pool_slots].all():
            raise ValueError("every pool must be observed (pool_visual_range=inf) to plan from observations")
        return np.stack(
            [
                self.command(
                    env,
                    ego[b, :2],
                    bodies[b, present[b] & (types == "agent")],
                    bodies[b, pool_slots],
                    bodies[b, present[b] & (types == "obstacle")],
                    n_agents,
                )
                for b in range(len(rows))
            ]
        ).reshape(len(rows), 2)

    def command(
        self, env: Any, own: np.ndarray, others: np.ndarray, pools: np.ndarray, obstacles: np.ndarray, n_agents: int
    ) -> np.ndarray:
        """One agent's ``(2,)`` command from its view: its position, the agents and obstacles it
        sees, every pool, and the team size."""
        velocity = _towards(own, self.place(env, own, others, pools, obstacles, n_agents), env, self.gain)
        away = own - np.concatenate([others, obstacles]).reshape(-1, 2)  # (seen bodies, 2)
        return _into_box(velocity + self._repulsion(env, away), env.v_max)

    def place(
        self, env: Any, own: np.ndarray, others: np.ndarray, pools: np.ndarray, obstacles: np.ndarray, n_agents: int
    ) -> np.ndarray:
        """The ``(2,)`` place the agent at ``own`` takes in the plan of what it sees."""
        places_per_pool = -(-n_agents // len(pools))
        places = self._rings(env, pools, places_per_pool, obstacles).reshape(-1, 2)  # pool by pool
        members = np.concatenate([own[None], others])  # the agent itself is member 0
        cost = np.zeros((len(places), len(places)))  # rows past the members: free places, cost 0
        cost[: len(members)] = np.linalg.norm(members[:, None] - places[None], axis=-1)
        rows, cols = hungarian(cost)
        return places[cols[rows == 0][0]]


class UniformRandom:
    """Uniformly random commands in the action box (the normalised score's 0.0).

    :param seed: seed of the commands
    """

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)

    def reset(self, env: Any) -> None:
        pass

    def act(self, env: Any) -> np.ndarray:
        return self.rng.uniform(-env.v_max, env.v_max, (len(env.agent_positions), 2))


class AssignLandmarks:
    """MPE2 simple_spread: a one-to-one assignment of agents to landmarks (Hungarian, on the
    distances at reset), then each agent steers to its landmark with MPE's force: the command
    ``gain * (target - x) - damping * v``, scaled into the unit disc (MPE's dynamics integrate
    the force, so the velocity term stops the overshoot).

    :param gain: the pull towards the landmark
    :param damping: the brake on the agent's own velocity
    """

    def __init__(self, gain: float = 4.0, damping: float = 1.0) -> None:
        self.gain, self.damping = gain, damping
        self.targets: np.ndarray | None = None

    def reset(self, env: Any) -> None:
        landmarks = env.landmark_positions
        distances = np.linalg.norm(env.agent_positions[:, None] - landmarks[None], axis=-1)
        self.targets = landmarks[hungarian(distances)[0]]

    def act(self, env: Any) -> np.ndarray:
        force = self.gain * (self.targets - env.agent_positions) - self.damping * env.agent_velocities
        return force / np.maximum(np.linalg.norm(force, axis=-1, keepdims=True), 1.0)


class Scripted(NamedTuple):
    """A registered scripted policy: the task it plays, its class and the class's arguments.
    Calling the entry builds the policy."""

    task: str
    policy: type
    arguments: dict[str, Any] = {}  # shared by the entries without arguments: never mutated

    def __call__(self) -> Reference:
        return self.policy(**self.arguments)


#: every scripted policy, by name
SCRIPTED: dict[str, Scripted] = {
    "centroid": Scripted("rendezvous", Centroid),
    "local_centroid": Scripted("rendezvous", LocalCentroid),
    "chase": Scripted("pursuit", Chase),
    "assign_and_go": Scripted("resource_collection", AssignAndGo),
    "nearest_pool": Scripted("resource_collection", NearestPool),
    "local_assign_and_go": Scripted("resource_collection", LocalAssignAndGo),
    "reactive_assign_and_go": Scripted("resource_collection", ReactiveAssignAndGo),
    # approaches its place at ``3 * offset`` per second instead of within one step
    "smooth_assign_and_go": Scripted("resource_collection", ReactiveAssignAndGo, {"gain": 3.0}),
    "assign_landmarks": Scripted("mpe2_simple_spread", AssignLandmarks),
}
#: the reference of each task (the normalised score's 1.0)
REFERENCES: dict[str, Scripted] = {
    "rendezvous": SCRIPTED["centroid"],
    "pursuit": SCRIPTED["chase"],
    "resource_collection": SCRIPTED["assign_and_go"],
    "mpe2_simple_spread": SCRIPTED["assign_landmarks"],
}
#: the decentralised scripted policy of each task, from what each agent sees (``benchmarks.imitation``
#: imitates it; Pursuit has none: its chase reads the prey's true position)
TEACHERS: dict[str, Scripted] = {
    "rendezvous": SCRIPTED["local_centroid"],
    "resource_collection": SCRIPTED["reactive_assign_and_go"],
}
#: the experts of the imitation term, by name: the scripted policies that plan from observation rows
EXPERTS: dict[str, Scripted] = {
    name: entry for name, entry in SCRIPTED.items() if hasattr(entry.policy, "act_on_observations")
}


@dataclass(frozen=True)
class TaskConstants:
    """The constants a scripted policy reads from its task (in place of the env)."""

    collision_radius: float
    pool_radius: float
    dt: float
    v_max: np.ndarray


class ObservationExpert:
    """A scripted policy that labels observation rows with its commands.

    :param name: the expert, a key of :data:`EXPERTS`
    :param env: the task's env (its constants and team size are read once)
    :param layout: the VecEnv's observation layout (the expert reads the actor part)
    """

    def __init__(self, name: str, env: Any, layout: ObservationLayout) -> None:
        if name not in EXPERTS:
            raise ValueError(f"expert: unknown expert {name!r}; one of {sorted(EXPERTS)}")
        task = EXPERTS[name].task
        if env.metadata.get("name") != f"{task}_v0":
            raise ValueError(f"expert {name!r} plays {task}, not {env.metadata.get('name')}")
        if not np.isinf(getattr(env, "pool_visual_range", np.inf)):
            raise ValueError(f"expert {name!r} plans from every pool: it needs pool_visual_range=inf")
        self.name, self.policy, self.n_agents = name, EXPERTS[name](), int(env.n_agents)
        self.constants = TaskConstants(
            float(env.collision_radius),
            float(env.pool_radius),
            float(env.dt),
            np.asarray(env.v_max, dtype=np.float64).copy(),
        )
        self.actor_layout: GraphLayout = layout.actor
        self.actor_slice = layout.actor_slice

    def __call__(self, rows: np.ndarray) -> np.ndarray:
        """``(B, action_dim)`` float32 commands for ``(B, D)`` observation rows.

        :param rows: observation rows of the VecEnv (actor part first, as ``layout`` lays them out)
        """
        commands = self.policy.act_on_observations(
            self.constants, rows[:, self.actor_slice], self.actor_layout, self.n_agents
        )
        return commands.astype(np.float32)

    def __repr__(self) -> str:
        return f"ObservationExpert({self.name!r}, n_agents={self.n_agents})"


def make_expert(
    name: str | None, task: str, env_kwargs: dict[str, Any], layout: ObservationLayout
) -> ObservationExpert | None:
    """The expert ``name`` for ``task`` with ``env_kwargs``.

    :param name: a key of :data:`EXPERTS`; ``None``: no expert
    :param task: task name
    :param env_kwargs: the task's constructor arguments
    :param layout: the VecEnv's observation layout
    """
    if name is None:
        return None
    return ObservationExpert(name, make_parallel_env(task, **env_kwargs), layout)

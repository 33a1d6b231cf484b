"""Scripted experts that label observation rows: the targets of :class:`~sb3_hepn.HEPNPPO`'s imitation term.

An expert is a decentralised scripted policy that acts on one agent's local observation alone
(no state), so it can label every row of a rollout, whatever the VecEnv around the task. With
``imitation_coef > 0`` the trainer adds ``imitation_coef * ||mean(o) - expert(o)||^2`` (averaged
over rows) to the loss: DAgger's labels (Ross et al., 2011) on PPO's own on-policy states, so the
policy learns from the team reward and from the expert at once (docs/method.md, "Expert guidance").

:data:`EXPERTS` names each expert and the task it plays; :func:`make_expert` builds one for a
config. An expert pickles with its task's constants, so ``HEPNPPO.load`` restores it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from envs.layout import GraphLayout, ObservationLayout
from envs.references import ReactiveAssignAndGo

#: each expert's name: (the task it plays, its scripted policy's class, the policy's arguments);
#: ``smooth_assign_and_go`` approaches its place at ``3 * offset`` per second instead of within one step
EXPERTS: dict[str, tuple[str, type, dict[str, Any]]] = {
    "reactive_assign_and_go": ("resource_collection", ReactiveAssignAndGo, {}),
    "smooth_assign_and_go": ("resource_collection", ReactiveAssignAndGo, {"gain": 3.0}),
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
        task, policy, arguments = EXPERTS[name]
        if env.metadata.get("name") != f"{task}_v0":
            raise ValueError(f"expert {name!r} plays {task}, not {env.metadata.get('name')}")
        if not np.isinf(getattr(env, "pool_visual_range", np.inf)):
            raise ValueError(f"expert {name!r} plans from every pool: it needs pool_visual_range=inf")
        self.name, self.policy, self.n_agents = name, policy(**arguments), int(env.n_agents)
        self.constants = TaskConstants(float(env.collision_radius), float(env.pool_radius), float(env.dt),
                                       np.asarray(env.v_max, dtype=np.float64).copy())
        self.actor_layout: GraphLayout = layout.actor
        self.actor_slice = layout.actor_slice

    def __call__(self, rows: np.ndarray) -> np.ndarray:
        """``(B, action_dim)`` float32 commands for ``(B, D)`` observation rows."""
        commands = self.policy.act_on_observations(self.constants, rows[:, self.actor_slice], self.actor_layout,
                                                   self.n_agents)
        return commands.astype(np.float32)

    def __repr__(self) -> str:
        return f"ObservationExpert({self.name!r}, n_agents={self.n_agents})"


def make_expert(name: str | None, task: str, env_kwargs: dict[str, Any], layout: ObservationLayout
                ) -> ObservationExpert | None:
    """The expert ``name`` for ``task`` with ``env_kwargs`` (``None``: no expert)."""
    if name is None:
        return None
    from envs import make_parallel_env

    return ObservationExpert(name, make_parallel_env(task, **env_kwargs), layout)

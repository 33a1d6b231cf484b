"""The swarm tasks of HEPN as PettingZoo environments (numpy only; no torch, no SB3)."""

from envs.layout import NODE_TYPES, DeclaredLayout, GraphLayout, ObservationLayout, Slot

#: every task, by name: the module whose ``parallel_env`` builds it (one registry)
REGISTRY: dict[str, str] = {
    "rendezvous": "envs.rendezvous_v0",
    "pursuit": "envs.pursuit_v0",
    "resource_collection": "envs.resource_collection_v0",
    # an outside env read through its declared layout (envs.declared); needs the optional mpe2
    "mpe2_simple_spread": "envs.mpe2_simple_spread_v4",
}
#: this project's own tasks (the kinematic engine, envs.engine)
TASKS = ("rendezvous", "pursuit", "resource_collection")
#: the tasks from outside, each through a declared layout
OUTSIDE_TASKS = tuple(name for name in REGISTRY if name not in TASKS)


def env_id(task: str) -> str:
    """The env id of a task (``rendezvous_v0``, ``mpe2_simple_spread_v4``): its module's name,
    the key of its section in a config file."""
    return REGISTRY[task].rsplit(".", 1)[1]


def task_of(name: str) -> str | None:
    """The task named ``name`` (a task or its env id), or ``None``."""
    if name in REGISTRY:
        return name
    return next((task for task in REGISTRY if env_id(task) == name), None)


def make_parallel_env(task: str, **kwargs):
    """Build task ``task`` (a key of :data:`REGISTRY`) as a ``ParallelEnv``."""
    import importlib

    if task not in REGISTRY:
        raise ValueError(f"task must be one of {tuple(REGISTRY)}, got {task!r}")
    return importlib.import_module(REGISTRY[task]).parallel_env(**kwargs)


__all__ = [
    "REGISTRY",
    "TASKS",
    "OUTSIDE_TASKS",
    "NODE_TYPES",
    "DeclaredLayout",
    "GraphLayout",
    "ObservationLayout",
    "Slot",
    "env_id",
    "task_of",
    "make_parallel_env",
]

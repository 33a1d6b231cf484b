"""The swarm tasks of HEPN as PettingZoo environments (numpy only; no torch, no SB3)."""

from envs.layout import NODE_TYPES, GraphLayout, ObservationLayout

TASKS = ("rendezvous", "pursuit", "resource_collection")


def make_parallel_env(task: str, **kwargs):
    """Build task ``task`` (one of :data:`TASKS`) as a ``ParallelEnv``."""
    import importlib

    if task not in TASKS:
        raise ValueError(f"task must be one of {TASKS}, got {task!r}")
    return importlib.import_module(f"envs.{task}_v0").parallel_env(**kwargs)


__all__ = ["TASKS", "NODE_TYPES", "GraphLayout", "ObservationLayout", "make_parallel_env"]

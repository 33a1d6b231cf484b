"""The old path of the scripted policies, the solver and the scoring (now :mod:`envs.scripted`,
:mod:`envs.assignment` and :mod:`envs.scoring`): saved models and old imports name it."""

from envs.assignment import _choices, balanced_assignment, hungarian
from envs.scoring import normalised_score, run_episode, yardstick
from envs.scripted import (
    REFERENCES,
    AssignAndGo,
    Centroid,
    Chase,
    LocalAssignAndGo,
    LocalCentroid,
    NearestPool,
    ReactiveAssignAndGo,
    Reference,
    UniformRandom,
    _into_box,
    _towards,
)

__all__ = [
    "REFERENCES", "AssignAndGo", "Centroid", "Chase", "LocalAssignAndGo", "LocalCentroid", "NearestPool",
    "ReactiveAssignAndGo", "Reference", "UniformRandom", "_choices", "_into_box", "_towards", "balanced_assignment",
    "hungarian", "normalised_score", "run_episode", "yardstick",
]

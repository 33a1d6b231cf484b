"""The old path of the scripted policies, the solver and the scoring (now :mod:`envs.scripted`,
:mod:`envs.assignment` and :mod:`envs.scoring`): saved models and old imports name it."""

from envs import assignment, scoring, scripted

#: the names this module held, by their new home
OLD_NAMES = {
    assignment: ("_choices", "balanced_assignment", "hungarian"),
    scoring: ("normalised_score", "run_episode", "yardstick"),
    scripted: (
        "REFERENCES",
        "AssignAndGo",
        "Centroid",
        "Chase",
        "LocalAssignAndGo",
        "LocalCentroid",
        "NearestPool",
        "ReactiveAssignAndGo",
        "Reference",
        "UniformRandom",
        "_into_box",
        "_towards",
    ),
}
globals().update({name: getattr(home, name) for home, names in OLD_NAMES.items() for name in names})
__all__ = [name for names in OLD_NAMES.values() for name in names]

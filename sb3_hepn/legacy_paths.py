"""Module paths of earlier versions, resolved to the modules that now hold their contents.

Saved zips name their classes by module path (``sb3_hepn.baselines.EGNNPolicy``,
``sb3_hepn.common.mlp.MAPPOMlpPolicy``, ...), and so may users' imports. Importing an old path
returns the new module itself, so classes keep one identity whichever path loaded them.
:func:`install` is called once by ``sb3_hepn/__init__.py``.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
from types import ModuleType

#: old module path -> the module that now holds its contents
OLD_PATHS: dict[str, str] = {
    "sb3_hepn.baselines": "sb3_hepn.policies",
    "sb3_hepn.common.policies": "sb3_hepn.policies.base",
    "sb3_hepn.common.mlp": "sb3_hepn.policies.mlp",
    "sb3_hepn.common.esp": "sb3_hepn.policies.esp",
    "sb3_hepn.gcs": "sb3_hepn.policies.gcs",
    "sb3_hepn.team_critic": "sb3_hepn.policies.team_critic",
    "sb3_hepn.value_norm": "sb3_hepn.policies.value_norm",
    "sb3_hepn.vec_env": "sb3_hepn.common.vec_env",
    "sb3_hepn.wrappers": "sb3_hepn.common.wrappers",
    "sb3_hepn.symmetry": "sb3_hepn.common.symmetry",
    "sb3_hepn.callbacks": "sb3_hepn.common.callbacks",
    "sb3_hepn.evaluate": "sb3_hepn.common.evaluation",
    "sb3_hepn.algos": "sb3_hepn.run.algos",
    "sb3_hepn.cli": "sb3_hepn.run.cli",
    "sb3_hepn.config": "sb3_hepn.run.config",
    "sb3_hepn.models": "sb3_hepn.run.models",
    "sb3_hepn.run_files": "sb3_hepn.run.run_files",
    "sb3_hepn.schema": "sb3_hepn.run.schema",
    "sb3_hepn.training": "sb3_hepn.run.training",
    "sb3_hepn.onnx_export": "sb3_hepn.deploy.onnx_export",
    "sb3_hepn.controller": "sb3_hepn.deploy.controller",
    "sb3_hepn.export": "sb3_hepn.deploy",
    "sb3_hepn.experts": "envs.scripted",
}


class _OldPathFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds the old paths of :data:`OLD_PATHS`; loading one imports (and returns) its new module."""

    def __init__(self) -> None:
        self._specs: dict[str, importlib.machinery.ModuleSpec] = {}

    def find_spec(self, fullname: str, path=None, target=None):
        if fullname not in OLD_PATHS:
            return None
        return importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec) -> ModuleType:
        module = importlib.import_module(OLD_PATHS[spec.name])
        self._specs[spec.name] = module.__spec__  # the import machinery sets __spec__ to the old path's
        return module

    def exec_module(self, module: ModuleType) -> None:
        # nothing to run (the new module ran when it was imported): give it back its own spec
        module.__spec__ = self._specs.pop(module.__spec__.name)


_FINDER = _OldPathFinder()


def install() -> None:
    """Put the old-path finder on ``sys.meta_path`` (once)."""
    if _FINDER not in sys.meta_path:
        sys.meta_path.append(_FINDER)

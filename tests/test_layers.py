"""The package's layers: imports point downward only, and the env and deployment side import no torch.

run/, deploy/ -> ppo/, sac/ -> policies/ -> nn/, common/ -> envs/ (CONTRIBUTING.md, "Layout").
Every import counts, a function's lazy one as much as a module's own.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: each layer's rank: a module may import its own layer and those of lower rank, and layers of
#: equal rank only where :data:`SIDEWAYS` lets it
RANKS = {
    "envs": 0,
    "sb3_hepn.nn": 1,
    "sb3_hepn.common": 1,
    "sb3_hepn.policies": 2,
    "sb3_hepn.ppo": 3,
    "sb3_hepn.sac": 3,
    "sb3_hepn.run": 4,
    "sb3_hepn.deploy": 4,
}
#: the two top layers use each other: ``export`` runs the exporter, the Controller loads a run's model
SIDEWAYS = {("sb3_hepn.run", "sb3_hepn.deploy"), ("sb3_hepn.deploy", "sb3_hepn.run")}
#: the package root: the public names, ``python -m sb3_hepn`` and the old paths, above every layer
ROOT_MODULES = {"sb3_hepn", "sb3_hepn.__main__", "sb3_hepn.legacy_paths"}


def layer_of(module: str) -> str | None:
    """The layer of a first-party module (``None``: the package root or not first-party)."""
    return next((layer for layer in RANKS if module == layer or module.startswith(layer + ".")), None)


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path) -> set[str]:
    """Every module that ``path`` imports, at any depth of its code (relative imports resolved)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the module's package up level - 1 packages
                name = module_name(path)
                package = (name if path.name == "__init__.py" else name.rpartition(".")[0]).split(".")
                base = ".".join([*package[: len(package) - node.level + 1], base]).strip(".")
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)  # `from pkg import module`
    return found


def package_modules() -> list[Path]:
    return sorted([*ROOT.glob("envs/**/*.py"), *ROOT.glob("sb3_hepn/**/*.py")])


def test_the_layers_are_the_folders() -> None:
    root = ROOT / "sb3_hepn"
    assert {p.name for p in root.glob("*.py")} == {"__init__.py", "__main__.py", "legacy_paths.py"}
    for layer in RANKS:
        folder = ROOT.joinpath(*layer.split("."))
        doc = ast.get_docstring(ast.parse((folder / "__init__.py").read_text()))
        assert doc and len(doc.splitlines()[0]) > 20, f"{layer}/__init__.py needs a one-line docstring of its layer"


def violations(name: str, imported: set[str]) -> list[str]:
    """The imports of module ``name`` that point upwards (or sideways where not allowed)."""
    own = layer_of(name)
    assert own is not None, f"{name} belongs to no layer"
    bad = []
    for module in imported:
        target = layer_of(module)
        if module in ROOT_MODULES:
            bad.append(module)  # the package root sits above every layer
        elif target is None or target == own:
            continue
        elif RANKS[target] > RANKS[own] or (RANKS[target] == RANKS[own] and (own, target) not in SIDEWAYS):
            bad.append(module)
    return sorted(bad)


@pytest.mark.parametrize("path", package_modules(), ids=lambda p: str(p.relative_to(ROOT)))
def test_nothing_imports_upwards(path: Path) -> None:
    name = module_name(path)
    if name not in ROOT_MODULES:
        assert not violations(name, imports_of(path)), f"{name} imports upwards or sideways"


def test_envs_import_no_torch_and_nothing_of_sb3_hepn() -> None:
    for path in ROOT.glob("envs/**/*.py"):
        bad = {m for m in imports_of(path) if m.split(".")[0] in ("torch", "stable_baselines3", "sb3_hepn")}
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_the_env_and_onnx_deployment_side_loads_without_torch() -> None:
    """What a robot imports (the tasks, the scripted policies, the Controller's ONNX path) pulls in
    neither torch nor Stable-Baselines3: checked in a fresh interpreter."""
    code = (
        "import sys\n"
        "import envs, envs.scripted, envs.scoring, envs.assignment, envs.render\n"
        "import envs.rendezvous_v0, envs.pursuit_v0, envs.resource_collection_v0\n"
        "import sb3_hepn\n"
        "from sb3_hepn import Controller\n"
        "import sb3_hepn.deploy.onnx_export\n"
        "print(sorted(m for m in ('torch', 'stable_baselines3') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout


def test_the_rule_catches_upward_and_sideways_imports(tmp_path: Path) -> None:
    """The checker itself, on made-up modules."""
    late = tmp_path / "late.py"
    late.write_text("def f():\n    from sb3_hepn.ppo import HEPNPPO\n    import sb3_hepn.run.cli as cli\n")
    assert {"sb3_hepn.ppo", "sb3_hepn.ppo.HEPNPPO", "sb3_hepn.run.cli"} <= imports_of(late)  # lazy ones count
    assert violations("sb3_hepn.policies.base", imports_of(late)) == [
        "sb3_hepn.ppo",
        "sb3_hepn.ppo.HEPNPPO",
        "sb3_hepn.run.cli",
    ]
    assert violations("sb3_hepn.nn.egn", {"sb3_hepn.common.symmetry"}) == ["sb3_hepn.common.symmetry"]
    assert violations("envs.engine", {"sb3_hepn.nn.graph"}) == ["sb3_hepn.nn.graph"]
    assert violations("sb3_hepn.common.vec_env", {"sb3_hepn", "envs.layout", "numpy"}) == ["sb3_hepn"]
    assert violations("sb3_hepn.deploy.controller", {"sb3_hepn.run.models", "sb3_hepn.ppo", "envs"}) == []
    # the two trainers sit side by side: neither imports the other
    assert violations("sb3_hepn.sac.sac", {"sb3_hepn.ppo.buffers", "sb3_hepn.policies.base"}) == [
        "sb3_hepn.ppo.buffers"
    ]
    assert violations("sb3_hepn.ppo.ppo", {"sb3_hepn.sac"}) == ["sb3_hepn.sac"]

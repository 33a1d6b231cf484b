"""Packaging: the installed wheel carries its configs; the ONNX deployment path needs no torch or SB3."""

from __future__ import annotations

import configparser
import os
import re
import shutil
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(args: list[str], cwd: Path, env: dict[str, str] | None = None, timeout: int = 300):
    return subprocess.run(
        args,
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})},
    )


@pytest.mark.slow
def test_installed_wheel_trains_from_another_directory(tmp_path) -> None:
    wheel_dir, site, work = tmp_path / "wheel", tmp_path / "site", tmp_path / "elsewhere"
    work.mkdir()
    source = tmp_path / "source"  # a copy: an in-tree build would write build/ into the repository
    shutil.copytree(
        ROOT,
        source,
        symlinks=True,
        ignore=shutil.ignore_patterns(".venv", ".git", "runs", "results", "build", "*.egg-info", "tests"),
    )
    pip = [sys.executable, "-m", "pip", "-q"]
    build = _run([*pip, "wheel", "--no-deps", "--no-build-isolation", str(source), "-w", str(wheel_dir)], tmp_path)
    assert build.returncode == 0, build.stderr
    install = _run([*pip, "install", "--no-deps", "--target", str(site), *map(str, wheel_dir.glob("*.whl"))], tmp_path)
    assert install.returncode == 0, install.stderr
    env = {"PYTHONPATH": str(site)}
    where = _run([sys.executable, "-c", "import sb3_hepn, envs; print(sb3_hepn.__file__, envs.__file__)"], work, env)
    assert where.stdout.split() and all(p.startswith(str(site)) for p in where.stdout.split()), where
    tiny = [
        "--hyperparams",
        "n_steps:2",
        "n_envs:1",
        "n_epochs:1",
        "policy_kwargs:{hidden_dim: 8, message_dim: 4}",
        "--env-kwargs",
        "n_agents:2",
        "max_cycles:4",
        "--no-progress",
    ]
    train = _run(
        [sys.executable, "-m", "sb3_hepn", "train", "--task", "pursuit", "-n", "16", "-f", str(work / "runs"), *tiny],
        work,
        env,
    )
    assert train.returncode == 0, train.stderr
    assert (work / "runs" / "pursuit" / "hepn_seed0" / "model.zip").is_file()


def _requirement_closure(names: list[str]) -> set[str]:
    """The installed distributions that ``names`` need, without extras (what a plain install pulls in)."""
    seen: set[str] = set()
    todo = list(names)
    while todo:
        name = todo.pop()
        key = re.sub(r"[-_.]+", "-", name).lower()
        if key in seen:
            continue
        seen.add(key)
        for requirement in metadata.requires(name) or []:
            if "extra ==" in requirement:
                continue
            marker_ok = ";" not in requirement or _marker_holds(requirement.split(";", 1)[1])
            if marker_ok:
                todo.append(re.split(r"[\s<>=!~\[;(]", requirement, maxsplit=1)[0])
    return seen


def _marker_holds(marker: str) -> bool:
    from packaging.markers import Marker

    return Marker(marker).evaluate()


def _deploy_requirements() -> list[str]:
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / "setup.cfg")
    lines = [line.strip() for line in cfg["options.extras_require"]["deploy"].splitlines() if line.strip()]
    return [re.split(r"[\s<>=!~\[;]", line, maxsplit=1)[0] for line in lines]


def _site_with(dists: set[str], site: Path) -> None:
    """A folder holding only ``dists`` (links to their installed files), for ``python -S``."""
    site.mkdir()
    for name in dists:
        dist = metadata.distribution(name)
        for top in {Path(str(f)).parts[0] for f in dist.files or []}:
            source = Path(str(dist.locate_file(top)))
            if source.exists() and not (site / top).exists() and not top.endswith(".pth") and top != "..":
                (site / top).symlink_to(source)


def test_controller_from_onnx_runs_with_the_deploy_extra_only(tmp_path) -> None:
    from sb3_hepn import make_vec_env
    from sb3_hepn.deploy.onnx_export import export_actor_onnx
    from sb3_hepn.ppo import HEPNPPO

    venv = make_vec_env("resource_collection", 1, dict(n_agents=3, n_obstacles=1), seed=0)
    model = HEPNPPO("HEPNPolicy", venv, n_steps=8, policy_kwargs=dict(hidden_dim=8, message_dim=4))
    onnx_path = export_actor_onnx(model, tmp_path / "actor.onnx")
    dists = _requirement_closure(_deploy_requirements())
    assert not dists & {"torch", "stable-baselines3", "pyyaml", "supersuit"}, dists
    _site_with(dists, tmp_path / "site")
    code = (
        "import sys\n"
        f"sys.path[:0] = [{str(tmp_path / 'site')!r}, {str(ROOT)!r}]\n"
        "import numpy as np\n"
        "from sb3_hepn.deploy.controller import Controller\n"
        f"c = Controller.from_onnx({str(onnx_path)!r}, 'resource_collection', {{'n_agents': 3, 'n_obstacles': 1}})\n"
        "rng = np.random.default_rng(0)\n"
        "cmd = c.act(rng.uniform(-1, 1, (3, 2)), np.zeros((3, 2)), pool_positions=rng.uniform(-1, 1, (2, 2)),\n"
        "            obstacle_positions=rng.uniform(-1, 1, (1, 2)))\n"
        "assert cmd.shape == (3, 2) and np.isfinite(cmd).all()\n"
        "for name in ('torch', 'stable_baselines3', 'yaml', 'supersuit'):\n"
        "    assert name not in sys.modules, name\n"
        "    try:\n"
        "        __import__(name)\n"
        "    except ImportError:\n"
        "        pass\n"
        "    else:\n"
        "        raise AssertionError(name + ' is importable: the test site is not isolated')\n"
        "print('ok')\n"
    )
    result = _run([sys.executable, "-S", "-c", code], tmp_path)
    assert result.returncode == 0 and result.stdout.strip().endswith("ok"), result.stderr[-3000:]

"""A wrong model is refused and nothing is overwritten: what an ONNX file records and
``Controller.from_onnx`` checks, damaged files, atomic export, the Controller's position limit, and
``Controller.from_model`` of another task. Seeded generators, many cases, bounded time."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import subprocess
import sys
import time
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from envs import TASKS, make_parallel_env
from sb3_hepn import make_vec_env
from sb3_hepn.deploy import onnx_export
from sb3_hepn.deploy.controller import Controller
from sb3_hepn.deploy.onnx_export import (
    META_PREFIX,
    check_onnx,
    describe_layout,
    export_actor_onnx,
    export_gcs_onnx,
    onnx_session,
)
from sb3_hepn.ppo import HEPNPPO
from sb3_hepn.run.config import validate_section
from sb3_hepn.run.models import build_model
from sb3_hepn.run.run_files import write_config
from tests.deploy_helpers import _perturb

ROOT = Path(__file__).resolve().parents[1]

#: the exported actors: rendezvous5 and pursuit4 read rows of the same size (52 values)
EXPORTS: dict[str, tuple[str, dict[str, Any]]] = {
    "rendezvous5": ("rendezvous", {"n_agents": 5, "visual_range": 0.6}),
    "pursuit4": ("pursuit", {"n_agents": 4}),
    "rendezvous4": ("rendezvous", {"n_agents": 4}),
    "rc3": ("resource_collection", {"n_agents": 3, "n_pools": 2, "n_obstacles": 1}),
}
#: the format-2 keys a format-1 file (older versions) lacks
NEW_KEYS = ("format", "sha256", "layout", "task", "env_kwargs", "method")


def _tiny(task: str, env_kwargs: dict[str, Any], policy: str = "HEPNPolicy", **policy_kwargs: Any) -> HEPNPPO:
    venv = make_vec_env(task, 1, env_kwargs, seed=0)
    kwargs = dict(hidden_dim=8, message_dim=4) if policy == "HEPNPolicy" else {}
    model = HEPNPPO(
        policy, venv, policy_kwargs=dict(layout=venv.layout, **kwargs, **policy_kwargs), n_steps=8, seed=0, device="cpu"
    )
    _perturb(model.policy.actor, 0.3, seed=1)
    return model


def _format1(path: Path, out: Path, keys: tuple[str, ...] = NEW_KEYS) -> Path:
    """``path`` as an older version wrote it: without the format-2 metadata (and no checksum), or without ``keys``."""
    import onnx

    model = onnx.load(str(path))
    keep = [(p.key, p.value) for p in model.metadata_props if p.key[len(META_PREFIX) :] not in keys]
    del model.metadata_props[:]
    for key, value in keep:
        prop = model.metadata_props.add()
        prop.key, prop.value = key, value
    onnx.save(model, str(out))
    return out


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The models of :data:`EXPORTS`, their files (with task, env_kwargs and method), one without a
    task and one of format 1."""
    folder = tmp_path_factory.mktemp("exports")
    models = {name: _tiny(task, kw) for name, (task, kw) in EXPORTS.items()}
    files = {
        name: export_actor_onnx(models[name], folder / f"{name}.onnx", task=task, env_kwargs=kw, method="hepn")
        for name, (task, kw) in EXPORTS.items()
    }
    files["untagged"] = export_actor_onnx(models["rendezvous5"], folder / "untagged.onnx")
    files["format1"] = _format1(files["rendezvous5"], folder / "format1.onnx")
    return {"models": models, "files": files, "folder": folder}


def _one_line_error(exc: pytest.ExceptionInfo, *names: str) -> str:
    text = str(exc.value)
    assert "\n" not in text and len(text) < 600, text
    for name in names:
        assert name in text, (name, text)
    return text


# ---------------------------------------------------------------------- what a file is for
def test_an_export_records_its_task_layout_and_method(exported):
    meta = onnx_session(exported["files"]["pursuit4"]).get_modelmeta().custom_metadata_map
    assert meta[META_PREFIX + "task"] == "pursuit" and meta[META_PREFIX + "method"] == "hepn"
    assert json.loads(meta[META_PREFIX + "env_kwargs"]) == {"n_agents": 4}
    assert json.loads(meta[META_PREFIX + "layout"]) == {
        "slot_types": ["agent", "agent", "agent", "prey"],
        "extra_names": [],
    }
    assert meta[META_PREFIX + "format"] == "2" and len(meta[META_PREFIX + "sha256"]) == 64
    untagged = onnx_session(exported["files"]["untagged"]).get_modelmeta().custom_metadata_map
    assert META_PREFIX + "task" not in untagged and META_PREFIX + "layout" in untagged
    # the task and env_kwargs it records are the defaults of from_onnx
    ctrl = Controller.from_onnx(exported["files"]["rendezvous5"])
    assert ctrl.n_agents == 5 and ctrl.env.visual_range == 0.6
    assert ctrl.metadata["task"] == "rendezvous"
    with pytest.raises(ValueError, match="records no task") as exc:
        Controller.from_onnx(exported["files"]["untagged"])
    _one_line_error(exc, str(exported["files"]["untagged"]))


def test_a_file_rewritten_on_purpose_without_its_checksum_keeps_its_identity(exported, tmp_path):
    path = exported["files"]["pursuit4"]
    import onnx

    model = onnx.load(str(path))
    model.doc_string = "optimised"  # rewritten by a tool: the checksum is stale
    onnx.save(model, str(tmp_path / "stale.onnx"))
    stale = tmp_path / "stale.onnx"
    stripped = _format1(path, tmp_path / "stripped.onnx", keys=("format", "sha256"))
    with pytest.raises(ValueError, match="corrupt"):
        Controller.from_onnx(stale)
    assert Controller.from_onnx(stripped).n_agents == 4
    with pytest.raises(ValueError, match="exported for the pursuit task, not for rendezvous"):
        Controller.from_onnx(stripped, "rendezvous", {"n_agents": 5})
    with pytest.raises(ValueError, match="3 agent \\+ 1 prey slots.*4 agent \\+ 1 prey slots"):
        Controller.from_onnx(stripped, "pursuit", {"n_agents": 5})


def _request(rng: np.random.Generator) -> tuple[str, dict[str, Any]]:
    """A (task, env_kwargs) a robot host may ask for: often a training one, else random sizes."""
    if rng.random() < 0.35:
        task, kw = EXPORTS[list(EXPORTS)[rng.integers(len(EXPORTS))]]
        return task, dict(kw)
    task = TASKS[rng.integers(len(TASKS))]
    kw: dict[str, Any] = {"n_agents": int(rng.integers(2, 7))}
    if task == "resource_collection":
        kw.update(n_pools=int(rng.integers(1, 4)), n_obstacles=int(rng.integers(0, 3)))
    if rng.random() < 0.2:
        kw["max_neighbours"] = int(rng.integers(1, 4))
    return task, kw


def test_from_onnx_refuses_an_actor_of_another_task_or_layout(exported):
    """Seeded requests against every export: accepted exactly when the task (if recorded) and the
    layout agree; refused in one line naming the file and both sides otherwise."""
    rng = np.random.default_rng(0)
    layouts = {name: exported["models"][name].policy.layout.actor for name in EXPORTS}
    layouts["untagged"] = layouts["format1"] = layouts["rendezvous5"]
    counts = {"accepted": 0, "task": 0, "layout": 0, "size": 0}
    start = time.perf_counter()
    for case in range(240):
        task, kw = _request(rng)
        name = list(exported["files"])[case % len(exported["files"])]
        path = exported["files"][name]
        recorded = EXPORTS.get(name, EXPORTS["rendezvous5"])[0] if name != "untagged" else None
        wanted = make_parallel_env(task, **kw).observation_layout
        if name == "format1":  # an older file: only the row size is known
            ok, why = wanted.size == layouts[name].size, "size"
        elif recorded is not None and recorded != task:
            ok, why = False, "task"
        else:
            ok, why = wanted == layouts[name], "layout"
        if ok:
            ctrl = Controller.from_onnx(path, task, kw)
            assert ctrl.layout == wanted and ctrl.n_agents == kw["n_agents"]
            counts["accepted"] += 1
            continue
        with pytest.raises(ValueError) as exc:
            Controller.from_onnx(path, task, kw)
        text = _one_line_error(exc, str(path), task)
        if why == "task":
            assert f"exported for the {recorded} task, not for {task}" in text
        elif why == "layout":
            assert describe_layout(layouts[name]) in text and describe_layout(wanted) in text, text
        else:
            assert f"rows of {layouts[name].size}" in text
        counts[why] += 1
    assert min(counts.values()) >= 5, counts
    assert time.perf_counter() - start < 60
    # the case: a Rendezvous actor on Pursuit, rows of the same size
    with pytest.raises(ValueError, match="exported for the rendezvous task, not for pursuit"):
        Controller.from_onnx(exported["files"]["rendezvous5"], "pursuit", {"n_agents": 4})
    with pytest.raises(ValueError, match="4 agent slots.*3 agent \\+ 1 prey slots"):
        Controller.from_onnx(exported["files"]["untagged"], "pursuit", {"n_agents": 4})
    # ... which a file of an older version cannot tell (the row-size check of its time)
    assert Controller.from_onnx(exported["files"]["format1"], "pursuit", {"n_agents": 4}).n_agents == 4


def test_export_refuses_a_task_env_kwargs_or_method_that_does_not_fit(exported, tmp_path):
    model = exported["models"]["rendezvous5"]
    target = tmp_path / "actor.onnx"
    old = export_actor_onnx(model, target, task="rendezvous", env_kwargs=EXPORTS["rendezvous5"][1]).read_bytes()
    bad: list[tuple[dict[str, Any], str]] = [
        (dict(task="pursuit", env_kwargs={"n_agents": 4}), "3 agent \\+ 1 prey slots"),
        (dict(task="rendezvous", env_kwargs={"n_agents": 4}), "3 agent slots"),
        (dict(task="rendezvous"), "3 agent slots"),  # the defaults: 4 agents
        (dict(task="flocking"), "task must be one of"),
        (dict(env_kwargs={"n_agents": 5}), "env_kwargs"),
        (dict(task="rendezvous", env_kwargs={"n_agents": 5, "tag": object()}), "env_kwargs: not JSON"),
        (dict(method="gcs"), "method: gcs trains a GCSPolicy"),
        (dict(method="ppo"), "method must be one of"),
    ]
    for kwargs, message in bad:
        with pytest.raises(ValueError, match=message) as exc:
            export_actor_onnx(model, target, **kwargs)
        _one_line_error(exc)
        assert target.read_bytes() == old and os.listdir(tmp_path) == ["actor.onnx"]
    # numpy numbers in env_kwargs are recorded as plain JSON
    path = export_actor_onnx(
        model, target, task="rendezvous", env_kwargs={"n_agents": np.int64(5), "visual_range": np.float32(0.6)}
    )
    assert Controller.from_onnx(path).n_agents == 5


def test_gcs_halves_and_team_sizes_are_refused(tmp_path):
    model = _tiny("rendezvous", {"n_agents": 4}, "GCSPolicy", net_arch=[16], hidden_dim=8, message_dim=4)
    team = export_gcs_onnx(model, tmp_path / "team.onnx", task="rendezvous", env_kwargs={"n_agents": 4}, method="gcs")
    assert Controller.from_onnx(team).n_agents == 4
    untagged = export_gcs_onnx(model, tmp_path / "untagged.onnx")
    # the same layout (3 agent slots), but teams of 6: the team graph cannot run them
    with pytest.raises(ValueError, match="teams of 4") as exc:
        Controller.from_onnx(untagged, "rendezvous", {"n_agents": 6, "max_neighbours": 3})
    _one_line_error(exc, str(untagged))
    for part in ("generator", "actor"):
        path = export_gcs_onnx(model, tmp_path / f"{part}.onnx", part=part)
        with pytest.raises(ValueError, match="not an actor") as exc:
            Controller.from_onnx(path, "rendezvous", {"n_agents": 4})
        _one_line_error(exc, str(path), part)
    with pytest.raises(ValueError, match="has 6 agents, GCS teams 4"):
        export_gcs_onnx(model, tmp_path / "x.onnx", task="rendezvous", env_kwargs={"n_agents": 6, "max_neighbours": 3})
    assert not (tmp_path / "x.onnx").exists()


# ---------------------------------------------------------------------- damaged files
def _damaged(data: bytes, rng: np.random.Generator, folder: Path) -> list[tuple[str, Path]]:
    """Seeded damaged copies of ``data`` (a format-2 file) and other things that are no ONNX model."""
    cases: list[tuple[str, bytes | None]] = []
    meta_start = data.index(META_PREFIX.encode()) - 8  # the metadata entries, and a few bytes before them
    cuts = {0, 1, len(data) - 1, *range(meta_start, len(data), 7), *rng.integers(1, len(data), 60).tolist()}
    cases += [(f"cut{k}", data[:k]) for k in sorted(cuts)]
    for i in range(60):
        flipped = bytearray(data)
        where = rng.integers(0, len(data), rng.integers(1, 9))
        if i % 3 == 0:  # inside the metadata
            where = rng.integers(meta_start, len(data), rng.integers(1, 4))
        for k in where:
            flipped[k] ^= int(rng.integers(1, 256))
        cases.append((f"flip{i}", bytes(flipped)))
    cases += [(f"random{i}", rng.bytes(int(rng.integers(1, 5000)))) for i in range(15)]
    cases += [("empty", b""), ("appended", data + b"\x00junk"), ("doubled", data + data), ("text", b"hello\n")]
    cases.append(("prefixed", b"\x08\x07" + data))
    with zipfile.ZipFile(folder / "actor.zip", "w") as archive:
        archive.writestr("actor.onnx", data)
    cases.append(("zip", (folder / "actor.zip").read_bytes()))
    paths = []
    for name, content in cases:
        path = folder / f"{name}.onnx"
        path.write_bytes(content)
        paths.append((name, path))
    (folder / "folder.onnx").mkdir()
    return [*paths, ("folder", folder / "folder.onnx"), ("missing", folder / "missing.onnx")]


def test_every_damaged_file_is_a_one_line_value_error_naming_it(exported, tmp_path):
    data = exported["files"]["rendezvous5"].read_bytes()
    cases = _damaged(data, np.random.default_rng(1), tmp_path)
    assert len(cases) >= 100
    start = time.perf_counter()
    for _name, path in cases:
        with pytest.raises(ValueError) as exc:
            Controller.from_onnx(path, "rendezvous", EXPORTS["rendezvous5"][1])
        _one_line_error(exc, str(path))
    assert time.perf_counter() - start < 60
    for _name, path in cases[::25]:  # check_onnx opens files the same way
        with pytest.raises(ValueError) as exc:
            check_onnx(path, exported["models"]["rendezvous5"])
        _one_line_error(exc, str(path))
    # the untouched file still opens
    assert Controller.from_onnx(exported["files"]["rendezvous5"]).n_agents == 5


# ---------------------------------------------------------------------- atomic export
def test_a_failed_write_leaves_the_old_actor_byte_for_byte(exported, tmp_path, monkeypatch):
    old_model, new_model = exported["models"]["rendezvous5"], _tiny(*EXPORTS["rendezvous5"])
    _perturb(new_model.policy.actor, 0.3, seed=9)
    target = tmp_path / "actor.onnx"
    old = export_actor_onnx(old_model, target).read_bytes()
    size = len(export_actor_onnx(new_model, tmp_path / "probe.onnx").read_bytes())
    (tmp_path / "probe.onnx").unlink()
    rng = np.random.default_rng(2)
    write = onnx_export._write_bytes

    def full_disk(k: int, silent: bool):
        def writer(path: Path, data: bytes) -> None:
            with path.open("wb") as file:
                file.write(data[:k])
            if not silent:  # a full disk; silent: a write that loses the end without saying so
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        return writer

    for case, k in enumerate([0, 1, size - 1, *rng.integers(0, size, 17).tolist()]):
        silent = case % 4 == 3
        monkeypatch.setattr(onnx_export, "_write_bytes", full_disk(int(k), silent))
        with pytest.raises(OSError) as exc:
            export_actor_onnx(new_model, target, task="rendezvous", env_kwargs=EXPORTS["rendezvous5"][1])
        assert silent or exc.value.errno == errno.ENOSPC
        assert target.read_bytes() == old, k
        assert os.listdir(tmp_path) == ["actor.onnx"]  # no temporary file left
    monkeypatch.setattr(onnx_export, "_write_bytes", write)

    # a check that fails (e.g. check_onnx on real rows) leaves it too; it sees the complete file beside it
    seen: list[Path] = []

    def failing_check(tmp: Path) -> None:
        seen.append(tmp)
        assert tmp.parent == tmp_path and tmp.read_bytes() != old
        check_onnx(tmp, old_model, n=8)  # the new file is not the old model's actor

    with pytest.raises(AssertionError, match="differs from torch"):
        export_actor_onnx(new_model, target, check=failing_check)
    assert target.read_bytes() == old and len(seen) == 1 and not seen[0].exists()
    # and a good export replaces it
    export_actor_onnx(new_model, target, check=lambda tmp: check_onnx(tmp, new_model, n=8))
    assert target.read_bytes() != old and check_onnx(target, new_model, n=8) <= 1e-5
    assert os.listdir(tmp_path) == ["actor.onnx"]


CHILD = """
import errno, hashlib, json, os, resource, signal, sys
import numpy as np
from sb3_hepn.deploy.onnx_export import export_actor_onnx
from tests.deploy_helpers import _model, _perturb

signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG instead
target, limits = sys.argv[1], json.loads(sys.argv[2])
old = hashlib.sha256(open(target, "rb").read()).hexdigest()
model = _model("HEPNPolicy", "rendezvous")
_perturb(model.policy.actor, 0.3, seed=5)
soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
results = []
for limit in limits:
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))
    try:
        export_actor_onnx(model, target)
        outcome = "ok"
    except OSError as exc:
        outcome = errno.errorcode.get(exc.errno, str(exc.errno))
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    same = hashlib.sha256(open(target, "rb").read()).hexdigest() == old
    results.append([limit, outcome, same, sorted(os.listdir(os.path.dirname(target)))])
print(json.dumps(results))
"""


def test_a_real_file_size_limit_mid_export_leaves_the_old_actor(exported, tmp_path):
    """The OS refuses writes past RLIMIT_FSIZE (as a full disk refuses them): seeded limits below
    the file's size fail and keep the old file; a limit above it succeeds."""
    target = tmp_path / "actor.onnx"
    old = export_actor_onnx(exported["models"]["rendezvous5"], target).read_bytes()
    size = len(old)
    limits = [0, 4096, *np.random.default_rng(3).integers(1, size - 200, 6).tolist(), 1 << 30]
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(target), json.dumps(limits)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert out.returncode == 0, out.stderr[-2000:]
    results = json.loads(out.stdout.strip().splitlines()[-1])
    for limit, outcome, same, listing in results[:-1]:
        assert outcome == "EFBIG" and same and listing == ["actor.onnx"], (limit, outcome, same, listing)
    assert results[-1][1] == "ok" and not results[-1][2]
    assert hashlib.sha256(target.read_bytes()).hexdigest() != hashlib.sha256(old).hexdigest()
    assert Controller.from_onnx(target, "rendezvous", EXPORTS["rendezvous5"][1]).n_agents == 5


# ---------------------------------------------------------------------- the position limit
POSITION_KEYS = {
    "rendezvous": ("agent_positions",),
    "pursuit": ("agent_positions", "prey_position"),
    "resource_collection": ("agent_positions", "pool_positions", "obstacle_positions"),
}
LIMIT_KWARGS = [{}, {"spawn_radius": 2.5}, {"max_cycles": 50, "dt": 0.05}, {"v_max": [0.5, 0.2]}]


def _zero_actor(rows: np.ndarray) -> np.ndarray:
    return np.zeros((len(rows), 2))


def _inside_state(env: Any, rng: np.random.Generator) -> dict[str, np.ndarray]:
    n = len(env.possible_agents)
    state = {"agent_positions": rng.uniform(-1, 1, (n, 2)), "agent_velocities": rng.uniform(-1, 1, (n, 2))}
    if "prey_position" in env.accepted_options:
        state["prey_position"] = rng.uniform(-1, 1, 2)
    for key, count in (("pool_positions", "n_pools"), ("obstacle_positions", "n_obstacles")):
        if key in env.accepted_options:
            state[key] = rng.uniform(-1, 1, (getattr(env, count), 2))
    return state


def test_positions_are_refused_exactly_beyond_the_stated_start_bound():
    """Seeded positions within a relative 1e-15 to 1e-1 of the limit, and far beyond it: accepted
    exactly when their norm is at most ``max_position`` (= the env's start bound, as the docs
    state), else a one-line ValueError naming the key and stating the limit; the env agrees."""
    rng = np.random.default_rng(4)
    default = Controller(_zero_actor, make_parallel_env("rendezvous"))
    assert (
        default.max_position == pytest.approx(1 + 200 * 0.1 * np.sqrt(2)) and f"{default.max_position:.4g}" == "29.28"
    )
    counts = {True: 0, False: 0}
    for case in range(400):
        task = TASKS[case % len(TASKS)]
        env = make_parallel_env(task, n_agents=3, **LIMIT_KWARGS[(case // 3) % len(LIMIT_KWARGS)])
        ctrl = Controller(_zero_actor, env)
        limit = ctrl.max_position
        assert limit == env.start_bound
        state = _inside_state(env, rng)
        key = POSITION_KEYS[task][rng.integers(len(POSITION_KEYS[task]))]
        value = state[key].reshape(-1, 2)
        i = rng.integers(len(value))
        if case % 10 == 9:
            radius = limit * 10.0 ** rng.uniform(0.1, 300)  # far beyond; up to 1e300
        else:
            radius = limit * (1 + rng.choice([-1, 0, 1]) * 10.0 ** -rng.uniform(0, 15))
        phi = rng.uniform(-np.pi, np.pi) if rng.random() < 0.8 else rng.integers(0, 4) * np.pi / 2
        value[i] = radius * np.array([np.cos(phi), np.sin(phi)])
        state[key] = value.reshape(state[key].shape)
        inside = bool(np.abs(value).max() <= limit and np.linalg.norm(value, axis=-1).max() <= limit)
        try:
            with np.errstate(over="ignore"):  # the env's norm of 1e300
                env.reset(options=state)
            env_ok = True
        except ValueError:
            env_ok = False
        try:
            commands = ctrl.act(**state)
            ok = True
        except ValueError as exc:
            text = str(exc)
            assert text.startswith(key) and f"{limit:.6g}" in text and "\n" not in text, text
            ok = False
        assert ok == inside == env_ok, (task, key, radius, limit)
        if ok:
            assert np.isfinite(commands).all()
        counts[ok] += 1
    assert min(counts.values()) > 100, counts


def test_spawn_radius_and_max_cycles_widen_the_limit_and_change_no_observation():
    """The docs' advice for a larger arena: the same state gives the same rows."""
    rng = np.random.default_rng(5)
    for task in TASKS:
        base = make_parallel_env(task, n_agents=3)
        state = _inside_state(base, rng)
        rows = Controller(_zero_actor, base).observations(**state)
        for kwargs in ({"spawn_radius": 40.0}, {"max_cycles": 5000}):
            wide = Controller(_zero_actor, make_parallel_env(task, n_agents=3, **kwargs))
            assert wide.max_position > 2 * base.start_bound
            np.testing.assert_array_equal(wide.observations(**state), rows)
            far = {**state, "agent_positions": state["agent_positions"] + base.start_bound}
            assert np.isfinite(wide.act(**far)).all()
            with pytest.raises(ValueError, match="start bound"):
                Controller(_zero_actor, base).act(**far)


# ---------------------------------------------------------------------- from_model of another task
SECTION = {
    "n_timesteps": 64,
    "policy": "HEPNPolicy",
    "n_envs": 1,
    "policy_kwargs": {"hidden_dim": 8, "message_dim": 4, "n_clusters": 2},
    "n_steps": 8,
}


def _run(root: Path, task: str, env_kwargs: dict[str, Any]) -> Path:
    """A run directory of ``task``: its model.zip and config.yml."""
    config = validate_section({**SECTION, "env_kwargs": env_kwargs}, task, "hepn", "test")
    model = build_model(config, seed=0)
    _perturb(model.policy.actor, 0.3, seed=2)
    run = root / task
    run.mkdir(parents=True)
    model.save(run / "model.zip")
    write_config(run, config, 0)
    return run / "model.zip"


@pytest.mark.parametrize("safe", [True, False])
def test_from_model_refuses_a_pursuit_model_for_rendezvous(tmp_path, safe):
    pursuit = _run(tmp_path, "pursuit", {"n_agents": 4, "max_cycles": 16})
    rendezvous = _run(tmp_path, "rendezvous", {"n_agents": 5, "max_cycles": 16})  # rows of the same size
    rng = np.random.default_rng(6)
    ctrl = Controller.from_model(pursuit, safe=safe)  # its own task: commands
    assert ctrl.n_agents == 4
    assert np.isfinite(ctrl.act(rng.uniform(-1, 1, (4, 2)), np.zeros((4, 2)), prey_position=np.zeros(2))).all()
    # asked for another task
    for env_kwargs in (None, {"n_agents": 5, "max_cycles": 16}, {"n_agents": 4}):
        with pytest.raises(ValueError) as exc:
            Controller.from_model(pursuit, "rendezvous", env_kwargs, safe=safe)
        _one_line_error(exc, "pursuit", "rendezvous")
    # a Pursuit zip in a Rendezvous run directory (its config.yml says rendezvous)
    swapped = rendezvous.with_name("swapped.zip")
    swapped.write_bytes(pursuit.read_bytes())
    with pytest.raises(ValueError) as exc:
        Controller.from_model(swapped, safe=safe)
    _one_line_error(exc, str(swapped.name))


def _cli_export(model_path: Path, onnx: Path) -> tuple[Path, float]:
    """The export call proposed for ``sb3_hepn.run.cli.cmd_export`` (the run's identity, checked before the rename)."""
    from sb3_hepn.policies.gcs import GCSPolicy
    from sb3_hepn.run.models import load_model

    model, run = load_model(model_path, safe=True)
    team_size = model.policy.team_size if isinstance(model.policy, GCSPolicy) else None
    identity = dict(task=run["task"], env_kwargs=run["env_kwargs"], method=run["algo"])
    errors: list[float] = []

    def check(tmp: Path) -> None:  # real rows of the run's task, in whole teams, before the rename
        errors.append(
            check_onnx(tmp, model.policy, n=16 * (team_size or 4), task=run["task"], env_kwargs=run["env_kwargs"])
        )

    if team_size:  # GCS decides for whole teams: the team decision in one graph
        path = export_gcs_onnx(model, onnx, check=check, **identity)
    else:
        path = export_actor_onnx(model, onnx, check=check, **identity)
    return path, errors[0]


def test_the_proposed_cli_export_records_the_run_and_checks_before_the_rename(tmp_path, monkeypatch):
    zip_path = _run(tmp_path, "pursuit", {"n_agents": 4, "max_cycles": 16})
    path, error = _cli_export(zip_path, tmp_path / "actor.onnx")
    assert error <= 1e-5
    ctrl = Controller.from_onnx(path)  # the task and env_kwargs of the run
    assert ctrl.metadata["method"] == "hepn" and ctrl.env.max_cycles == 16 and ctrl.n_agents == 4
    with pytest.raises(ValueError, match="exported for the pursuit task, not for rendezvous"):
        Controller.from_onnx(path, "rendezvous", {"n_agents": 5})
    old = path.read_bytes()
    # a torch-onnxruntime mismatch found by the check leaves the old file
    monkeypatch.setattr(onnx_export, "torch_actor", lambda policy: lambda rows: np.ones((len(rows), 2)))
    with pytest.raises(AssertionError, match="differs from torch"):
        _cli_export(zip_path, path)
    assert path.read_bytes() == old and sorted(os.listdir(tmp_path)) == ["actor.onnx", "pursuit"]

"""Nothing a user has is overwritten, a wrong model is refused, and every run folder has a way forward.

Seeded generators of many cases, each through the command line as a user types it: every refusal is
one line on stderr, exit status 2, no traceback, within a bounded time, and leaves every file as it was.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from sb3_hepn.common.files import atomic_write
from sb3_hepn.run.cli import main
from sb3_hepn.run.run_files import IDENTITY_MEMBER, MAX_NAME_BYTES, read_identity
from tests.test_cli import ROOT, TINY

TASKS = ("rendezvous", "pursuit", "resource_collection")
#: a tiny run of each task: seconds, not minutes
SMALL = {
    **TINY,
    "n_timesteps": 128,
    "n_envs": 1,
    "n_steps": 16,
    "n_epochs": 1,
    "env_kwargs": {"n_agents": 3, "max_cycles": 16},
    "policy_kwargs": {"hidden_dim": 8, "message_dim": 4},
}
#: the most seconds one refused command may take (it is refused before any work)
REFUSAL_SECONDS = 3.0


def _write_config(folder: Path, task: str, **changes) -> Path:
    path = folder / f"{task}.yml"
    path.write_text(yaml.safe_dump({f"{task}_v0": {"hepn": {**SMALL, **changes}}}))
    return path


def _train(root: Path, task: str, seed: int = 0, **changes) -> Path:
    config = _write_config(root, task, **changes)
    args = ["train", "--task", task, "--config", str(config), "-f", str(root / "runs"), "--seed", str(seed)]
    assert main([*args, "--no-progress"]) == 0
    return root / "runs" / task / f"hepn_seed{seed}"


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """One finished tiny run per task (with checkpoints), never written to by the tests."""
    root = tmp_path_factory.mktemp("runs")
    return {task: _train(root, task) for task in TASKS}


def _digests(*folders: Path) -> dict[str, str]:
    """The sha256 of every file below ``folders`` (links as their targets' names)."""
    found = {}
    for folder in folders:
        for path in sorted(folder.rglob("*")):
            if path.is_symlink():
                found[str(path)] = "link:" + os.readlink(path)
            elif path.is_file():
                found[str(path)] = hashlib.sha256(path.read_bytes()).hexdigest()
    return found


def _refused(args: list[str], capsys, *folders: Path) -> str:
    """Run ``args``: exit 2, one stderr line without a traceback, in bounded time, nothing changed."""
    before = _digests(*folders)
    start = time.perf_counter()
    code = main(args)
    seconds = time.perf_counter() - start
    err = capsys.readouterr().err
    assert code == 2, (args, err)
    assert err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err, err
    assert seconds < REFUSAL_SECONDS, (args, seconds)
    assert _digests(*folders) == before, args
    return err


def _copy_run(run: Path, root: Path) -> Path:
    """A copy of a run directory under the runs root ``root`` (``root/<task>/<algo>_seed<k>``)."""
    target = root / run.parent.name / run.name
    shutil.copytree(run, target)
    return target


# ---------------------------------------------------------------------- 1. no command writes over its inputs
def test_no_output_replaces_an_input_or_a_file_of_a_run(runs, tmp_path, capsys) -> None:
    rng = np.random.default_rng(0)
    run = _copy_run(runs["pursuit"], tmp_path)
    other = _copy_run(runs["rendezvous"], tmp_path)
    ckpt = sorted((run / "checkpoints").glob("ckpt_*.zip"))[0]
    user = tmp_path / "user"
    user.mkdir()
    (user / "notes.yml").write_text("a: 1\n")
    (user / "picture.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(32))
    (user / "weights.zip").write_bytes((run / "model.zip").read_bytes())
    os.symlink(run / "model.zip", user / "link_to_model.zip")
    os.link(run / "config.yml", user / "hardlink_to_config.json")
    (user / "actor.onnx").write_bytes(b"PK\x03\x04 not an onnx file")
    targets = [
        run / "model.zip",
        run / "config.yml",
        run / "returns.csv",
        run / "learning_curve.png",
        run / ".lock",
        ckpt,
        run / "checkpoints" / "manifest.json",
        run / "checkpoints" / "new.json",
        next((run / "tb").rglob("events.*")),
        other / "model.zip",
        other / "config.yml",
        run / ".." / run.name / "model.zip",
        user / "notes.yml",
        user / "picture.png",
        user / "weights.zip",
        user / "link_to_model.zip",
        user / "hardlink_to_config.json",
        user / "actor.onnx",
    ]
    commands = [("eval", "--out", ".json"), ("eval", "--gif", ".gif"), ("export", "--onnx", ".onnx")]
    for _ in range(150):
        command, option, suffix = commands[rng.integers(len(commands))]
        target = targets[rng.integers(len(targets))]
        if option != "--out" and rng.random() < 0.5:  # the same file under the option's own extension
            target = target.with_suffix(suffix) if target.suffix != suffix else target
            if not target.exists():
                continue
        model = run / "model.zip" if rng.random() < 0.8 else ckpt
        args = [command, "--model", str(model), option, str(target)]
        if command == "eval":
            args += ["--episodes", "1"] + (["--safe"] if rng.random() < 0.5 else [])
        _refused(args, capsys, run, other, user)


def test_train_never_replaces_a_run_it_was_not_asked_to_continue(runs, tmp_path, capsys) -> None:
    """Every subset of a run's files: train without --resume refuses (or starts a run where there is none)."""
    rng = np.random.default_rng(1)
    source = runs["rendezvous"]
    parts = ["config.yml", "returns.csv", "model.zip", "checkpoints", "tb", "learning_curve.png"]
    config = _write_config(tmp_path, "rendezvous")
    for case in range(40):
        chosen = [p for p in parts if rng.random() < 0.5] or [parts[rng.integers(len(parts))]]
        root = tmp_path / f"case{case}"
        run = root / "rendezvous" / "hepn_seed0"
        run.mkdir(parents=True)
        for part in chosen:
            (shutil.copytree if (source / part).is_dir() else shutil.copy2)(source / part, run / part)
        err = _refused(["train", "--task", "rendezvous", "--config", str(config), "-f", str(root)], capsys, root)
        assert "--resume" in err or "move model.zip away" in err, err


@pytest.mark.slow
def test_every_state_a_run_folder_can_be_left_in_has_a_way_forward(runs, tmp_path, capsys) -> None:
    source = runs["rendezvous"]
    config = _write_config(tmp_path, "rendezvous")
    base = ["train", "--task", "rendezvous", "--config", str(config), "--no-progress"]
    # stopped before the first checkpoint (kill -9, a bad --tensorboard-log, a failing option)
    started = tmp_path / "started" / "rendezvous" / "hepn_seed0"
    started.mkdir(parents=True)
    shutil.copy2(source / "config.yml", started)
    (started / "returns.csv").write_text("agent_steps,env_steps,team_return,length,wall_seconds\n48,16,-3.5,16,0.1\n")
    err = _refused([*base, "-f", str(tmp_path / "started")], capsys, tmp_path / "started")
    assert "pass --resume to start it again from step 0" in err
    assert main([*base, "-f", str(tmp_path / "started"), "--resume"]) == 0
    assert (started / "model.zip").is_file() and read_identity(started / "model.zip")["task"] == "rendezvous"
    # a finished run whose checkpoints are gone: the message says where to train
    finished = _copy_run(source, tmp_path / "finished")
    shutil.rmtree(finished / "checkpoints")
    for resume in ([], ["--resume"]):
        err = _refused([*base, "-f", str(tmp_path / "finished"), *resume], capsys, tmp_path / "finished")
        assert "another --log-folder or --seed" in err
    assert main([*base, "-f", str(tmp_path / "finished"), "--seed", "1"]) == 0
    # a folder that holds no run: --resume says to train without it, and that works
    err = _refused([*base, "-f", str(tmp_path / "none"), "--resume"], capsys, tmp_path)
    assert "train without --resume" in err
    assert main([*base, "-f", str(tmp_path / "none")]) == 0


# ---------------------------------------------------------------------- 3. a wrong model is refused
def test_a_model_of_another_task_or_env_is_refused_by_every_loader(runs, tmp_path, capsys) -> None:
    from sb3_hepn import HEPNPPO, Controller

    rng = np.random.default_rng(2)
    pairs = [(a, b) for a in TASKS for b in TASKS if a != b]
    for case in range(24):
        source, target = pairs[case % len(pairs)]
        run = _copy_run(runs[target], tmp_path / f"case{case}")
        wrong = run / "model.zip"
        if case % 2:  # a zip saved by plain model.save (no identity): its spaces tell it apart
            HEPNPPO.load(runs[source] / "model.zip").save(wrong)
            assert read_identity(wrong) is None
        else:
            shutil.copy2(runs[source] / "model.zip", wrong)
        for args in (
            ["eval", "--model", str(wrong), "--episodes", "1"],
            ["eval", "--model", str(wrong), "--episodes", "1", "--safe"],
            ["export", "--model", str(wrong), "--onnx", str(run / "actor.onnx")],
        ):
            err = _refused(args, capsys, run)
            assert (source in err and target in err) or "another task" in err, err
        for safe in (True, False):  # refused (ConfigError is a ValueError), never commands for the wrong task
            with pytest.raises(ValueError):
                Controller.from_model(wrong, safe=safe)
    # the same task, other env arguments: refused by the recorded identity
    for case in range(8):
        run = _copy_run(runs["pursuit"], tmp_path / f"env{case}")
        config = yaml.safe_load((run / "config.yml").read_text())
        config["env_kwargs"]["max_cycles"] = int(rng.integers(17, 100))
        (run / "config.yml").write_text(yaml.safe_dump(config))
        err = _refused(["eval", "--model", str(run / "model.zip"), "--episodes", "1", "--safe"], capsys, run)
        assert "env_kwargs" in err


def test_a_run_records_what_its_models_are(runs) -> None:
    import zipfile

    for task, run in runs.items():
        for path in [run / "model.zip", *(run / "checkpoints").glob("ckpt_*.zip")]:
            identity = read_identity(path)
            assert identity["task"] == task and identity["algo"] == "hepn" and identity["policy"] == "HEPNPolicy"
            assert identity["env_kwargs"] == SMALL["env_kwargs"] and identity["observation_size"] > 0
            assert IDENTITY_MEMBER in zipfile.ZipFile(path).namelist()
        manifest = json.loads((run / "checkpoints" / "manifest.json").read_text())
        assert set(manifest) == {p.name for p in (run / "checkpoints").glob("ckpt_*.zip")}  # digests of the full zips


# ---------------------------------------------------------------------- 5. every output checked before the work
def test_outputs_that_cannot_be_written_are_refused_before_the_work(runs, tmp_path, capsys) -> None:
    rng = np.random.default_rng(3)
    run = _copy_run(runs["rendezvous"], tmp_path)
    model = str(run / "model.zip")
    (tmp_path / "a_file").write_text("x")
    (tmp_path / "a_folder").mkdir()

    def bad_output(kind: str) -> Path:
        choice = rng.integers(7)
        name = f"out.{kind}"
        if choice == 0:  # a folder that does not exist, at any depth
            return tmp_path.joinpath(*[f"missing{k}" for k in range(rng.integers(1, 4))], name)
        if choice == 1:  # a name longer than a file system allows
            return tmp_path / ("n" * int(rng.integers(MAX_NAME_BYTES - 4, 400)) + f".{kind}")
        if choice == 2:  # not a regular file
            return Path(["/dev/full", "/dev/null", str(tmp_path / "a_folder")][rng.integers(3)])
        if choice == 3:  # under a file
            return tmp_path / "a_file" / name
        if choice == 4 and kind != "json":  # no extension, or another one
            return tmp_path / ("out" + ["", ".png", ".txt", ".json"][rng.integers(4)])
        if choice == 5:  # a folder of the run itself
            return run / ["checkpoints", "tb"][rng.integers(2)] / name
        return tmp_path / "a_folder" / ("x" * 300) / name

    for _ in range(120):
        command = ["eval", "export"][rng.integers(2)]
        if command == "export":
            args = ["export", "--model", model, "--onnx", str(bad_output("onnx"))]
        elif rng.random() < 0.5:
            args = ["eval", "--model", model, "--episodes", "1", "--out", str(bad_output("json"))]
        else:
            args = ["eval", "--model", model, "--episodes", "1", "--gif", str(bad_output("gif"))]
        _refused(args, capsys, run, tmp_path / "a_folder")
    # the default output's name stays within one file name, whatever --env-kwargs say
    long_range = "1." + "1" * 300
    assert main(["eval", "--model", model, "--episodes", "1", "--env-kwargs", f"visual_range:{long_range}"]) == 0
    written = [p for p in run.glob("eval_visual_range*.json")]
    assert len(written) == 1 and len(written[0].name) <= MAX_NAME_BYTES
    # --gif of a longer episode than it may record: refused before the episodes run
    _refused(
        ["eval", "--model", model, "--gif", str(tmp_path / "long.gif"), "--env-kwargs", "max_cycles:5000"], capsys, run
    )


# ---------------------------------------------------------------------- every output is atomic
_WRITER = """
import sys, json, numpy as np
from pathlib import Path
from sb3_hepn.common.evaluation import write_gif, write_json
kind, path = sys.argv[1], Path(sys.argv[2])
print("ready", flush=True)
for k in range(10**6):
    if kind == "json":
        write_json({"round": k, "values": list(range(20000))}, path)
    else:
        write_gif([np.full((64, 64, 3), (k + i) % 255, dtype=np.uint8) for i in range(40)], path)
"""


@pytest.mark.parametrize("kind", ["json", "gif"])
def test_a_writer_killed_at_any_point_leaves_the_old_output_whole(tmp_path, kind) -> None:
    from PIL import Image

    rng = np.random.default_rng(4)
    path = tmp_path / f"out.{kind}"
    script = tmp_path / "writer.py"
    script.write_text(_WRITER)
    for _ in range(12):
        proc = subprocess.Popen(
            [sys.executable, str(script), kind, str(path)],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
        )
        assert proc.stdout.readline().strip() == b"ready"
        time.sleep(float(rng.uniform(0.0, 0.4)))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        if not path.exists():
            continue  # killed before its first rename: no file, not half of one
        if kind == "json":
            data = json.loads(path.read_text())
            assert data["values"] == list(range(20000))
        else:
            with Image.open(path) as image:
                assert image.n_frames == 40
    assert path.exists()


def test_atomic_write_keeps_the_old_file_when_the_write_fails(tmp_path) -> None:
    rng = np.random.default_rng(5)
    path = tmp_path / "out.json"
    path.write_text('{"old": true}\n')
    for _ in range(50):
        cut = int(rng.integers(0, 5000))

        def write(tmp: Path, cut: int = cut) -> None:
            tmp.write_bytes(b"{" + b"x" * cut)
            raise OSError(28, "No space left on device", str(tmp))

        with pytest.raises(OSError):
            atomic_write(path, write)
        assert path.read_text() == '{"old": true}\n'
        assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


# ---------------------------------------------------------------------- 6. failures as one line
def test_a_full_disk_during_training_is_one_line_and_resume_continues(tmp_path, capsys, monkeypatch) -> None:
    import sb3_hepn.run.training as training

    config = _write_config(tmp_path, "rendezvous", n_timesteps=96)
    args = ["train", "--task", "rendezvous", "--config", str(config), "-f", str(tmp_path / "runs"), "--no-progress"]
    real = training.save_checkpoint

    def full_disk(*a, **k):
        raise OSError(28, "No space left on device", str(tmp_path / "runs" / "ckpt"))

    monkeypatch.setattr(training, "save_checkpoint", full_disk)
    assert main([*args, "--checkpoint-every", "16"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "No space left on device" in err and "--resume" in err, err
    monkeypatch.setattr(training, "save_checkpoint", real)
    assert main([*args, "--resume"]) == 0


def test_bad_run_folders_are_one_line(tmp_path, capsys) -> None:
    rng = np.random.default_rng(6)
    config = _write_config(tmp_path, "rendezvous")
    (tmp_path / "a_file").write_text("x")
    for _ in range(100):
        choice = rng.integers(3)
        if choice == 0:
            root = tmp_path / "a_file" / "runs"
        elif choice == 1:
            root = tmp_path / ("r" * int(rng.integers(MAX_NAME_BYTES + 1, 600)))
        else:
            root = tmp_path / "ok" / ("s" * int(rng.integers(MAX_NAME_BYTES + 1, 300))) / "deeper"
        args = ["train", "--task", "rendezvous", "--config", str(config), "-f", str(root)]
        if rng.random() < 0.3:
            args += ["--tensorboard-log", str(tmp_path / "a_file" / "tb")]
            root = tmp_path / "runs"
        _refused(args, capsys, tmp_path)


@pytest.mark.slow
def test_ctrl_c_at_any_moment_of_start_up_and_a_closed_pipe_leave_no_traceback(runs, tmp_path) -> None:
    rng = np.random.default_rng(7)
    config = _write_config(tmp_path, "rendezvous", n_timesteps=10**6)
    for k in range(6):
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "sb3_hepn",
                "train",
                "--task",
                "rendezvous",
                "--config",
                str(config),
                "-f",
                str(tmp_path / f"runs{k}"),
                "--no-progress",
            ],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
        )
        time.sleep(float(rng.uniform(0.3, 3.0)))
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        assert proc.returncode in (130, -signal.SIGINT) and "Traceback" not in err, err
    run = _copy_run(runs["rendezvous"], tmp_path / "pipe")
    shell = f"{sys.executable} -m sb3_hepn eval --model {run / 'model.zip'} --episodes 1 | head -c0"
    done = subprocess.run(shell, shell=True, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert "Traceback" not in done.stderr and "BrokenPipe" not in done.stderr, done.stderr
    assert json.loads((run / "eval.json").read_text())["episodes"] == 1  # the work was done and kept


def test_gif_clusters_needs_a_gif_and_writes_one(runs, tmp_path, capsys) -> None:
    run = _copy_run(runs["resource_collection"], tmp_path)
    model = str(run / "model.zip")
    err = _refused(["eval", "--model", model, "--episodes", "1", "--gif-clusters"], capsys, run)
    assert "--gif" in err
    gif = tmp_path / "clusters.gif"
    assert main(["eval", "--model", model, "--episodes", "1", "--gif", str(gif), "--gif-clusters"]) == 0
    assert gif.read_bytes()[:6] in (b"GIF87a", b"GIF89a")

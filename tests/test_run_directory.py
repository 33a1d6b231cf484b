"""Runs on disk (sb3_hepn.run.training): resume after kills and corrupt checkpoints, interrupts at update
boundaries, the run lock, config changes on resume, atomic files."""

from __future__ import annotations

import copy
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
import yaml
from torch.optim.optimizer import register_optimizer_step_pre_hook

from sb3_hepn import HEPNPPO
from sb3_hepn.run.cli import main
from sb3_hepn.run.config import ConfigError, RunConfig, validate_section
from sb3_hepn.run.models import resume_model
from sb3_hepn.run.run_files import (
    MANIFEST,
    check_resumed_config,
    lock_run_directory,
    run_directory,
    save_checkpoint,
    sha256,
    write_config,
)
from sb3_hepn.run.training import StopRequest, TeamReturnLogger, TrainingInterrupted, train
from tests.test_cli import ROOT, TINY, _config, _start_training

#: agent-steps of one rollout (one update) of TINY: copies x agents x n_steps
ROLLOUT = TINY["n_envs"] * TINY["env_kwargs"]["n_agents"] * TINY["n_steps"]
#: constant learning rates: a run's first k updates do not depend on its budget
CONSTANT = {"learning_rate": 5e-4, "critic_learning_rate": 5e-4}


def _run_config(**changes: Any) -> RunConfig:
    return validate_section(copy.deepcopy({**TINY, **changes}), "rendezvous", "hepn", "test")


def _train(root: Path, **kwargs: Any) -> Path:
    return train(kwargs.pop("config"), runs_root=root, progress_bar=False, **kwargs)


def _steps(run: Path) -> list[int]:
    with (run / "returns.csv").open(newline="") as file:
        return [int(row["agent_steps"]) for row in csv.DictReader(file)]


def _rows(run: Path) -> list[str]:
    """The episodes of ``returns.csv`` without their wall-clock seconds (the only column that may differ)."""
    return [line.rsplit(",", 1)[0] for line in (run / "returns.csv").read_text().splitlines()]


def _manifest(run: Path) -> dict[str, str]:
    return json.loads((run / "checkpoints" / MANIFEST).read_text())


def _tensors(obj: Any) -> list[th.Tensor]:
    """Every tensor of a (nested) state dict, in order."""
    if isinstance(obj, th.Tensor):
        return [obj]
    if isinstance(obj, dict):
        return [t for key in sorted(obj, key=str) for t in _tensors(obj[key])]
    if isinstance(obj, (list, tuple)):
        return [t for value in obj for t in _tensors(value)]
    return []


def _state(model: HEPNPPO) -> list[th.Tensor]:
    """The policy's tensors and both optimizers' states."""
    return _tensors(
        [model.policy.state_dict(), model.policy.optimizer.state_dict(), model.policy.critic_optimizer.state_dict()]
    )


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny finished run with checkpoints at 1, 2 and 3 rollouts."""
    root = tmp_path_factory.mktemp("finished")
    return _train(root, config=_run_config(n_timesteps=3 * ROLLOUT), checkpoint_every=ROLLOUT)


def _copy(run: Path, tmp_path: Path) -> Path:
    copy_of = run_directory(tmp_path / "runs", "rendezvous", "hepn", 0)
    shutil.copytree(run, copy_of)
    return copy_of


# ---------------------------------------------------------------------- 1. unreadable checkpoints
def _damage(path: Path, rng: np.random.Generator) -> str:
    """Make a zip unreadable: empty, truncated at a random offset, or random bytes."""
    data = path.read_bytes()
    kind = ["empty", "truncated", "random bytes"][rng.integers(3)]
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "truncated":
        path.write_bytes(data[: rng.integers(1, len(data))])
    else:
        path.write_bytes(rng.bytes(int(rng.integers(1, 2 * len(data)))))
    return kind


def test_resume_skips_unreadable_newest_checkpoints(finished_run, tmp_path, capsys):
    rng = np.random.default_rng(0)
    config = _run_config(n_timesteps=4 * ROLLOUT)
    for case in range(40):
        run = _copy(finished_run, tmp_path / str(case))
        n_bad = 1 + case % 2  # the newest, or the two newest
        kinds = [_damage(run / "checkpoints" / f"ckpt_{k * ROLLOUT}.zip", rng) for k in (3, 2)[:n_bad]]
        model = resume_model(run / "checkpoints", config, seed=0)
        assert model.num_timesteps == (3 - n_bad) * ROLLOUT, kinds
        lines = capsys.readouterr().out.splitlines()
        assert len(lines) == n_bad and all(line.startswith("resume: skipping ") for line in lines), (kinds, lines)
        assert f"ckpt_{3 * ROLLOUT}.zip" in lines[0]


def test_resume_through_a_truncated_checkpoint_continues_the_run(finished_run, tmp_path, capsys):
    run = _copy(finished_run, tmp_path)
    newest = run / "checkpoints" / f"ckpt_{3 * ROLLOUT}.zip"
    newest.write_bytes(newest.read_bytes()[: newest.stat().st_size // 2])
    _train(tmp_path / "runs", config=_run_config(n_timesteps=4 * ROLLOUT), resume=True, checkpoint_every=ROLLOUT)
    out = capsys.readouterr().out
    assert "skipping" in out and newest.name in out
    model = HEPNPPO.load(run / "model.zip")
    assert model.num_timesteps == 4 * ROLLOUT and model._n_updates == 4 * TINY["n_epochs"]
    # the rows of the third rollout were dropped with the checkpoint, and played again
    assert _steps(run) == [k * ROLLOUT for k in (1, 1, 2, 2, 3, 3, 4, 4)]
    assert _rows(run)[:5] == _rows(finished_run)[:5]
    HEPNPPO.load(newest)  # rewritten whole


def test_resume_with_no_readable_checkpoint_is_one_line_exit_2(finished_run, tmp_path, capsys):
    rng = np.random.default_rng(1)
    run = _copy(finished_run, tmp_path)
    for path in (run / "checkpoints").glob("ckpt_*.zip"):
        _damage(path, rng)
    config = _config(tmp_path, n_timesteps=4 * ROLLOUT)
    args = ["train", "--task", "rendezvous", "--config", str(config), "--runs", str(tmp_path / "runs"), "--resume"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no readable checkpoint" in err and str(run / "checkpoints") in err, err
    with pytest.raises(FileNotFoundError, match="no run to resume; train without --resume"):
        _train(tmp_path / "none", config=_run_config(), resume=True)


# ---------------------------------------------------------------------- 2. kill -9, 4. stale lock
def test_kill_9_then_resume_has_every_episode_once(tmp_path):
    n = 10 * ROLLOUT
    config = _config(tmp_path, n_timesteps=n)
    args = ["train", "--task", "rendezvous", "--config", str(config), "--runs", str(tmp_path / "runs")]
    args += ["--checkpoint-every", str(2 * ROLLOUT), "--no-progress"]
    proc = _start_training(args)
    run = run_directory(tmp_path / "runs", "rendezvous", "hepn", 0)
    deadline = time.time() + 240
    try:
        # kill while returns.csv holds episodes past the newest checkpoint
        while time.time() < deadline:
            saved = [int(p.stem.split("_")[1]) for p in (run / "checkpoints").glob("ckpt_*.zip")]
            steps = _steps(run) if saved else []
            if saved and steps and steps[-1] > max(saved):
                break
            time.sleep(0.01)
    finally:
        proc.kill()  # SIGKILL: no clean-up, the lock file stays
        proc.wait()
    assert saved and max(saved) < n and _steps(run)[-1] > max(saved), "the run should have been killed mid-way"
    assert (run / ".lock").read_text().strip() == str(proc.pid)

    assert main([*args, "--resume"]) == 0
    assert HEPNPPO.load(run / "model.zip").num_timesteps == n
    # two team episodes (copies) end with every rollout: an uninterrupted run's rows, none twice
    assert _steps(run) == [k * ROLLOUT for k in range(1, 11) for _ in range(2)]
    assert not list(run.rglob(".tmp_*"))


def test_returns_csv_truncation_keeps_the_rows_up_to_the_checkpoint(tmp_path):
    rng = np.random.default_rng(2)
    path = tmp_path / "returns.csv"
    header = ",".join(TeamReturnLogger.FIELDS)
    for _ in range(300):
        steps = np.sort(rng.integers(0, 1000, rng.integers(0, 12)))
        rows = [f"{s},{s // 3},{rng.normal():.6g},{rng.integers(1, 50)},{s / 100:.2f}" for s in steps]
        lines = ([header] if rng.random() < 0.9 else []) + rows
        text = "".join(f"{line}\r\n" for line in lines)
        if rng.random() < 0.3:  # a kill mid-row
            text += f"{rng.integers(0, 1000)},1,-2.5,32,1.5"[: rng.integers(1, 18)]
        path.write_text(text)
        limit = int(rng.integers(0, 1000))
        dropped = TeamReturnLogger.truncate(path, limit)
        kept = [r for s, r in zip(steps, rows) if s <= limit]
        assert path.read_text().splitlines() == [header, *kept]
        assert dropped >= len(rows) - len(kept)


# ---------------------------------------------------------------------- 3. interrupts
def _signal_at_optimizer_steps(signum: int, steps: tuple[int, ...]):
    """A global optimizer hook that sends ``signum`` to this process at those optimizer steps
    (4 per update of TINY: two epochs, actor and critic): in the middle of an update."""
    count = [0]

    def hook(optimizer: th.optim.Optimizer, args: Any, kwargs: Any) -> None:
        count[0] += 1
        if count[0] in steps:
            os.kill(os.getpid(), signum)

    return register_optimizer_step_pre_hook(hook)


@pytest.mark.parametrize("signum,update", [(signal.SIGINT, 2), (signal.SIGTERM, 1)])
def test_a_signal_mid_update_saves_at_the_boundary_and_resume_repeats_no_update(tmp_path, capsys, signum, update):
    n_epochs, n = TINY["n_epochs"], 3 * ROLLOUT
    config = _run_config(n_timesteps=n, **CONSTANT)
    previous = signal.getsignal(signum)
    handle = _signal_at_optimizer_steps(signum, (4 * (update - 1) + 2,))
    try:
        with pytest.raises(TrainingInterrupted) as info:
            _train(tmp_path / "runs", config=config, checkpoint_every=10 * n)
    finally:
        handle.remove()
    assert info.value.signum == signum and signal.getsignal(signum) is previous
    assert "interrupted: saved" in capsys.readouterr().out
    run = run_directory(tmp_path / "runs", "rendezvous", "hepn", 0)
    assert [p.name for p in (run / "checkpoints").glob("ckpt_*.zip")] == [info.value.checkpoint.name]
    interrupted = HEPNPPO.load(info.value.checkpoint)
    # the interrupted update was finished, and nothing of the next one was done
    assert interrupted.num_timesteps == update * ROLLOUT and interrupted._n_updates == update * n_epochs

    # bit for bit the state of an uninterrupted run of that many updates (same seed)
    reference = _train(tmp_path / "reference", config=_run_config(n_timesteps=update * ROLLOUT, **CONSTANT))
    expected = HEPNPPO.load(reference / "model.zip")
    assert all(th.equal(a, b) for a, b in zip(_state(interrupted), _state(expected), strict=True))
    assert _rows(run) == _rows(reference)

    _train(tmp_path / "runs", config=config, resume=True)
    final = HEPNPPO.load(run / "model.zip")
    assert final.num_timesteps == n and final._n_updates == 3 * n_epochs  # an uninterrupted run's
    assert _steps(run) == [k * ROLLOUT for k in (1, 2, 3) for _ in range(2)]


def test_a_second_signal_stops_at_once_without_a_checkpoint(tmp_path, capsys):
    handle = _signal_at_optimizer_steps(signal.SIGINT, (2, 3))
    try:
        with pytest.raises(KeyboardInterrupt) as info:
            _train(tmp_path / "runs", config=_run_config(n_timesteps=3 * ROLLOUT), checkpoint_every=10 * ROLLOUT)
    finally:
        handle.remove()
    assert not isinstance(info.value, TrainingInterrupted)
    run = run_directory(tmp_path / "runs", "rendezvous", "hepn", 0)
    assert not list((run / "checkpoints").glob("ckpt_*.zip")) and not list(run.rglob(".tmp_*"))
    assert "no checkpoint saved" in capsys.readouterr().out


def test_stop_request_restores_the_handlers():
    before = {s: signal.getsignal(s) for s in StopRequest.SIGNALS}
    with StopRequest() as stop:
        assert all(signal.getsignal(s) == stop._handle for s in StopRequest.SIGNALS)
        os.kill(os.getpid(), signal.SIGTERM)  # deferred: recorded, nothing raised
        assert stop.signum == signal.SIGTERM
    assert {s: signal.getsignal(s) for s in StopRequest.SIGNALS} == before


def _long_training(tmp_path: Path, **popen_kwargs: Any) -> subprocess.Popen:
    """``python -m sb3_hepn train`` of 10^6 steps into ``tmp_path/runs``, started in a child process."""
    config = _config(tmp_path, n_timesteps=10**6)
    args = ["train", "--task", "rendezvous", "--config", str(config), "--runs", str(tmp_path / "runs"), "--no-progress"]
    return subprocess.Popen(
        [sys.executable, "-m", "sb3_hepn", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        **popen_kwargs,
    )


@pytest.mark.parametrize("ignored", StopRequest.SIGNALS)
def test_a_signal_inherited_as_ignored_stays_ignored(ignored):
    previous = signal.signal(ignored, signal.SIG_IGN)
    try:
        with StopRequest() as stop:
            assert signal.getsignal(ignored) is signal.SIG_IGN
            os.kill(os.getpid(), ignored)  # nothing: neither a stop nor an interrupt
            assert stop.signum is None
            others = [s for s in StopRequest.SIGNALS if s != ignored]
            assert all(signal.getsignal(s) == stop._handle for s in others)
        assert signal.getsignal(ignored) is signal.SIG_IGN
    finally:
        signal.signal(ignored, previous)


def test_under_nohup_a_closed_terminal_and_ctrl_c_of_a_background_job_do_not_stop_training(tmp_path):
    """SIGHUP and SIGINT inherited as ignored (``nohup cmd &`` in a script): the training goes on
    through both, from the imports on, and SIGTERM still stops it with a checkpoint."""

    def as_nohup_in_the_background() -> None:
        signal.signal(signal.SIGHUP, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)

    proc = _long_training(tmp_path, preexec_fn=as_nohup_in_the_background)
    run = run_directory(tmp_path / "runs", "rendezvous", "hepn", 0)

    def wait_for_rows(n: int) -> None:
        deadline = time.time() + 240
        while time.time() < deadline and (not (run / "returns.csv").exists() or len(_steps(run)) < n):
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.05)

    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)  # during the imports
    wait_for_rows(2)
    for signum in (signal.SIGHUP, signal.SIGINT):  # during training
        proc.send_signal(signum)
    rows = len(_steps(run))
    wait_for_rows(rows + 2)  # two more episodes: it trained on
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "interrupted: saved" in out, err
    assert len(list((run / "checkpoints").glob("ckpt_*.zip"))) == 1


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP])  # a scheduler; a closed terminal
def test_sigterm_from_a_scheduler_saves_like_ctrl_c(tmp_path, signum):
    proc = _long_training(tmp_path)
    run = run_directory(tmp_path / "runs", "rendezvous", "hepn", 0)
    deadline = time.time() + 240
    while time.time() < deadline and (not (run / "returns.csv").exists() or len(_steps(run)) < 3):
        time.sleep(0.05)
    proc.send_signal(signum)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "interrupted: saved" in out, err
    (ckpt,) = (run / "checkpoints").glob("ckpt_*.zip")
    model = HEPNPPO.load(ckpt)
    assert model.num_timesteps > 0 and model.num_timesteps % ROLLOUT == 0
    assert model._n_updates == TINY["n_epochs"] * model.num_timesteps // ROLLOUT
    assert _manifest(run)[ckpt.name] == sha256(ckpt)


# ---------------------------------------------------------------------- 4. the lock
def test_a_second_training_in_a_locked_run_directory_is_one_line_exit_2(tmp_path, capsys):
    run = run_directory(tmp_path / "runs", "rendezvous", "hepn", 0)
    args = ["train", "--task", "rendezvous", "--config", str(_config(tmp_path)), "--runs", str(tmp_path / "runs")]
    with lock_run_directory(run):  # as a running training holds it
        assert main(args) == 2
        assert main([*args, "--resume"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and all(str(run) in line and f"pid {os.getpid()}" in line for line in err), err
    assert sorted(p.name for p in run.iterdir()) == [".lock"]  # the second training touched nothing


def test_a_killed_holder_leaves_no_stale_lock(tmp_path):
    run = tmp_path / "run"
    code = (
        "import sys; from pathlib import Path; from sb3_hepn.run.run_files import lock_run_directory\n"
        f"with lock_run_directory(Path({str(run)!r})):\n    print('locked', flush=True); sys.stdin.read()\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code], cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "locked"
        with pytest.raises(FileExistsError, match=f"pid {proc.pid}"), lock_run_directory(run):
            pass
    finally:
        proc.kill()
        proc.wait()
    assert (run / ".lock").read_text().strip() == str(proc.pid)  # the file stays, the lock does not
    with lock_run_directory(run):
        assert (run / ".lock").read_text().strip() == str(os.getpid())


# ---------------------------------------------------------------------- 5. config changes on resume
#: (key path in the section, generator of a different valid value)
CHANGES = [
    (("policy_kwargs", "hidden_dim"), lambda rng: int(rng.choice([8, 24, 32]))),
    (("policy_kwargs", "n_clusters"), lambda rng: int(rng.choice([1, 3]))),
    (("n_epochs",), lambda rng: int(rng.integers(3, 9))),
    (("n_steps",), lambda rng: int(rng.choice([16, 64]))),
    (("n_envs",), lambda rng: int(rng.integers(3, 5))),
    (("env_kwargs", "n_agents"), lambda rng: int(rng.integers(4, 6))),
    (("env_kwargs", "visual_range"), lambda rng: float(rng.uniform(0.5, 3.0))),
    (("learning_rate",), lambda rng: f"lin_{rng.uniform(1e-4, 1e-3):.3g}"),
    (("gamma",), lambda rng: float(rng.uniform(0.9, 0.98))),
]


def test_resume_refuses_any_config_change_but_the_budget(finished_run, tmp_path):
    rng = np.random.default_rng(3)
    stored = (finished_run / "config.yml").read_bytes()
    for _ in range(200):
        section = copy.deepcopy(TINY)
        changed = [CHANGES[i] for i in rng.choice(len(CHANGES), rng.integers(0, 4), replace=False)]
        for keys, value in changed:
            parent = section
            for key in keys[:-1]:
                parent = parent[key]
            parent[keys[-1]] = value(rng)
        section["n_timesteps"] = int(rng.integers(1, 10 * ROLLOUT))
        config = validate_section(section, "rendezvous", "hepn", "test")
        names = sorted({".".join(keys) for keys, _ in changed})
        if not names:
            check_resumed_config(finished_run, config, seed=0)
            continue
        with pytest.raises(ConfigError) as info:
            check_resumed_config(finished_run, config, seed=0)
        message = str(info.value)
        assert "\n" not in message and str(finished_run / "config.yml") in message
        listed = message.split("differs from the run's in ", 1)[1].split(" (only")[0].split(", ")
        assert listed == names, (listed, names)
    assert (finished_run / "config.yml").read_bytes() == stored


def test_resume_with_a_new_budget_updates_config_yml_and_safe_eval_works(finished_run, tmp_path, capsys):
    run = _copy(finished_run, tmp_path)
    runs = str(tmp_path / "runs")
    changed = _config(tmp_path, n_timesteps=4 * ROLLOUT, policy_kwargs={"hidden_dim": 32})
    assert main(["train", "--task", "rendezvous", "--config", str(changed), "--runs", runs, "--resume"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "policy_kwargs.hidden_dim" in err and "n_timesteps" in err
    assert (run / "config.yml").read_bytes() == (finished_run / "config.yml").read_bytes()

    budget = _config(tmp_path, n_timesteps=4 * ROLLOUT)
    assert (
        main(["train", "--task", "rendezvous", "--config", str(budget), "--runs", runs, "--resume", "--no-progress"])
        == 0
    )
    stored = yaml.safe_load((run / "config.yml").read_text())
    assert stored["config"]["rendezvous_v0"]["hepn"]["n_timesteps"] == 4 * ROLLOUT
    assert main(["eval", "--model", str(run / "model.zip"), "--episodes", "1", "--safe"]) == 0


# ---------------------------------------------------------------------- 6. atomic files
def _replaced(path: Path, write) -> bool:
    """Whether ``write()`` replaced ``path`` by a new file (rename) rather than rewriting it in place."""
    with path.open("rb") as old:
        before = old.read()
        write()
        old.seek(0)
        return old.read() == before and os.stat(path).st_ino != os.fstat(old.fileno()).st_ino


def test_files_are_replaced_atomically(finished_run, tmp_path):
    run = _copy(finished_run, tmp_path)
    config = _run_config(n_timesteps=3 * ROLLOUT)
    assert _replaced(run / "config.yml", lambda: write_config(run, _run_config(n_timesteps=5), 0))
    assert _replaced(run / "returns.csv", lambda: TeamReturnLogger.truncate(run / "returns.csv", ROLLOUT))
    model = resume_model(run / "checkpoints", config, seed=0)
    model.num_timesteps = ROLLOUT
    manifest, ckpt = run / "checkpoints" / MANIFEST, run / "checkpoints" / f"ckpt_{ROLLOUT}.zip"
    # the same update boundary, saved already: kept as it is
    assert not _replaced(ckpt, lambda: save_checkpoint(model, run / "checkpoints"))
    ckpt.write_bytes(b"damaged")
    replaced: list[bool] = []
    assert _replaced(manifest, lambda: replaced.append(_replaced(ckpt, lambda: save_checkpoint(model, ckpt.parent))))
    assert replaced == [True] and _manifest(run)[ckpt.name] == sha256(ckpt)
    assert not list(run.rglob(".tmp_*"))

    # what a killed writer left is removed by the next training, under the lock
    (run / ".tmp_123_config.yml").write_text("half")
    (run / "checkpoints" / ".tmp_123_ckpt_9.zip").write_bytes(b"half")
    _train(tmp_path / "runs", config=config, resume=True)
    assert not list(run.rglob(".tmp_*"))

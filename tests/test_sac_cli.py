"""HEPNSAC through the harness, end to end on tiny budgets: ``train -> eval -> eval --safe -> export``
with the ONNX actor's commands checked against the policy, the run directory (checkpoints with the
replay buffer, identity), a killed run and an interrupted one resumed, and bad SAC config values
refused in one line that names the key."""

from __future__ import annotations

import copy
import csv
import io
import json
import math
import os
import re
import signal
import time
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
import pytest
import torch as th
import yaml
from torch.optim.optimizer import register_optimizer_step_pre_hook

from sb3_hepn import make_vec_env
from sb3_hepn.deploy import Controller
from sb3_hepn.run.cli import main
from sb3_hepn.run.config import MAX_MESSAGE_CHARS, ConfigError, RunConfig, validate_section
from sb3_hepn.run.models import build_model, load_model, with_policy_of
from sb3_hepn.run.run_files import MANIFEST, read_identity, run_directory
from sb3_hepn.run.schema import SAC_FIELDS
from sb3_hepn.run.training import TrainingInterrupted, train
from sb3_hepn.sac import HEPNSAC
from tests.test_cli import _start_training

#: a tiny HEPNSAC run: 2 copies x 3 agents = 6 rows per env step, updates every 2 env steps (12 rows)
#: once 48 rows are in the buffer
TINY_SAC: dict[str, Any] = {
    "n_timesteps": 192,
    "n_envs": 2,
    "env_kwargs": {"n_agents": 3, "max_cycles": 16},
    "policy_kwargs": {"hidden_dim": 16, "message_dim": 8, "n_clusters": 2},
    "buffer_size": 2000,
    "learning_starts": 48,
    "batch_size": 8,
    "train_freq": 2,
    "learning_rate": 1e-3,
}
ROWS = TINY_SAC["n_envs"] * TINY_SAC["env_kwargs"]["n_agents"]
UPDATE = ROWS * TINY_SAC["train_freq"]


def _updates(rows: int) -> int:
    """Gradient steps after ``rows`` agent-steps: SB3 updates after each collection once past learning_starts."""
    return sum(1 for k in range(UPDATE, rows + 1, UPDATE) if k > TINY_SAC["learning_starts"])


def _config_file(tmp_path: Path, algo: str = "hepn-sac", **changes: Any) -> Path:
    section = {**copy.deepcopy(TINY_SAC), **changes}
    path = tmp_path / f"{algo}.yml"
    path.write_text(yaml.safe_dump({"rendezvous_v0": {algo: section}}))
    return path


def _run_config(**changes: Any) -> RunConfig:
    return validate_section({**copy.deepcopy(TINY_SAC), **changes}, "rendezvous", "hepn-sac", "test")


def _train_args(config: Path, runs: Path, algo: str = "hepn-sac") -> list[str]:
    return ["train", "--task", "rendezvous", "--algo", algo, "--config", str(config), "--runs", str(runs)]


def _steps(run: Path) -> list[int]:
    with (run / "returns.csv").open(newline="") as file:
        return [int(row["agent_steps"]) for row in csv.DictReader(file)]


def _replay(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {name: data[name] for name in data.files}


def _tensors(obj: Any) -> list[th.Tensor]:
    if isinstance(obj, th.Tensor):
        return [obj]
    if isinstance(obj, dict):
        return [t for key in sorted(obj, key=str) for t in _tensors(obj[key])]
    if isinstance(obj, (list, tuple)):
        return [t for value in obj for t in _tensors(value)]
    return []


def _state(model: HEPNSAC) -> list[th.Tensor]:
    """Every tensor a SAC checkpoint holds: the policy, the three optimizers and log(ent_coef)."""
    optimizers = [model.actor.optimizer, model.critic.optimizer, model.ent_coef_optimizer]
    return _tensors([model.policy.state_dict(), *[o.state_dict() for o in optimizers], model.log_ent_coef])


def _real_rows(n_agents: int, seed: int) -> np.ndarray:
    """Full rows (local and global part) of the task from resets and random commands."""
    venv = make_vec_env("rendezvous", 2, dict(TINY_SAC["env_kwargs"], n_agents=n_agents), seed=seed)
    rng, rows = np.random.default_rng(seed), [venv.reset()]
    for _ in range(5):
        rows.append(venv.step(rng.uniform(-1, 1, (venv.num_envs, 2)).astype(np.float32))[0])
    return np.concatenate(rows).astype(np.float32)


# ---------------------------------------------------------------------- train, eval, export
def test_train_eval_safe_eval_export_and_the_onnx_commands(tmp_path, capsys) -> None:
    runs = tmp_path / "runs"
    config = _config_file(tmp_path)
    assert main([*_train_args(config, runs), "--no-progress", "--checkpoint-every", "96"]) == 0
    run = run_directory(runs, "rendezvous", "hepn-sac", 0)
    for name in ("config.yml", "model.zip", "returns.csv", "learning_curve.png"):
        assert (run / name).is_file(), name
    assert list((run / "tb").rglob("events.out.tfevents.*"))
    ckpts = run / "checkpoints"
    # checkpoints at update boundaries; only the newest keeps its replay buffer, all in the manifest
    assert sorted(p.name for p in ckpts.glob("ckpt_*.zip")) == ["ckpt_192.zip", "ckpt_96.zip"]
    assert [p.name for p in ckpts.glob("*.npz")] == ["ckpt_192.replay.npz"]
    assert set(json.loads((ckpts / MANIFEST).read_text())) == {"ckpt_96.zip", "ckpt_192.zip", "ckpt_192.replay.npz"}
    replay = _replay(ckpts / "ckpt_192.replay.npz")
    assert int(replay["pos"]) == 192 // ROWS and not replay["full"] and replay["observations"].shape[:2] == (32, ROWS)
    assert np.abs(replay["actions"]).max() <= 1.0 and (np.linalg.norm(replay["actions"], axis=-1) <= 1 + 1e-6).all()
    # two team episodes (copies) end every 16 env steps (96 agent-steps)
    assert _steps(run) == [96, 96, 192, 192]
    identity = read_identity(run / "model.zip")
    assert (identity["task"], identity["algo"], identity["policy"]) == ("rendezvous", "hepn-sac", "HEPNPolicy")

    trusted, run_config = load_model(run / "model.zip")
    assert isinstance(trusted, HEPNSAC) and run_config["algo"] == "hepn-sac"
    assert trusted.num_timesteps == 192 and trusted._n_updates == _updates(192)
    assert trusted.policy.network == "hepn" and trusted.policy.q_form == "graph" and trusted.log_ent_coef.item() != 0
    safe, _ = load_model(run / "model.zip", safe=True)  # rebuilt from config.yml, tensors only
    assert all(th.equal(a, b) for a, b in zip(_state(safe), _state(trusted), strict=True))

    model_path = str(run / "model.zip")
    assert main(["eval", "--model", model_path, "--episodes", "2"]) == 0
    assert main(["eval", "--model", model_path, "--episodes", "2", "--safe", "--out", str(tmp_path / "s.json")]) == 0
    plain, checked = json.loads((run / "eval.json").read_text()), json.loads((tmp_path / "s.json").read_text())
    assert plain.pop("safe") is False and checked.pop("safe") is True and plain == checked
    assert plain["algo"] == "hepn-sac" and math.isfinite(plain["team_return_mean"])
    # a graph policy's weights act on another team size
    assert main(["eval", "--model", model_path, "--episodes", "1", "--env-kwargs", "n_agents:5"]) == 0
    assert json.loads((run / "eval_n_agents5.json").read_text())["env_kwargs"]["n_agents"] == 5

    onnx_path = tmp_path / "actor.onnx"
    capsys.readouterr()
    assert main(["export", "--model", model_path, "--onnx", str(onnx_path)]) == 0
    assert "onnxruntime matches torch on real rows" in capsys.readouterr().out
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    meta = session.get_modelmeta().custom_metadata_map
    assert meta["sb3_hepn.action_squash"] == "radial_tanh" and meta["sb3_hepn.policy"] == "HEPNSACPolicy"
    assert meta["sb3_hepn.method"] == "hepn-sac" and meta["sb3_hepn.task"] == "rendezvous"
    log_std = trusted.actor.clamped_log_std().item() + math.log(trusted.policy.action_radius)
    assert json.loads(meta["sb3_hepn.log_std"]) == pytest.approx([log_std])
    rows = _real_rows(3, seed=4)
    commands = session.run(["action"], {"observation": rows[:, : trusted.policy.layout.actor.size]})[0]
    expected, _ = trusted.predict(rows, deterministic=True)
    np.testing.assert_allclose(commands, expected, rtol=0, atol=1e-5)
    assert np.std(expected) > 1e-3  # not a comparison of zeros

    # the robot-side Controller loads the SAC run (unpickled or rebuilt from config.yml), and its
    # commands are those of the exported actor
    plain, rebuilt = Controller.from_model(model_path), Controller.from_model(model_path, safe=True)
    from_onnx = Controller.from_onnx(onnx_path)
    rng = np.random.default_rng(7)
    for _ in range(10):
        state = {"agent_positions": rng.uniform(-2, 2, (3, 2)), "agent_velocities": rng.uniform(-1, 1, (3, 2))}
        command = plain.act(**state)
        np.testing.assert_array_equal(command, rebuilt.act(**state))
        np.testing.assert_allclose(command, from_onnx.act(**state), rtol=0, atol=1e-5)


# ---------------------------------------------------------------------- resume
def test_kill_9_mid_run_then_resume(tmp_path) -> None:
    """A SIGKILLed run (stale lock, half-written files) resumes from its newest checkpoint with that
    checkpoint's replay buffer, and ends with every episode once."""
    n = 480
    config = _config_file(tmp_path, n_timesteps=n)
    args = [*_train_args(config, tmp_path / "runs"), "--checkpoint-every", "96", "--no-progress"]
    proc = _start_training(args)
    run = run_directory(tmp_path / "runs", "rendezvous", "hepn-sac", 0)
    ckpts, deadline = run / "checkpoints", time.time() + 240
    try:
        while time.time() < deadline and len(list(ckpts.glob("ckpt_*.zip"))) < 2:
            time.sleep(0.02)
    finally:
        proc.kill()
        proc.wait()
    saved = sorted(int(p.name.split("_")[1].split(".")[0]) for p in ckpts.glob("ckpt_*.zip"))
    assert saved and saved[-1] < n, "the run should have been killed mid-way"
    newest = saved[-1]
    buffer_at_kill = _replay(ckpts / f"ckpt_{newest}.replay.npz")  # the newest checkpoint kept its buffer
    assert int(buffer_at_kill["pos"]) == newest // ROWS

    assert main([*args, "--resume"]) == 0
    final, _ = load_model(run / "model.zip")
    assert final.num_timesteps == n and final._n_updates == _updates(n)  # the updates of an uninterrupted run
    steps = _steps(run)
    assert steps == sorted(steps) and steps[-1] == n and len(steps) == len(set(steps)) * 2  # each episode once
    # the resumed run sampled from the transitions collected before the kill: they are its buffer's first steps
    replay = _replay(ckpts / f"ckpt_{n}.replay.npz")
    for name in ("observations", "actions", "rewards", "next_observations", "dones"):
        np.testing.assert_array_equal(replay[name][: newest // ROWS], buffer_at_kill[name])
    assert not list(run.rglob(".tmp_*")) and [p.name for p in ckpts.glob("*.npz")] == [f"ckpt_{n}.replay.npz"]


def test_an_interrupt_saves_at_the_boundary_bit_for_bit_and_resume_completes(tmp_path, capsys) -> None:
    """SIGINT in the middle of a gradient step: the checkpoint at the next boundary (the policy, its
    three optimizers, the entropy coefficient and the replay buffer) is bit for bit an uninterrupted
    run's of that many steps, and the resumed run does the updates of an uninterrupted one."""
    n, stop_at = 192, 8  # the third optimizer step of the third gradient step (3 optimizers per step)
    count = [0]

    def hook(optimizer: th.optim.Optimizer, args: Any, kwargs: Any) -> None:
        count[0] += 1
        if count[0] == stop_at:
            os.kill(os.getpid(), signal.SIGINT)

    handle = register_optimizer_step_pre_hook(hook)
    try:
        with pytest.raises(TrainingInterrupted) as info:
            train(_run_config(n_timesteps=n), runs_root=tmp_path / "runs", checkpoint_every=10 * n, progress_bar=False)
    finally:
        handle.remove()
    assert "interrupted: saved" in capsys.readouterr().out
    checkpoint = info.value.checkpoint
    steps = int(checkpoint.stem.split("_")[1])
    interrupted = HEPNSAC.load(checkpoint)
    assert interrupted.num_timesteps == steps < n and interrupted._n_updates == _updates(steps) == 3

    reference_run = train(_run_config(n_timesteps=steps), runs_root=tmp_path / "reference", progress_bar=False)
    reference = HEPNSAC.load(reference_run / "model.zip")
    assert all(th.equal(a, b) for a, b in zip(_state(interrupted), _state(reference), strict=True))
    saved, expected = (
        _replay(checkpoint.with_name(checkpoint.stem + ".replay.npz")),
        _replay(reference_run / "checkpoints" / f"ckpt_{steps}.replay.npz"),
    )
    assert saved.keys() == expected.keys() and all(np.array_equal(saved[k], expected[k]) for k in saved)

    run = train(_run_config(n_timesteps=n), runs_root=tmp_path / "runs", resume=True, progress_bar=False)
    final = HEPNSAC.load(run / "model.zip")
    assert final.num_timesteps == n and final._n_updates == _updates(n)


# ---------------------------------------------------------------------- bad values
#: values of the wrong type for every numeric field, and the extra ones of each kind
WRONG = ["five", "[1]", "true", "{a: 1}", "nan", ".inf", "1e999", "null"]
EXTRA = {
    "int": ["2.5"],
    "count": ["2.5"],
    "float": [],
    "schedule": ["lin_x", "lin_nan"],
    "auto": ["Auto", "auto_", "auto_0", "auto_-1", "auto_nan", "[auto]", "auto 1"],
}


def _bad_values(key: str) -> list[str]:
    """Values the SAC field ``key`` refuses, by construction: wrong types, non-finite numbers, the
    numbers just outside its range (not one of its extra integers), and its kind's own."""
    field = SAC_FIELDS[key]
    below = field.low if field.open_low else field.low - 1
    below = below - 1 if below in field.also else below
    return [*WRONG, *EXTRA[field.kind], repr(below), repr(field.high * 2 + 1)]


def _one_line_refusal(capsys, args: list[str], runs: Path) -> str:
    code = main(args)
    out, err = capsys.readouterr()
    assert code == 2 and err.startswith("error: ") and err.count("\n") == 1, (code, err)
    assert len(err) - 1 <= len("error: ") + MAX_MESSAGE_CHARS and "Traceback" not in out + err
    assert not runs.exists() or not any(runs.iterdir())
    return err[len("error: ") : -1]


def test_bad_sac_values_are_refused_in_one_line_naming_the_key(tmp_path, capsys) -> None:
    rng = np.random.default_rng(0)
    keys = list(SAC_FIELDS)
    assert all(SAC_FIELDS[key].kind in EXTRA for key in keys)
    for case in range(40):
        key = keys[int(rng.integers(len(keys)))]
        options = _bad_values(key)
        text = options[int(rng.integers(len(options)))]
        runs = tmp_path / f"runs{case}"
        if case % 2:  # on the command line, over the shipped config
            args = ["train", "--task", "rendezvous", "--algo", "hepn-sac", "-f", str(runs), "--hyperparams"]
            message = _one_line_refusal(capsys, [*args, f"{key}:{text}"], runs)
            assert message.startswith(f"--hyperparams {key}: expected"), message
        else:  # in a file
            path = tmp_path / f"bad{case}.yml"
            kept = {k: v for k, v in TINY_SAC.items() if k != key}
            section = yaml.safe_dump(kept, default_flow_style=True, width=math.inf).strip()
            path.write_text(f"rendezvous_v0:\n  hepn-sac: {section[:-1]}, {key}: {text}}}\n")
            message = _one_line_refusal(capsys, _train_args(path, runs), runs)
            assert message.startswith(f"{path}: rendezvous_v0.hepn-sac.{key}: expected"), message

    runs = tmp_path / "runs_other"
    cases = [  # (algo, --hyperparams, what the message says)
        ("hepn-sac", "n_steps:64", "--hyperparams: unknown key 'n_steps' (a key of HEPNPPO, not of HEPNSAC)"),
        ("hepn", "buffer_size:1000", "--hyperparams: unknown key 'buffer_size' (a key of HEPNSAC, not of HEPNPPO)"),
        ("hepn", "ent_coef:auto", "--hyperparams ent_coef: expected a number in [0, 1000], got str 'auto'"),
        ("hepn-sac", "buffer_size:!!float 1e8", "--hyperparams buffer_size: the replay buffer would hold 64.0 GB"),
        ("egnn-sac", "policy_kwargs:{q_form: norm}", "--hyperparams policy_kwargs.q_form: fixed to 'graph'"),
        ("hepn-sac", "policy_kwargs:{network: egnn}", "--hyperparams policy_kwargs.network: fixed to 'hepn'"),
        ("mlp-sac", "policy_kwargs:{net_arch: {pi: [8], vf: [8]}}", "exactly the keys pi and qf"),
        ("hepn-sac", "policy_kwargs:{n_critics: 0}", "--hyperparams policy_kwargs.n_critics: expected an integer"),
    ]
    for algo, override, expected in cases:
        args = ["train", "--task", "rendezvous", "--algo", algo, "-f", str(runs), "--hyperparams", override]
        assert expected in _one_line_refusal(capsys, args, runs)
    for preset, ok in (("table1", False), ("reward_only", True)):  # table1 is the PPO trainer's
        args = ["train", "--task", "rendezvous", "--algo", "mlp-sac", "-f", str(runs), "--preset", preset]
        if ok:  # nothing to undo for an off-policy method: the run trains as the shipped config says
            small = ["--hyperparams", "learning_starts:12", "buffer_size:500", "batch_size:4", "-n", "48"]
            assert main([*args, *small, "--no-progress"]) == 0
            capsys.readouterr()
        else:
            message = _one_line_refusal(capsys, args, runs)
            assert message.startswith("--preset table1: ") and "mlp-sac trains with HEPNSAC" in message


class _Payload:
    """Pickles to code that creates ``marker`` when unpickled."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, ...]:
        return open, (str(self.marker), "w")


def _with_member(path: Path, name: str, data: bytes) -> Path:
    """A copy of the zip ``path`` (in its folder, as ``other.zip``) with member ``name`` replaced by ``data``."""
    other = path.with_name("other.zip")
    with zipfile.ZipFile(path) as source, zipfile.ZipFile(other, "w") as target:
        for info in source.infolist():
            target.writestr(info, data if info.filename == name else source.read(info))
    return other


def test_untrusted_replay_buffers_and_entropy_coefficients_are_refused(tmp_path, capsys) -> None:
    """Safe loading reads SAC's ``pytorch_variables.pth`` (the learned entropy coefficient) as
    tensors only, of the model's shape; a replay buffer the run did not write (its sha256 differs
    from the manifest's) is refused in one line, and one removed resumes with an empty buffer, said
    in one printed line."""
    config = _run_config(n_timesteps=96)
    run = train(config, runs_root=tmp_path / "runs", progress_bar=False)
    marker = tmp_path / "pwned"
    for variables, message in (
        ({"log_ent_coef": _Payload(marker)}, "not a tensors-only torch file"),
        ({"log_ent_coef": th.zeros(3)}, "log_ent_coef is (3,) torch.float32, the model's is (1,) torch.float32"),
        ({"ent_coef_tensor": th.zeros(())}, "expected the tensors ['log_ent_coef'], got ['ent_coef_tensor']"),
    ):
        member = io.BytesIO()
        th.save(variables, member)
        other = _with_member(run / "model.zip", "pytorch_variables.pth", member.getvalue())
        with pytest.raises(ConfigError, match=re.escape(message)) as info:
            load_model(other, safe=True)
        assert "\n" not in str(info.value) and str(other) in str(info.value)
    assert not marker.exists()
    other.unlink()
    replay = run / "checkpoints" / "ckpt_96.replay.npz"
    data = _replay(replay)
    data["rewards"] = data["rewards"] + 1.0
    with replay.open("wb") as file:
        np.savez(file, **data)
    args = ["train", "--task", "rendezvous", "--algo", "hepn-sac", "--config", str(_config_file(tmp_path))]
    message = _one_line_refusal(capsys, [*args, "--runs", str(tmp_path / "runs"), "--resume", "-n", "144"], Path("-"))
    assert message.startswith(f"{replay}: not a replay buffer this run wrote"), message
    replay.unlink()
    train(_run_config(n_timesteps=144), runs_root=tmp_path / "runs", resume=True, progress_bar=False)
    assert "has no saved replay buffer (ckpt_96.replay.npz): it starts empty" in capsys.readouterr().out
    with zipfile.ZipFile(run / "model.zip") as archive:  # the model zip holds no buffer: SB3's members only
        assert not any(name.endswith(".npz") or "replay" in name for name in archive.namelist())


def test_only_the_graph_sac_methods_act_on_another_team_size() -> None:
    """``eval --env-kwargs n_agents:...`` moves the weights whole (:func:`with_policy_of`): a graph
    SAC policy's (actor and Q critics) fit any N, the MLP's are refused in one line."""
    for algo in ("hepn-sac-norm", "mlp-sac"):  # the norm critic and the action-graph one: ALGOS.is_graph
        tiny = {k: v for k, v in TINY_SAC.items() if algo != "mlp-sac" or k != "policy_kwargs"}
        three = validate_section(copy.deepcopy(tiny), "rendezvous", algo, "test")
        five = validate_section({**copy.deepcopy(tiny), "env_kwargs": {"n_agents": 5}}, "rendezvous", algo, "test")
        model = build_model(three, seed=0)
        if algo == "mlp-sac":
            with pytest.raises(ConfigError, match="only the graph methods .*hepn-sac-norm, hepn-sac") as info:
                with_policy_of(model, five, seed=0)
            assert "\n" not in str(info.value)
            continue
        other = with_policy_of(model, five, seed=0)
        assert other.policy.team_size == 5 and other.replay_buffer.team_size == 5
        mine, theirs = model.policy.state_dict(), other.policy.state_dict()
        assert mine.keys() == theirs.keys() and all(th.equal(mine[k], theirs[k]) for k in mine)
        actions, _ = other.predict(other.env.reset(), deterministic=True)
        assert actions.shape == (TINY_SAC["n_envs"] * 5, 2) and np.isfinite(actions).all()

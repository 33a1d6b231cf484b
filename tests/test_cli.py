"""End to end: the commands a user runs, on a tiny budget."""

import inspect
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from sb3_hepn import HEPNPPO
from sb3_hepn.run.cli import main

ROOT = Path(__file__).resolve().parents[1]
TINY = {
    "n_timesteps": 384,
    "policy": "HEPNPolicy",
    "n_envs": 2,
    "env_kwargs": {"n_agents": 3, "max_cycles": 32},
    "policy_kwargs": {"hidden_dim": 16, "message_dim": 8, "n_clusters": 2},
    "n_steps": 32,
    "n_epochs": 2,
    "learning_rate": "lin_5e-4",
}


def _config(tmp_path, task="rendezvous", algo="hepn", **changes):
    section = {**TINY, **changes}
    section = {k: v for k, v in section.items() if v is not None}
    path = tmp_path / f"{task}.yml"
    path.write_text(yaml.safe_dump({f"{task}_v0": {algo: section}}))
    return path


def _start_training(args: list[str]) -> subprocess.Popen:
    """``python -m sb3_hepn <args>`` in the background, its output discarded (a run to kill)."""
    return subprocess.Popen(
        [sys.executable, "-m", "sb3_hepn", *args],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )


def _cli(*args, cwd=ROOT, timeout=300, env=None):
    return subprocess.run(
        [sys.executable, "-m", "sb3_hepn", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})},
    )


def test_train_eval_safe_eval_and_load(tmp_path):
    config = _config(tmp_path)
    runs = str(tmp_path / "runs")
    assert main(["train", "--task", "rendezvous", "--config", str(config), "--runs", runs, "--no-progress"]) == 0
    run = tmp_path / "runs" / "rendezvous" / "hepn_seed0"
    for name in ("config.yml", "model.zip", "returns.csv", "learning_curve.png"):
        assert (run / name).is_file(), name
    assert list((run / "checkpoints").glob("ckpt_*.zip")) and list((run / "tb").rglob("events.out.tfevents.*"))
    rows = (run / "returns.csv").read_text().splitlines()
    assert rows[0] == "agent_steps,env_steps,team_return,length,wall_seconds" and len(rows) == 1 + 384 // (3 * 32)
    table = np.array([[float(x) for x in row.split(",")] for row in rows[1:]])
    assert np.all(np.diff(table[:, 4]) >= 0) and table[-1, 4] > 0  # wall-clock seconds, growing
    np.testing.assert_array_equal(table[:, 1], table[:, 0] // 3)  # env steps = agent-steps / agents

    # the documented call: SB3's load on our class
    model = HEPNPPO.load(run / "model.zip")
    assert model.num_timesteps == 384 and model.policy.hidden_dim == 16

    assert main(["eval", "--model", str(run / "model.zip"), "--episodes", "2", "--gif", str(tmp_path / "r.gif")]) == 0
    summary = json.loads((run / "eval.json").read_text())
    assert summary["episodes"] == 2 and summary["team_return_mean"] < 0
    assert "final_mean_pairwise_distance_mean" in summary and (tmp_path / "r.gif").stat().st_size > 1000
    zip_path = str(run / "model.zip")
    assert main(["eval", "--model", zip_path, "--episodes", "2", "--safe", "--out", str(tmp_path / "s.json")]) == 0
    safe = json.loads((tmp_path / "s.json").read_text())
    assert safe["team_return_mean"] == summary["team_return_mean"]  # same weights, same episodes
    stochastic = ["--episodes", "2", "--stochastic", "--out", str(tmp_path / "st.json")]
    assert main(["eval", "--model", zip_path, *stochastic]) == 0
    assert json.loads((tmp_path / "st.json").read_text())["team_return_mean"] != summary["team_return_mean"]

    assert main(["export", "--model", str(run / "model.zip"), "--onnx", str(tmp_path / "actor.onnx")]) == 0
    import onnxruntime

    session = onnxruntime.InferenceSession(str(tmp_path / "actor.onnx"))
    obs = np.random.default_rng(0).normal(size=(5, model.policy.layout.actor.size)).astype(np.float32)
    obs[:, 4 :: model.policy.layout.actor.slot_dim] = 1.0  # every slot present
    (onnx_action,) = session.run(None, {"observation": obs})
    import torch

    with torch.no_grad():
        np.testing.assert_allclose(onnx_action, model.policy.actor(torch.as_tensor(obs)).numpy(), atol=1e-5)


@pytest.mark.parametrize(
    "task,metrics",
    [
        ("pursuit", ["capture_rate", "min_prey_distance_mean", "final_prey_distance_mean"]),
        ("resource_collection", ["final_balance_mean", "collisions_mean"]),
    ],
)
def test_mlp_train_and_task_metrics(tmp_path, task, metrics):
    config = _config(tmp_path, task=task, algo="mlp", policy="MlpPolicy", policy_kwargs={"net_arch": [32]})
    args = ["--config", str(config), "--runs", str(tmp_path / "runs"), "--no-progress"]
    assert main(["train", "--task", task, "--algo", "mlp", *args]) == 0
    model_path = tmp_path / "runs" / task / "mlp_seed0" / "model.zip"
    assert main(["eval", "--model", str(model_path), "--episodes", "2"]) == 0
    summary = json.loads((model_path.parent / "eval.json").read_text())
    assert all(key in summary for key in metrics)


def test_kill_mid_run_then_resume(tmp_path):
    config = _config(tmp_path, n_timesteps=1920)
    args = ["train", "--task", "rendezvous", "--config", str(config), "--runs", str(tmp_path / "runs")]
    proc = _start_training([*args, "--checkpoint-every", "192", "--no-progress"])
    ckpts = tmp_path / "runs" / "rendezvous" / "hepn_seed0" / "checkpoints"
    deadline = time.time() + 240
    while time.time() < deadline and len(list(ckpts.glob("ckpt_*.zip"))) < 2:
        time.sleep(0.2)
    proc.kill()  # SIGKILL: no chance to clean up
    proc.wait()
    saved = sorted(int(p.stem.split("_")[1]) for p in ckpts.glob("ckpt_*.zip"))
    assert saved and saved[-1] < 1920, "the run should have been killed mid-way"
    before = HEPNPPO.load(ckpts / f"ckpt_{saved[-1]}.zip")

    result = _cli(*args, "--resume")
    assert result.returncode == 0, result.stderr
    final = HEPNPPO.load(ckpts.parent / "model.zip")
    assert final.num_timesteps == 1920
    # the schedules continued from where the checkpoint was, not from the start
    assert final._current_progress_remaining < before._current_progress_remaining
    steps = [int(r.split(",")[0]) for r in (ckpts.parent / "returns.csv").read_text().splitlines()[1:]]
    assert steps == sorted(steps) and steps[-1] == 1920
    assert before.policy.value_norm.running_mean.item() != 0.0  # ValueNorm statistics were in the checkpoint


def test_ctrl_c_saves_a_checkpoint(tmp_path):
    config = _config(tmp_path, n_timesteps=10**6)
    args = ["train", "--task", "rendezvous", "--config", str(config), "--runs", str(tmp_path / "runs"), "--no-progress"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "sb3_hepn", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    csv_path = tmp_path / "runs" / "rendezvous" / "hepn_seed0" / "returns.csv"
    deadline = time.time() + 240
    while time.time() < deadline and (not csv_path.exists() or len(csv_path.read_text().splitlines()) < 3):
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130
    assert "interrupted: saved" in out
    ckpts = list(csv_path.parent.glob("checkpoints/ckpt_*.zip"))
    assert len(ckpts) == 1 and HEPNPPO.load(ckpts[0]).num_timesteps > 0


BAD_CONFIGS = [
    ("unknown key", {"n_epochz": 3}, "unknown key 'n_epochz'"),
    ("wrong type", {"n_epochs": "five"}, "n_epochs: expected an integer"),
    ("bool for int", {"n_steps": True}, "n_steps: expected an integer"),
    ("bad schedule", {"learning_rate": "lin_fast"}, "bad schedule 'lin_fast'"),
    ("negative schedule", {"learning_rate": "lin_-1"}, "learning_rate"),
    ("schedule type", {"clip_range": [0.2]}, "clip_range: expected a number"),
    ("missing n_timesteps", {"n_timesteps": None}, "missing required key 'n_timesteps'"),
    ("bad n_timesteps", {"n_timesteps": 0}, "n_timesteps"),
    ("unknown policy", {"policy": "CnnPolicy"}, "policy: unknown policy 'CnnPolicy'"),
    ("bad n_envs", {"n_envs": 0}, "n_envs"),
    ("env_kwargs not a mapping", {"env_kwargs": [1, 2]}, "env_kwargs: expected a mapping"),
    ("unknown env kwarg", {"env_kwargs": {"n_agentz": 3}}, "env_kwargs: unknown key 'n_agentz'"),
    ("bad env value", {"env_kwargs": {"n_agents": 0}}, "n_agents must be"),
    ("unknown policy kwarg", {"policy_kwargs": {"hiden_dim": 3}}, "policy_kwargs: unknown key 'hiden_dim'"),
    ("policy kwarg type", {"policy_kwargs": {"hidden_dim": "big"}}, "policy_kwargs.hidden_dim: expected an integer"),
    ("layout in config", {"policy_kwargs": {"layout": 1}}, "policy_kwargs: unknown key 'layout'"),
    ("normalize", {"normalize": True}, "normalize"),
    ("reserved key", {"seed": 3}, "unknown key 'seed'"),
]


@pytest.mark.parametrize("name,change,message", BAD_CONFIGS, ids=[c[0] for c in BAD_CONFIGS])
def test_malformed_config_is_one_line_exit_2(tmp_path, capsys, name, change, message):
    config = _config(tmp_path, **change)
    code = main(["train", "--task", "rendezvous", "--config", str(config), "--runs", str(tmp_path / "runs")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and message in err and str(config) in err, err


@pytest.mark.parametrize(
    "text,args,message",
    [
        ("rendezvous_v0: {hepn: {n_timesteps: 10}}", ["--task", "soccer"], "unknown task 'soccer'"),
        ("rendezvous_v0: {hepn: {n_timesteps: 10}}", ["--task", "rendezvous", "--algo", "dqn"], "unknown algo 'dqn'"),
        ("rendezvous_v0: {hepn: [1, 2", ["--task", "rendezvous"], "not valid yaml"),
        ("- 1\n- 2\n", ["--task", "rendezvous"], "expected a mapping"),
        ("pursuit_v0: {hepn: {n_timesteps: 10}}", ["--task", "rendezvous"], "no section for 'rendezvous_v0'"),
        ("rendezvous_v1: {hepn: {n_timesteps: 10}}", ["--task", "rendezvous"], "unknown env id 'rendezvous_v1'"),
        ("rendezvous_v0: {hepn: {n_timesteps: 10}, sac: {}}", ["--task", "rendezvous"], "unknown algo section 'sac'"),
        ("rendezvous_v0: {mlp: {n_timesteps: 10}}", ["--task", "rendezvous"], "no mapping for algo 'hepn'"),
        ("rendezvous_v0: {defaults: [1], hepn: {}}", ["--task", "rendezvous"], "defaults: expected a mapping"),
        (
            "rendezvous_v0: {defaults: {n_epochz: 1}, hepn: {n_timesteps: 10}}",
            ["--task", "rendezvous"],
            "unknown key 'n_epochz'",
        ),
    ],
)
def test_malformed_files_and_names(tmp_path, capsys, text, args, message):
    path = tmp_path / "c.yml"
    path.write_text(text)
    assert main(["train", *args, "--config", str(path), "--runs", str(tmp_path / "runs")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err


def test_rl_zoo_names_and_overrides(tmp_path):
    config = _config(tmp_path)
    args = [
        "train",
        "--env",
        "rendezvous_v0",
        "--config",
        str(config),
        "-n",
        "192",
        "-f",
        str(tmp_path / "logs"),
        "--hyperparams",
        "n_epochs:1",
        "policy_kwargs:{hidden_dim: 8, message_dim: 4}",
        "learning_rate:lin_1e-3",
        "--env-kwargs",
        "n_agents:2",
        "visual_range:1.5",
        "--no-progress",
    ]
    assert main(args) == 0
    run = yaml.safe_load((tmp_path / "logs" / "rendezvous" / "hepn_seed0" / "config.yml").read_text())
    section = run["config"]["rendezvous_v0"]["hepn"]
    assert section["n_timesteps"] == 192 and section["n_epochs"] == 1 and section["learning_rate"] == "lin_0.001"
    assert section["policy_kwargs"] == {**TINY["policy_kwargs"], "hidden_dim": 8, "message_dim": 4}
    assert run["env_kwargs"] == {**TINY["env_kwargs"], "n_agents": 2, "visual_range": 1.5}


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--hyperparams", "n_epochz:1"], "unknown key 'n_epochz'"),
        (["--hyperparams", "n_epochs"], "expected key:value"),
        (["--hyperparams", "n_epochs:1", "n_epochs:2"], "given twice"),
        (["--hyperparams", "n_epochs:[1"], "not valid yaml"),
        (["--hyperparams", "n_epochs:many"], "n_epochs: expected an integer"),
        (["--env-kwargs", "n_agentz:3"], "unknown key 'n_agentz'"),
    ],
)
def test_bad_overrides_are_one_line_exit_2(tmp_path, capsys, extra, message):
    args = ["train", "--task", "rendezvous", "--config", str(_config(tmp_path)), "--runs", str(tmp_path), *extra]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err


def test_tensorboard_log_and_the_learning_curve(tmp_path):
    from sb3_hepn.run.training import plot_learning_curve, smoothing_window

    tb = tmp_path / "board"
    args = [
        "train",
        "--task",
        "rendezvous",
        "--config",
        str(_config(tmp_path)),
        "-f",
        str(tmp_path / "runs"),
        "--tensorboard-log",
        str(tb),
        "--no-progress",
    ]
    assert main(args) == 0
    run = tmp_path / "runs" / "rendezvous" / "hepn_seed0"
    assert list(tb.rglob("events.out.tfevents.*")) and not (run / "tb").exists()
    assert [smoothing_window(n) for n in (0, 1, 5, 100, 400, 10**6)] == [1, 1, 2, 10, 20, 100]
    csv_path = run / "returns.csv"
    plain, scored = tmp_path / "plain.png", tmp_path / "scored.png"
    plot_learning_curve(csv_path, plain, "t")
    plot_learning_curve(csv_path, scored, "t", yardstick=(-10.0, -1000.0))
    from PIL import Image

    a, b = np.asarray(Image.open(plain).convert("L")), np.asarray(Image.open(scored).convert("L"))
    assert a.shape == b.shape and (b[:, -60:] < 128).sum() > (a[:, -60:] < 128).sum()  # the score axis, right


def test_every_option_has_help():
    import argparse

    from sb3_hepn.run.cli import _parser

    parser = _parser()
    subparsers = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, sub in subparsers.choices.items():
        for action in sub._actions:
            assert action.help, f"{name} {action.option_strings} has no help"


def test_defaults_are_shared_and_sections_win(tmp_path):
    from sb3_hepn.run.config import load_config

    path = tmp_path / "c.yml"
    path.write_text(
        yaml.safe_dump(
            {
                "pursuit_v0": {
                    "defaults": {
                        "n_timesteps": 1000,
                        "n_envs": 3,
                        "env_kwargs": {"n_agents": 5, "capture_radius": 0.2},
                        "policy_kwargs": {"log_std_init": -1.0},
                        "n_epochs": 2,
                    },
                    "hepn": {"n_envs": 2, "env_kwargs": {"n_agents": 3}, "policy_kwargs": {"n_clusters": 2}},
                    "mlp": {},
                }
            }
        )
    )
    hepn, mlp = load_config(path, "pursuit", "hepn"), load_config(path, "pursuit", "mlp")
    assert (hepn.n_timesteps, hepn.n_envs, mlp.n_envs) == (1000, 2, 3)
    assert hepn.env_kwargs == {"n_agents": 3, "capture_radius": 0.2} and mlp.env_kwargs["n_agents"] == 5
    assert hepn.policy_kwargs == {"log_std_init": -1.0, "n_clusters": 2} and mlp.policy_kwargs == {"log_std_init": -1.0}
    assert hepn.algo_kwargs == mlp.algo_kwargs == {"n_epochs": 2}


def test_missing_config_file_and_model(tmp_path, capsys):
    assert main(["train", "--task", "rendezvous", "--config", str(tmp_path / "none.yml")]) == 2
    assert "config file not found" in capsys.readouterr().err
    assert main(["eval", "--model", str(tmp_path / "none.zip")]) == 2
    assert "model not found" in capsys.readouterr().err


def test_cli_subprocess_has_no_traceback(tmp_path):
    result = _cli("train", "--task", "rendezvous", "--config", str(_config(tmp_path, n_epochz=1)))
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.strip().startswith("error:") and len(result.stderr.strip().splitlines()) == 1


def test_shipped_configs_are_valid():
    from envs import REGISTRY
    from sb3_hepn.run.algos import ALGOS
    from sb3_hepn.run.config import ConfigError, default_config, load_config
    from sb3_hepn.run.models import build_model

    credited, off_policy = [], []
    for task in REGISTRY:
        for algo in ALGOS:
            config = load_config(default_config(task), task, algo)
            model = build_model(config, seed=0)
            assert config.n_timesteps >= 1e5 and type(model.policy) is ALGOS[algo].policy_class
            if ALGOS[algo].off_policy:  # HEPNSAC: the shared &sac settings, on whole-team replay
                _check_shipped_sac(task, algo, config, model)
                off_policy.append(algo)
                continue
            if algo == "sb3-ppo":  # SB3's own PPO on local rows: its defaults but the rollout
                layout = model.env.layout
                assert layout.critic is None and model.observation_space.shape == (layout.actor.size,)
                assert (model.n_steps, model.batch_size, model.n_epochs, model.learning_rate) == (200, 400, 10, 3e-4)
                # the presets describe HEPNPPO's trainer: reward_only leaves SB3's PPO as it is, table1 is refused
                plain = load_config(default_config(task), task, algo, preset="reward_only")
                assert plain.to_yaml_dict() == config.to_yaml_dict()
                with pytest.raises(ConfigError, match="--preset table1: .*sb3-ppo trains with PPO"):
                    load_config(default_config(task), task, algo, preset="table1")
                continue
            assert model.expert is None  # every shipped section learns from the reward; --preset teacher guides
            if config.reward_credit != "team":  # a credit recipe: its own settings; reward_only undoes them
                assert config.reward_credit == "difference" and model.partition_coef == 0.0
                assert model.policy.mean_radius == 1.0
                credited.append((task, algo))
                config = load_config(default_config(task), task, algo, preset="reward_only")
                model = build_model(config, seed=0)
                assert config.reward_credit == "team" and model.ent_coef == 0.01 and model.policy.log_std.item() == -0.5
                assert model.policy.mean_radius is None
            # Table 1 where a section states nothing else, but four times as many updates (n_steps 50)
            assert (model.n_steps, model.n_epochs, model.batch_size, model.gamma) == (50, 5, None, 0.99)
            assert model.lr_schedule(1.0) == model.critic_lr_schedule(1.0) == 5e-4
            assert load_config(default_config(task), task, algo, preset="table1").algo_kwargs["n_steps"] == 200
            assert model.partition_coef == (0.0 if algo == "hepn-nopart" else 1.0)
            if (task, algo) == ("pursuit", "hepn"):  # the residual hierarchy; reward_only undoes it
                assert config.policy_kwargs == {**ALGOS["hepn-res-vec"].policy_fixed}
                actor = _hepn_network(model)
                assert (actor.partition, actor.readout, actor.cluster_scalars) == ("knn_mincut", "neighbours", False)
                assert actor.hierarchy_gate is not None
                plain = load_config(default_config(task), task, algo, preset="reward_only")
                plain = _hepn_network(build_model(plain, seed=0))
                assert (plain.partition, plain.readout, plain.hierarchy_gate) == ("gaussian", "eq17", None)
    assert credited == [("resource_collection", "hepn")]
    assert off_policy == ["mlp-sac", "egnn-sac", "hepn-sac-norm", "hepn-sac"] * len(REGISTRY)


def _hepn_network(model):
    """The actor's HEPN network of a HEPNPPO model."""
    from sb3_hepn.nn.hepn import HEPN

    (network,) = {m for m in model.policy.modules() if isinstance(m, HEPN) and m.out == "action"}
    return network


def _check_shipped_sac(task, algo, config, model) -> None:
    """A shipped HEPNSAC section: its replay and update settings, whole teams of the task's N, the
    method's own networks and Q form, a replay buffer within memory, and the presets' rule."""
    from sb3_hepn.run.config import MAX_BUFFER_BYTES, ConfigError, default_config, load_config
    from sb3_hepn.sac import HEPNSAC, TeamReplayBuffer

    n = config.env_kwargs["n_agents"]
    assert isinstance(model, HEPNSAC) and config.n_timesteps == 1e5 and "n_steps" not in config.algo_kwargs
    assert (model.buffer_size, model.learning_starts, model.batch_size) == (200_000, 4000, 64)
    assert (model.train_freq.frequency, model.train_freq.unit.value, model.gradient_steps) == (2, "step", 1)
    assert model.learning_rate == 1e-3 and model.lr_schedule(0.5) == 1e-3
    assert model.ent_coef == "auto" and model.log_ent_coef is not None and model.target_entropy == -2.0
    buffer = model.replay_buffer
    assert isinstance(buffer, TeamReplayBuffer) and buffer.team_size == n and buffer.n_copies == config.n_envs
    assert buffer.observations.nbytes + buffer.next_observations.nbytes <= MAX_BUFFER_BYTES
    assert model.policy.team_size == n and model.policy.layout is model.env.layout
    expected = {"hepn-sac": ("hepn", "graph"), "hepn-sac-norm": ("hepn", "norm"), "egnn-sac": ("egnn", "graph")}
    if algo in expected:
        assert (model.policy.network, model.policy.q_form) == expected[algo]
    else:
        assert model.policy.net_arch == [256, 256]
    # learning starts within the first tenth of the budget, and the buffer holds all of it
    assert model.learning_starts <= config.n_timesteps / 10 and model.buffer_size >= config.n_timesteps
    with pytest.raises(ConfigError, match=f"--preset table1: .*{algo} trains with HEPNSAC"):
        load_config(default_config(task), task, algo, preset="table1")
    plain = load_config(default_config(task), task, algo, preset="reward_only")
    assert plain.to_yaml_dict() == config.to_yaml_dict()  # nothing to undo: it learns from the reward alone


def test_bad_arguments_fail_before_any_work(tmp_path, capsys):
    """Seeds, episode counts and output paths are checked before the model is even read (here the
    model file is garbage: a check that came after loading would report the zip instead)."""
    rng = np.random.default_rng(0)
    (tmp_path / "run").mkdir()
    zip_path = tmp_path / "run" / "model.zip"
    zip_path.write_bytes(b"not a zip")
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    cases = []
    for _ in range(30):
        kind = rng.integers(0, 5)
        if kind == 0:
            cases.append((["--episodes", str(int(rng.choice([0, -1, -50, 10**7])))], "--episodes"))
        elif kind == 1:
            cases.append((["--seed", str(int(rng.choice([-1, -(2**40), 2**31, 2**63])))], "--seed"))
        elif kind == 2:
            cases.append((["--gif", str(rng.choice([str(tmp_path), str(blocker / "x.gif")]))], "--gif"))
        elif kind == 3:
            cases.append((["--out", str(blocker / "sub" / "e.json")], "--out"))
        else:
            cases.append((["--out", str(tmp_path)], "--out"))
    for extra, option in cases:
        assert main(["eval", "--model", str(zip_path), *extra]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and option in err and "zip" not in err.split(option)[0][-20:], err
    assert main(["export", "--model", str(zip_path), "--onnx", str(blocker / "a.onnx")]) == 2
    assert "--onnx" in capsys.readouterr().err
    for args, option in (
        (["--seed", "-3"], "--seed"),
        (["-f", str(blocker)], "--log-folder"),
        (["-n", "0"], "--n-timesteps"),
        (["--checkpoint-every", "0"], "--checkpoint-every"),
    ):
        assert main(["train", "--task", "rendezvous", "--config", str(_config(tmp_path)), *args]) == 2
        assert option in capsys.readouterr().err


def test_table1_preset_sets_the_supplements_trainer_settings(tmp_path):
    from sb3_hepn.ppo import HEPNPPO
    from sb3_hepn.run.config import PRESETS, load_config
    from sb3_hepn.run.schema import ALGO_FIELDS

    config = load_config(_config(tmp_path, n_steps=16, n_epochs=1, ent_coef=0.5), "rendezvous", "hepn", preset="table1")
    assert (config.algo_kwargs["n_steps"], config.algo_kwargs["n_epochs"], config.algo_kwargs["ent_coef"]) == (
        200,
        5,
        0.01,
    )
    defaults = {k: p.default for k, p in inspect.signature(HEPNPPO.__init__).parameters.items()}
    for key, value in PRESETS["table1"].items():  # Table 1 is what HEPNPPO's own defaults are
        assert key in ALGO_FIELDS
        default = defaults[key]
        assert (float(value[4:]) if hasattr(default, "start") else value) == getattr(default, "start", default), key
    overridden = load_config(_config(tmp_path), "rendezvous", "hepn", {"n_steps": 50}, preset="table1")
    assert overridden.algo_kwargs["n_steps"] == 50  # the command line wins over the preset
    with pytest.raises(Exception, match="unknown preset"):
        load_config(_config(tmp_path), "rendezvous", "hepn", preset="fast")


def test_eval_on_another_team_size_with_the_same_weights(tmp_path, capsys):
    """``eval --env-kwargs`` plays the run's weights on another env: unchanged arguments give the plain
    evaluation exactly (the weights move over whole), a graph policy acts on another team size, a
    fixed-size MLP is refused there but plays another visual range, and seeded bad arguments are
    one-line errors that name them."""
    runs = str(tmp_path / "runs")
    for algo, changes in (("hepn", {}), ("mlp", {"policy": "MlpPolicy", "policy_kwargs": {"net_arch": [16]}})):
        config = _config(tmp_path, algo=algo, **changes)
        assert (
            main(
                [
                    "train",
                    "--task",
                    "rendezvous",
                    "--algo",
                    algo,
                    "--config",
                    str(config),
                    "--runs",
                    runs,
                    "--no-progress",
                ]
            )
            == 0
        )
    hepn, mlp = (tmp_path / "runs" / "rendezvous" / f"{algo}_seed0" / "model.zip" for algo in ("hepn", "mlp"))
    assert main(["eval", "--model", str(hepn), "--episodes", "3"]) == 0
    plain = json.loads((hepn.parent / "eval.json").read_text())
    for safe in ([], ["--safe"]):
        assert main(["eval", "--model", str(hepn), "--episodes", "3", "--env-kwargs", "n_agents:3", *safe]) == 0
        same = json.loads((hepn.parent / "eval_n_agents3.json").read_text())
        assert same["team_return_mean"] == plain["team_return_mean"] and same["env_kwargs"]["n_agents"] == 3
    assert main(["eval", "--model", str(hepn), "--episodes", "3", "--env-kwargs", "n_agents:6", "visual_range:2"]) == 0
    bigger = json.loads((hepn.parent / "eval_n_agents6_visual_range2.json").read_text())
    assert bigger["env_kwargs"] == {"n_agents": 6, "max_cycles": 32, "visual_range": 2}
    assert bigger["team_return_mean"] != plain["team_return_mean"] and "normalised_score" in bigger
    capsys.readouterr()
    assert main(["eval", "--model", str(mlp), "--episodes", "2", "--env-kwargs", "n_agents:6"]) == 2
    assert "graph methods" in capsys.readouterr().err
    assert main(["eval", "--model", str(mlp), "--episodes", "2", "--env-kwargs", "visual_range:2.5"]) == 0

    rng = np.random.default_rng(7)
    bad = [
        ("n_agents", ["0", "-3", "2.5", "x", "[1, 2]", str(10**7)]),
        ("visual_range", ["-1", "0", "x", "nan"]),
        ("max_cycles", ["0", "-5", "1.5"]),
        ("render_mode", ["human"]),
        ("no_such_key", ["1"]),
    ]
    for _ in range(25):
        key, values = bad[rng.integers(len(bad))]
        value = values[rng.integers(len(values))]
        assert main(["eval", "--model", str(hepn), "--episodes", "2", "--env-kwargs", f"{key}:{value}"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and key in err and "Traceback" not in err, (key, value, err)


def test_the_partition_variants_train_with_their_own_loss(tmp_path):
    from sb3_hepn.run.algos import ALGOS

    for algo in ("hepn-knn", "hepn-task"):
        config = _config(tmp_path, task="pursuit", algo=algo, n_timesteps=96)
        runs = str(tmp_path / "runs")
        assert (
            main(
                ["train", "--task", "pursuit", "--algo", algo, "--config", str(config), "--runs", runs, "--no-progress"]
            )
            == 0
        )
        model = HEPNPPO.load(tmp_path / "runs" / "pursuit" / f"{algo}_seed0" / "model.zip")
        assert model.policy.partition == ALGOS[algo].policy_fixed["partition"]
        assert model.policy.actor.network.partition == model.policy.partition

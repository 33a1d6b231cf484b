"""The imitation probe (benchmarks.imitation): DAgger labels the states it visits with the scripted
policy's commands, fits only the actor, and records one row per iteration."""

import json

import numpy as np
import pytest
import torch

from benchmarks import imitation
from envs import make_parallel_env
from envs.scoring import run_episode
from envs.scripted import ReactiveAssignAndGo
from sb3_hepn.common.wrappers import CentralisedCriticWrapper
from sb3_hepn.run.config import default_config, load_config
from sb3_hepn.run.models import build_model

ENV = {"n_agents": 3, "max_cycles": 25}


class FixedCommand:
    """A stand-in policy whose deterministic command is the same for every row."""

    def __init__(self, command: np.ndarray) -> None:
        self.command = command

    def predict(self, rows, deterministic=True):
        return np.broadcast_to(self.command, (len(rows), 2)).copy(), None


def test_play_labels_the_states_it_visits_with_the_scripted_commands(rng) -> None:
    env = CentralisedCriticWrapper(make_parallel_env("resource_collection", **ENV))
    for seed in rng.integers(10_000, size=3):
        rows, labels, total = imitation.play(env, None, ReactiveAssignAndGo(), 1.0, rng, int(seed))
        assert rows.shape == (3 * 25, env.observation_space(env.possible_agents[0]).shape[0])
        assert total == pytest.approx(
            run_episode(make_parallel_env("resource_collection", **ENV), ReactiveAssignAndGo(), int(seed))
        )
        # the learner drives (beta 0): the labels are still the scripted commands at the states it visits
        command = rng.uniform(-1, 1, 2)
        rows, labels, _ = imitation.play(env, FixedCommand(command), ReactiveAssignAndGo(), 0.0, rng, int(seed))
        replay = make_parallel_env("resource_collection", **ENV)
        replay.reset(seed=int(seed))
        expert = ReactiveAssignAndGo()
        for t in range(25):
            np.testing.assert_allclose(labels[3 * t : 3 * t + 3], expert.act(replay), rtol=1e-6, atol=1e-7)
            replay.step(dict(zip(replay.agents, np.tile(command, (3, 1)))))


def test_fit_lowers_the_error_and_touches_only_the_actor(rng) -> None:
    torch.manual_seed(0)
    config = load_config(
        default_config("resource_collection"), "resource_collection", "mlp", {"env_kwargs": ENV, "n_envs": 1}
    )
    model = build_model(config, seed=0)
    policy = model.policy
    env = CentralisedCriticWrapper(make_parallel_env("resource_collection", **ENV))
    rows, labels, _ = imitation.play(env, None, ReactiveAssignAndGo(), 1.0, rng, 7)
    critic = [p.detach().clone() for p in policy.critic_parameters()]
    log_std = policy.log_std.detach().clone()

    def error() -> float:
        with torch.no_grad():
            mean = policy.get_distribution(torch.as_tensor(rows)).distribution.mean
        return float(((mean - torch.as_tensor(labels)) ** 2).sum(-1).mean())

    before = error()
    actor = [p for p in policy.actor_parameters() if p is not policy.log_std]
    imitation.fit(policy, torch.optim.Adam(actor, lr=1e-3), rows, labels, 20, 32, torch.Generator().manual_seed(0))
    assert error() < 0.5 * before
    assert all(torch.equal(a, b) for a, b in zip(critic, policy.critic_parameters()))
    assert torch.equal(log_std, policy.log_std)


def test_one_row_per_iteration_and_a_finished_seed_is_skipped(tmp_path, capsys) -> None:
    out = tmp_path / "imitation.jsonl"
    argv = [
        "--algo",
        "mlp",
        "--iterations",
        "2",
        "--episodes",
        "1",
        "--epochs",
        "1",
        "--eval-episodes",
        "1",
        "--env-kwargs",
        "n_agents:3",
        "max_cycles:25",
        "--out",
        str(out),
    ]
    imitation.main(argv)
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [(r["iteration"], r["final"], r["agent_steps"]) for r in rows] == [(0, False, 75), (1, True, 150)]
    assert all(np.isfinite(r["normalised_score"]) and r["fit_mse"] >= 0 for r in rows)
    imitation.main(argv)
    assert len(out.read_text().splitlines()) == 2 and "skip" in capsys.readouterr().out


def test_finetuning_keeps_the_actor_while_the_critic_warms_up_then_trains_it(tmp_path) -> None:
    out = tmp_path / "imitation.jsonl"
    model = imitation.imitate(
        "resource_collection",
        "mlp",
        0,
        {"env_kwargs": ENV, "n_envs": 1, "n_steps": 25},
        1,
        1,
        1,
        0.3,
        1e-3,
        32,
        1,
        out,
        "ft",
        imitation.FineTune(steps=300, warmup=0.5),
    )
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [0, "ppo", "ppo", "ppo", "ppo"] and rows[-1]["final"]
    assert not rows[0]["final"] and rows[-1]["ppo_agent_steps"] == 300 and rows[-1]["finetune_warmup"] == 0.5
    # the actor is frozen for the first half (its score equals the imitated one), then it moves
    assert rows[1]["team_return_mean"] == rows[0]["team_return_mean"]
    assert model.policy.log_std.item() != -1.0 and model.ent_coef == 0.0


def test_bad_options_are_refused(rng, tmp_path) -> None:
    good = {
        "--iterations": "1",
        "--episodes": "1",
        "--epochs": "1",
        "--eval-episodes": "1",
        "--batch-size": "8",
        "--beta": "0.5",
        "--lr": "0.001",
    }
    bad = {
        "--iterations": ["0", "-3"],
        "--episodes": ["0"],
        "--epochs": ["0", "-1"],
        "--eval-episodes": ["0"],
        "--batch-size": ["0", "-8"],
        "--beta": ["-0.1", "1.5", "nan"],
        "--lr": ["0", "-1e-3", "nan"],
        "--finetune-steps": ["-1"],
        "--finetune-lr": ["0", "nan"],
        "--finetune-warmup": ["1.0", "-0.5", "nan"],
        "--finetune-log-std": ["3", "-30", "nan"],
        "--finetune-ent-coef": ["-0.1", "2", "nan"],
    }
    for _ in range(30):
        option = str(rng.choice(list(bad)))
        args = {**good, option: str(rng.choice(bad[option]))}
        with pytest.raises(SystemExit) as stop:
            imitation.main([x for pair in args.items() for x in pair] + ["--out", str(tmp_path / "x.jsonl")])
        assert stop.value.code == 2
    for task, algo in (("pursuit", "hepn"), ("resource_collection", "gcs")):
        with pytest.raises((SystemExit, ValueError)):
            imitation.main(["--task", task, "--algo", algo, "--out", str(tmp_path / "x.jsonl")])
    assert not (tmp_path / "x.jsonl").exists()

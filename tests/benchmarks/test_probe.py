"""The learning probe (benchmarks.probe): evaluations along the way do not change the training."""

import json

import torch

from benchmarks import probe
from sb3_hepn.run.config import default_config, load_config
from sb3_hepn.run.models import build_model

OVERRIDES = {
    "env_kwargs": {"n_agents": 2, "max_cycles": 20},
    "n_envs": 1,
    "n_steps": 16,
    "policy_kwargs": {"net_arch": [16]},
}


def test_a_probe_trains_exactly_as_a_plain_run_and_records_every_checkpoint(tmp_path):
    """Same seed, same budget: the probe's weights equal those of one plain ``learn`` call (so the
    linear learning-rate decay runs over the whole budget, not restarted at each evaluation)."""
    out = tmp_path / "probes.jsonl"
    model = probe.probe("pursuit", "mlp", 3, 160, 64, OVERRIDES, "tiny", out, episodes=1)
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["final"] for r in rows] == [False, False, True]
    assert [r["agent_steps"] for r in rows] == [64, 128, 160]
    assert all("normalised_score" in r and r["train_seconds"] >= 0 for r in rows)
    torch.set_num_threads(1)
    plain = build_model(load_config(default_config("pursuit"), "pursuit", "mlp", OVERRIDES), seed=3)
    plain.learn(160)
    for (name, a), (_, b) in zip(model.policy.state_dict().items(), plain.policy.state_dict().items()):
        assert torch.equal(a, b), name
    assert model.lr_schedule(model._current_progress_remaining) == plain.lr_schedule(plain._current_progress_remaining)

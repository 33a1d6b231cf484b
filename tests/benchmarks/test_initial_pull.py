"""The initial-pull probe: the untrained actor's command against the directions of its own graph."""

import json
import math

import numpy as np
import pytest
import torch

from benchmarks import initial_pull
from envs.layout import NODE_TYPES

SPEC = """
defaults:
  methods: [egnn, hepn-res-vec]
  seeds: [0]
  half_plane: false
  transfer_factor: 0
  eval_episodes: 1
tasks:
  pursuit: {n_agents: [3], steps: 384, visual_range: 1.0}
"""


def _rotation(angle: float) -> torch.Tensor:
    return torch.tensor([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])


def test_the_pull_statistics_of_random_graphs_match_their_geometry():
    rng = np.random.default_rng(0)
    types = torch.tensor([NODE_TYPES.index(t) for t in ("agent", "agent", "agent", "prey", "agent")])
    for _ in range(50):
        positions = torch.as_tensor(rng.normal(size=(6, 5, 2)), dtype=torch.float32)
        positions[:, 0] = 0.0  # the ego at the origin
        mask = torch.as_tensor(rng.random((6, 5)) < 0.7)
        mask[:, 0] = True
        mask[:, 1] = True  # a second agent in sight: the centroid is off the ego
        mask[0, 3] = True  # the prey seen by one ego at least
        agents = (mask & (types == 0)).float()
        centroid = (positions * agents[..., None]).sum(1) / agents.sum(1, keepdim=True)
        speed = float(rng.uniform(0.1, 2.0))
        toward = speed * centroid / centroid.norm(dim=-1, keepdim=True)
        stats = initial_pull.pull_statistics(toward, positions, mask, types)
        assert stats["cos_centroid"] == pytest.approx(1.0, abs=1e-5)
        assert stats["speed"] == pytest.approx(speed, rel=1e-5)
        assert initial_pull.pull_statistics(-toward, positions, mask, types)["cos_centroid"] == pytest.approx(
            -1.0, abs=1e-5
        )
        # at a right angle to the centroid: 0; and every statistic is invariant under a rotation of the scene
        side = toward @ _rotation(math.pi / 2).T
        assert initial_pull.pull_statistics(side, positions, mask, types)["cos_centroid"] == pytest.approx(
            0.0, abs=1e-5
        )
        R = _rotation(float(rng.uniform(0, 2 * math.pi)))
        command = torch.as_tensor(rng.normal(size=(6, 2)), dtype=torch.float32)
        rotated = initial_pull.pull_statistics(command @ R.T, positions @ R.T, mask, types)
        for key, value in initial_pull.pull_statistics(command, positions, mask, types).items():
            assert rotated[key] == pytest.approx(value, abs=1e-5), key
        seen = mask[:, 3]
        prey_cos = torch.nn.functional.cosine_similarity(command[seen], positions[seen, 3], dim=-1).mean()
        assert initial_pull.pull_statistics(command, positions, mask, types)["cos_prey"] == pytest.approx(
            prey_cos.item(), abs=1e-5
        )
    no_prey = mask.clone()
    no_prey[:, 3] = False
    assert math.isnan(initial_pull.pull_statistics(command, positions, no_prey, types)["cos_prey"])


def test_the_probe_lists_every_cell_with_its_grid_score(tmp_path, capsys):
    spec = tmp_path / "grid.yml"
    spec.write_text(SPEC)
    grid_out = tmp_path / "grid"
    (grid_out / "cells").mkdir(parents=True)
    stored = {"in_dist": {"normalised_score": 0.42}}
    (grid_out / "cells" / "pursuit__N3__egnn__seed1.json").write_text(json.dumps(stored))
    out = tmp_path / "pull.jsonl"
    args = ["--grid", str(spec), "--task", "pursuit", "--n-agents", "3", "--seeds", "0", "1", "--smoke"]
    initial_pull.main([*args, "--methods", "egnn", "hepn-res-vec", "--grid-out", str(grid_out), "--out", str(out)])
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [(r["method"], r["seed"]) for r in rows] == [
        ("egnn", 0),
        ("egnn", 1),
        ("hepn-res-vec", 0),
        ("hepn-res-vec", 1),
    ]
    assert all(-1.0 <= r["cos_centroid"] <= 1.0 and r["speed"] > 0.0 for r in rows)
    assert rows[1]["score"] == 0.42 and rows[0]["score"] is None
    assert rows[0]["speed"] != rows[1]["speed"]  # another seed, another draw
    assert "| egnn | 1 |" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        initial_pull.main([*args, "--methods", "hepn-knn", "--out", str(out)])

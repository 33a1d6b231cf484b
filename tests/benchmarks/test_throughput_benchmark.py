"""The throughput benchmark: chunk overrides, memory rows, the race curve, one tiny end-to-end run."""

import math
import subprocess
from pathlib import Path

import pytest

from benchmarks import throughput

ROOT = Path(__file__).resolve().parents[2]


def _table(text: str, header: str) -> list[list[str]]:
    """The body rows of the markdown table whose header row starts with ``header``."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header))
    rows = []
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip("|").split("|")])
    return rows


def _positive(cell: str) -> bool:
    value = float(cell.replace(",", ""))
    return math.isfinite(value) and value > 0


def test_chunk_overrides():
    overrides = throughput.parse_chunk_for(["egnn@32=1024", "gnn=512"])
    assert throughput.chunk_for("egnn", 32, 2048, overrides) == 1024
    assert throughput.chunk_for("egnn", 16, 2048, overrides) == 2048
    assert throughput.chunk_for("gnn", 4, 2048, overrides) == 512
    for bad in ("egnn", "nope=1", "egnn@x=1", "egnn=many"):
        with pytest.raises(ValueError):
            throughput.parse_chunk_for([bad])


def test_rows_memory_sizes_and_failures(monkeypatch):
    calls = []

    def fake_cell(method, n, args):
        calls.append((method, n, args.updates, args.chunk, args.neighbours))
        if method == "gnn":
            raise subprocess.CalledProcessError(137, "cell", stderr="killed")
        return {"agent_steps_per_s": {"sb3-mlp": 100.0}.get(method, 50.0), "peak_gb": 0.5}

    monkeypatch.setattr(throughput, "_subprocess_cell", fake_cell)
    monkeypatch.setattr(throughput, "vecenv_step", lambda *a: None)
    monkeypatch.setattr(throughput, "_rate", lambda step, agent_steps, seconds: 1000.0)
    rows = throughput.throughput_rows(
        ["sb3-mlp", "egnn", "gnn", "gcs"],
        [4, 32, 64],
        [32],
        copies=2,
        updates=3,
        chunk=2048,
        overrides={("egnn", 32): 1024},
        env_seconds=0.1,
        neighbours=8,
        neighbour_agents=[64],
        dense_max_agents=32,
    )
    assert calls == [
        ("sb3-mlp", 4, 3, 2048, None),
        ("egnn", 4, 3, 2048, None),
        ("gnn", 4, 3, 2048, None),
        ("gcs", 4, 3, 2048, None),
        ("sb3-mlp", 32, 0, 2048, None),
        ("egnn", 32, 0, 1024, None),
        ("gnn", 32, 0, 2048, None),
        ("gcs", 32, 0, 2048, None),
        ("sb3-mlp", 64, 3, 2048, None),
        ("gcs", 64, 3, 2048, None),  # not the dense graph methods
        ("sb3-mlp", 64, 3, 2048, 8),
        ("egnn", 64, 3, 2048, 8),
        ("gnn", 64, 3, 2048, 8),
    ]  # nor GCS with k
    egnn32 = rows[5]
    assert (egnn32["method"], egnn32["N"], egnn32["timing"], egnn32["chunk"], egnn32["x_sb3_mlp"]) == (
        "egnn",
        32,
        "first update",
        1024,
        0.5,
    )
    assert rows[0]["chunk"] is None and rows[2]["failed"] and math.isnan(rows[2]["agent_steps_per_s"])
    assert [(r["method"], r["skipped"]) for r in rows[8:12]] == [
        ("sb3-mlp", False),
        ("egnn", True),
        ("gnn", True),
        ("gcs", False),
    ]
    assert [(r["method"], r["neighbours"]) for r in rows[12:]] == [("sb3-mlp", 8), ("egnn", 8), ("gnn", 8)]
    text = throughput.format_report(rows, None, None, "s", "r")
    assert "| gnn | 4 | all | 3 after warm-up | 2048 | 1,000 | failed | - | failed |" in text
    assert "| egnn | 64 | all | 3 after warm-up | 2048 | 1,000 | not run | - | not run |" in text
    assert "| egnn | 64 | 8 | 3 after warm-up | 2048 | 1,000 | 50 | 0.500 | 0.50 |" in text
    assert "Race" not in text


def test_moving_mean_counts_every_episode_of_a_step():
    steps, smooth, seconds = throughput.moving_mean([(10, -4.0), (10, 0.0), (20, -2.0), (30, 2.0)], window=2)
    assert steps.tolist() == [10, 20, 30] and smooth.tolist() == [-2.0, -1.0, 0.0] and all(map(math.isnan, seconds))
    steps, smooth, seconds = throughput.moving_mean([(10, -4.0, 1.0), (10, 0.0, 1.0), (20, -2.0, 2.5)])
    assert steps.tolist() == [10, 20] and seconds.tolist() == [1.0, 2.5]
    assert throughput.moving_mean([])[0].size == 0


def test_tiny_run_end_to_end(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)  # the cells run `python -m benchmarks.training_throughput`
    out = tmp_path / "throughput.md"
    # N=2 as a memory row (a single first update) keeps each cell to seconds; the fake-cell test covers the rest
    throughput.main(
        [
            "--agents",
            "2",
            "--memory-agents",
            "2",
            "--methods",
            "sb3-mlp",
            "hepn",
            "--copies",
            "1",
            "--env-seconds",
            "0.05",
            "--race-agents",
            "2",
            "--race-steps",
            "256",
            "--smoke",
            "--race-threads",
            "1",
            "--neighbours",
            "1",
            "--neighbour-agents",
            "2",
            "--out",
            str(out),
        ]
    )
    text = out.read_text()
    rows = _table(text, "| method | N |")
    assert [(r[0], r[1], r[2]) for r in rows] == [
        ("sb3-mlp", "2", "all"),
        ("hepn", "2", "all"),
        ("sb3-mlp", "2", "1"),
        ("hepn", "2", "1"),
    ]
    assert all(len(r) == 9 and all(_positive(r[i]) for i in (5, 6, 8)) for r in rows)
    assert rows[0][7] == rows[2][7] == "1.000" and _positive(rows[1][7]) and _positive(rows[3][7])
    assert "N = 2 agents, visual range 1.0, budget 256 agent-steps" in text
    race = _table(text, "| method | env steps to MLP's final |")
    assert [r[0] for r in race] == ["mlp", "hepn"]
    assert _positive(race[0][1]) and _positive(race[0][2]) and all(_positive(r[5]) and int(r[4]) > 0 for r in race)
    assert all(r[1] == "not reached" or (_positive(r[1]) and _positive(r[2])) for r in race)

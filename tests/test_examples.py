"""The example scripts run end to end (with tiny budgets)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _example(name: str, *args: str, cwd: Path) -> str:
    result = subprocess.run(
        [sys.executable, str(ROOT / "examples" / name), *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)},
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return result.stdout


@pytest.mark.slow
def test_train_and_evaluate(tmp_path) -> None:
    args = ["--steps", "3200", "--eval-every", "1", "--out", str(tmp_path / "run")]
    out = _example("train_and_evaluate.py", *args, cwd=tmp_path)
    assert "team return over 4 episodes" in out
    assert (tmp_path / "run" / "model.zip").is_file() and (tmp_path / "run" / "evaluations.npz").is_file()


def test_decentralised_execution(tmp_path) -> None:
    out = _example("decentralised_execution.py", "--episodes", "1", cwd=tmp_path)
    assert "episode 0: team return" in out


def test_deploy_onnx(tmp_path) -> None:
    out = _example("deploy_onnx.py", "--onnx", str(tmp_path / "actor.onnx"), "--steps", "20", cwd=tmp_path)
    assert "max difference to torch" in out and "after 20 steps" in out and (tmp_path / "actor.onnx").is_file()

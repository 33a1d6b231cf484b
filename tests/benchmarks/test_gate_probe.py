"""The gate probe: hepn-res grid cells with its hierarchy gates held at 0, stored and reported."""

import json

import pytest

from benchmarks import gate_probe

SPEC = """
defaults:
  methods: [egnn, hepn-res, hepn-res-vec]
  seeds: [0]
  half_plane: false
  transfer_factor: 0
  eval_episodes: 1
tasks:
  pursuit: {n_agents: [3], steps: 384, visual_range: 1.0}
"""


def _gates(out, variant):
    cell = json.loads((out / "cells" / f"pursuit__N3__hepn-res__seed0__{variant}.json").read_text())
    return cell["partition"]["gate_x"], cell["partition"]["gate_h"], cell


def test_held_gates_stay_at_zero_and_free_ones_move(tmp_path, capsys):
    spec = tmp_path / "grid.yml"
    spec.write_text(SPEC)
    out = tmp_path / "probe"
    args = ["--grid", str(spec), "--task", "pursuit", "--n-agents", "3", "--seeds", "0", "--out", str(out), "--smoke"]
    gate_probe.main([*args, "--variants", "closed", "closed_h", "free_nopart"])
    g_x, g_h, closed = _gates(out, "closed")
    assert g_x == 0.0 and g_h == 0.0 and closed["variant"] == "closed"
    g_x, g_h, _ = _gates(out, "closed_h")
    assert g_h == 0.0 and g_x != 0.0  # the free gate gets a gradient from the first update
    g_x, g_h, free = _gates(out, "free_nopart")
    assert g_x != 0.0 and g_h != 0.0
    assert free["config"]["pursuit_v0"]["hepn-res"]["partition_coef"] == 0.0
    assert closed["config"]["pursuit_v0"]["hepn-res"].get("partition_coef", 1.0) != 0.0
    report = (out / "gate_probe.md").read_text()
    assert "| hepn-res, closed | 0 |" in report and "| hepn-res, free_nopart | 0 |" in report

    # the grid's own cells of the same seed are listed beside (here: the probe's cell stored as one)
    grid_out = tmp_path / "grid"
    (grid_out / "cells").mkdir(parents=True)
    (grid_out / "cells" / "pursuit__N3__egnn__seed0.json").write_text(json.dumps(dict(closed, method="egnn")))
    gate_probe.main([*args, "--report-only", "--grid-out", str(grid_out)])
    report = (out / "gate_probe.md").read_text()
    assert report.count("| egnn (grid) | 0 |") == 1 and "| hepn-res (grid) |" not in report

    mtime = (out / "cells" / "pursuit__N3__hepn-res__seed0__closed.json").stat().st_mtime
    gate_probe.main([*args, "--variants", "closed"])  # stored: not rerun
    assert "skip pursuit__N3__hepn-res__seed0__closed.json" in capsys.readouterr().out
    assert (out / "cells" / "pursuit__N3__hepn-res__seed0__closed.json").stat().st_mtime == mtime


def test_the_one_gate_of_hepn_res_vec_is_held_and_g_h_alone_is_refused(tmp_path):
    spec = tmp_path / "grid.yml"
    spec.write_text(SPEC)
    out = tmp_path / "probe"
    args = ["--grid", str(spec), "--task", "pursuit", "--n-agents", "3", "--seeds", "0", "--out", str(out), "--smoke"]
    gate_probe.main([*args, "--method", "hepn-res-vec", "--variants", "closed", "free_nopart"])
    cells = {
        v: json.loads((out / "cells" / f"pursuit__N3__hepn-res-vec__seed0__{v}.json").read_text())
        for v in ("closed", "free_nopart")
    }
    assert cells["closed"]["partition"]["gate_x"] == 0.0 and "gate_h" not in cells["closed"]["partition"]
    assert cells["free_nopart"]["partition"]["gate_x"] != 0.0
    assert "| hepn-res-vec, closed | 0 |" in (out / "gate_probe.md").read_text()
    with pytest.raises(ValueError, match="holding g_h alone holds nothing"):
        gate_probe.main([*args, "--method", "hepn-res-vec", "--variants", "closed_h"])


def test_a_policy_without_gates_is_refused():
    from sb3_hepn.run.config import default_config, load_config
    from sb3_hepn.run.models import build_model

    config = load_config(default_config("pursuit"), "pursuit", "hepn-nbr")
    config.env_kwargs.update(n_agents=3)
    with pytest.raises(ValueError, match="no hierarchy gates"):
        gate_probe.hold_gates(build_model(config, 0), (True, True))

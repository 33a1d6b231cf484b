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


def _observations(model, steps: int = 6):
    """Observation rows of ``model``'s env under random commands (several team layouts)."""
    import numpy as np
    import torch

    rng = np.random.default_rng(0)
    rows = [model.env.reset()]
    for _ in range(steps):
        actions = rng.uniform(-1, 1, (model.env.num_envs, *model.action_space.shape)).astype(np.float32)
        rows.append(model.env.step(actions)[0])
    return torch.as_tensor(np.concatenate(rows))


def _actions_and_values(model, obs):
    import torch

    with torch.no_grad():
        return model.policy.get_distribution(obs).distribution.mean, model.policy.predict_values(obs)


@pytest.mark.parametrize("method", gate_probe.METHODS)
def test_a_closed_gate_hepn_started_from_egnn_computes_egnn_actions_and_values(method):
    import torch

    from sb3_hepn.run.config import default_config, load_config
    from sb3_hepn.run.models import build_model

    def model_of(name, seed):
        config = load_config(default_config("pursuit"), "pursuit", name)
        config.env_kwargs.update(n_agents=4)
        return build_model(config, seed)

    egnn, hepn = model_of("egnn", 3), model_of(method, 3)
    obs = _observations(egnn)
    egnn_out = _actions_and_values(egnn, obs)
    before = _actions_and_values(hepn, obs)
    assert not torch.allclose(before[0], egnn_out[0], atol=1e-3)  # another draw: other actions
    assert gate_probe.copy_egnn_start(hepn, egnn) == len(egnn.policy.state_dict())
    after = _actions_and_values(hepn, obs)
    for got, want in zip(after, egnn_out):
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    # the clusters and the high-level EGN keep HEPN's own draw (the closed gates multiply them by 0)
    drawn, copied = model_of(method, 3).policy.state_dict(), hepn.policy.state_dict()
    ecm = [k for k in copied if ".ecm." in k or ".egn_high." in k]
    assert ecm and all(torch.equal(copied[k], drawn[k]) for k in ecm)
    with torch.no_grad():  # opening the gate moves the actions: the copy left the cluster branch live
        for module in hepn.policy.modules():
            if getattr(module, "hierarchy_gate", None) is not None:
                module.hierarchy_gate.fill_(1.0)
    assert not torch.allclose(_actions_and_values(hepn, obs)[0], egnn_out[0], atol=1e-4)


def test_the_egnn_start_leaves_the_random_state_where_the_egnn_cell_begins_training(tmp_path):
    import torch
    import yaml

    from benchmarks.learning import cell_run_config, grid_cells
    from sb3_hepn.run.models import build_model

    cells = {c["method"]: c for c in grid_cells(yaml.safe_load(SPEC), smoke=True)}
    build_model(cell_run_config(cells["egnn"]), 0)
    want = torch.rand(8)
    hepn = build_model(cell_run_config(cells["hepn-res-vec"]), 0)
    torch.rand(3)  # whatever HEPN's build and anything after it drew
    gate_probe.egnn_start(hepn, cells["hepn-res-vec"])
    torch.testing.assert_close(torch.rand(8), want, atol=0, rtol=0)


def test_a_closed_egnn_init_probe_cell_is_stored_and_reported(tmp_path):
    spec = tmp_path / "grid.yml"
    spec.write_text(SPEC)
    out = tmp_path / "probe"
    args = ["--grid", str(spec), "--task", "pursuit", "--n-agents", "3", "--seeds", "0", "--out", str(out), "--smoke"]
    gate_probe.main([*args, "--method", "hepn-res-vec", "--variants", "closed_egnn_init"])
    cell = json.loads((out / "cells" / "pursuit__N3__hepn-res-vec__seed0__closed_egnn_init.json").read_text())
    assert cell["partition"]["gate_x"] == 0.0 and cell["variant"] == "closed_egnn_init"
    assert "| hepn-res-vec, closed_egnn_init | 0 |" in (out / "gate_probe.md").read_text()


def test_a_closed_gate_hepn_started_from_egnn_trains_as_the_egnn_cell_does():
    """Same start, same random state, gates held at 0: after two updates the weights the two share
    are the EGNN cell's to float precision (the probe isolates the initial draw)."""
    import torch
    import yaml

    from benchmarks.learning import cell_run_config, grid_cells
    from sb3_hepn.run.models import build_model

    cells = {c["method"]: c for c in grid_cells(yaml.safe_load(SPEC), smoke=True)}
    egnn = build_model(cell_run_config(cells["egnn"]), 0)
    steps = 2 * egnn.n_steps * egnn.env.num_envs
    egnn.learn(steps)
    hepn = build_model(cell_run_config(cells["hepn-res-vec"]), 0)
    gate_probe.egnn_start(hepn, cells["hepn-res-vec"])
    gate_probe.hold_gates(hepn, (True, True))
    hepn.learn(steps)
    trained = hepn.policy.state_dict()
    shared = {k: v for k, v in egnn.policy.state_dict().items() if trained[gate_probe._hepn_key(k)].shape == v.shape}
    assert len(shared) > 0.9 * len(egnn.policy.state_dict())
    moved = [
        k
        for k, v in shared.items()
        if not torch.equal(v, build_model(cell_run_config(cells["egnn"]), 0).policy.state_dict()[k])
    ]
    assert moved  # training changed them
    for key, value in shared.items():
        torch.testing.assert_close(trained[gate_probe._hepn_key(key)], value, atol=1e-5, rtol=1e-4, msg=key)

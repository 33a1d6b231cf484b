"""The learning benchmark's grid runner: local and Ray backends, resumability, reports."""

import json

import numpy as np
import pytest

from benchmarks import learning

TINY = dict(steps=192, n_agents=3, visual_range=1.0, transfer_agents=4, eval_episodes=1, smoke=True)


def _cells(methods, tasks=("pursuit",), half_plane=True, seeds=(0,)):
    return [
        dict(task=t, method=m, seed=s, half_plane=half_plane, **TINY) for t in tasks for m in methods for s in seeds
    ]


def test_local_grid_report_and_resume(tmp_path, capsys):
    cells = _cells(["mlp", "hepn"])
    learning.run_grid(cells, tmp_path, backend="local", workers=1, retries=0)
    stored = sorted(p.name for p in (tmp_path / "cells").glob("*.json"))
    assert stored == ["pursuit__N3__hepn__seed0.json", "pursuit__N3__mlp__seed0.json"]
    hepn = json.loads((tmp_path / "cells" / "pursuit__N3__hepn__seed0.json").read_text())
    assert {"in_dist", "mirrored", "transfer"} <= set(hepn) and hepn["episodes"]
    assert hepn["code_version"] and hepn["config"]["pursuit_v0"]["hepn"]["env_kwargs"]["n_agents"] == 3
    assert {"normalised_score", "reference_return_mean"} <= set(hepn["transfer"])
    mlp = json.loads((tmp_path / "cells" / "pursuit__N3__mlp__seed0.json").read_text())
    assert "transfer" not in mlp  # the MLP's input size depends on N
    # what HEPN's partition learned, on its last rollout; the MLP has none
    assert {"loss", "entropy", "clusters_used", "coherence", "coherence_random"} <= set(hepn["partition"])
    assert 0 <= hepn["partition"]["entropy"] <= 1 and "partition" not in mlp
    text = learning.report(cells, tmp_path, "tiny")
    assert "## pursuit, N = 3" in text and "| hepn |" in text and "| mlp |" in text
    assert (tmp_path / "learning_pursuit_N3.png").stat().st_size > 0
    assert (tmp_path / "learning.csv").read_text().startswith("task,n_agents,method,seed,env_steps,team_return")

    mtime = (tmp_path / "cells" / "pursuit__N3__mlp__seed0.json").stat().st_mtime
    learning.run_grid(cells, tmp_path, backend="local", workers=1, retries=0)
    assert "2 cells done, 0 to run" in capsys.readouterr().out
    assert (tmp_path / "cells" / "pursuit__N3__mlp__seed0.json").stat().st_mtime == mtime

    bigger = [dict(c, steps=2 * c["steps"]) for c in cells[:1]]  # another budget: not the stored result
    learning.run_grid(bigger, tmp_path, backend="local", workers=1, retries=0)
    assert "0 cells done, 1 to run" in capsys.readouterr().out
    assert json.loads((tmp_path / "cells" / "pursuit__N3__mlp__seed0.json").read_text())["steps"] == 2 * TINY["steps"]


def test_ray_grid_on_a_local_instance(tmp_path, monkeypatch):
    ray = pytest.importorskip("ray", reason="Ray is the optional extra .[ray]; make test installs it")
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    cells = _cells(["mlp", "egnn"], tasks=("rendezvous",), half_plane=False)
    ray.init(num_cpus=2, include_dashboard=False, runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})
    try:
        learning.run_grid(cells, tmp_path, backend="ray", workers=2, retries=1)
    finally:
        ray.shutdown()
    results = [json.loads(p.read_text()) for p in sorted((tmp_path / "cells").glob("*.json"))]
    assert [r["method"] for r in results] == ["egnn", "mlp"]
    assert all(r["in_dist"]["episodes"] == 1 for r in results)


SPEC = """
defaults:
  n_agents: [3]
  methods: [mlp, hepn]
  seeds: {hepn: [0, 1], other: [0]}
  half_plane: true
  transfer_factor: 2
  eval_episodes: 1
tasks:
  pursuit: {steps: 192, visual_range: 1.0}
"""


def test_grid_spec_expands_per_task_and_method():
    import yaml

    cells = learning.grid_cells(yaml.safe_load(SPEC))
    assert [(c["method"], c["seed"]) for c in cells] == [("mlp", 0), ("hepn", 0), ("hepn", 1)]
    assert all(c["transfer_agents"] == 6 and c["visual_range"] == 1.0 and c["half_plane"] for c in cells)
    shipped = learning.grid_cells(yaml.safe_load((learning.ROOT / "benchmarks" / "grid.yml").read_text()))
    by_task = {c["task"]: c for c in shipped}
    assert by_task["rendezvous"]["visual_range"] == 2.0 and by_task["pursuit"]["steps"] == 500_000
    assert sum(c["method"] == "hepn" for c in shipped) == 3 * 2 * 5  # 3 tasks, N = 4 and 8, 5 seeds
    assert sum(c["method"] == "gnn" for c in shipped) == 3 * 2 * 3
    per_n = learning.grid_cells(
        yaml.safe_load(
            SPEC.replace("steps: 192", "steps: {3: 192, 6: 384}").replace("n_agents: [3]", "n_agents: [3, 6]")
        )
    )
    assert {(c["n_agents"], c["steps"]) for c in per_n} == {(3, 192), (6, 384)} and len(per_n) == 2 * len(cells)
    with pytest.raises(ValueError, match=r"no budget for N = \[6\]"):
        learning.grid_cells(
            yaml.safe_load(SPEC.replace("steps: 192", "steps: {3: 192}").replace("n_agents: [3]", "n_agents: [3, 6]"))
        )
    for bad in (
        "tasks: {chess: {steps: 1}}",
        "tasks: {pursuit: {visual_range: 1.0}}",
        "tasks: {pursuit: {steps: 1}}",
        "tasks: {pursuit: {steps: 1, methods: [ppo]}}",
        "tasks: {pursuit: {steps: 1, colour: red}}",
    ):
        with pytest.raises(ValueError, match="grid spec"):
            learning.grid_cells(yaml.safe_load(bad))


def test_methods_per_team_size_pick_each_sizes_cells():
    """``methods`` as a mapping from team sizes (and ``other``) gives each N its own methods, in
    order, with the seeds the method has; random mappings over random sizes are expanded exactly,
    and a mapping with a key that is neither a size nor ``other``, a size without a list, or a list
    that is not method names is refused."""
    rng = np.random.default_rng(0)
    pool = ["mlp", "hepn", "egnn", "hepn-nopart"]
    for _ in range(40):
        sizes = sorted(int(n) for n in rng.choice([2, 3, 4, 6, 8], size=int(rng.integers(1, 4)), replace=False))
        per_size = {n: list(rng.choice(pool, size=int(rng.integers(1, 4)), replace=False)) for n in sizes[1:]}
        other = list(rng.choice(pool, size=2, replace=False))
        spec = {
            "tasks": {
                "pursuit": dict(
                    steps=1, n_agents=sizes, seeds={"hepn": [0, 1], "other": [3]}, methods={**per_size, "other": other}
                )
            }
        }
        expected = [
            (n, m, seed) for n in sizes for m in per_size.get(n, other) for seed in ([0, 1] if m == "hepn" else [3])
        ]
        assert [(c["n_agents"], c["method"], c["seed"]) for c in learning.grid_cells(spec)] == expected
    for methods, message in (
        ({"sixteen": ["hepn"], "other": ["mlp"]}, "expected team sizes, 'other'"),
        ({4: ["hepn"]}, r"no list for N = 3"),
        ({3: "hepn"}, "must be a list of method names"),
        ({3: ["ppo"]}, r"unknown methods \['ppo'\]"),
        ("hepn", "must be a list of method names"),
    ):
        spec = {"tasks": {"pursuit": dict(steps=1, n_agents=[3], seeds=[0], methods=methods)}}
        with pytest.raises(ValueError, match=message):
            learning.grid_cells(spec)


def test_method_hyperparams_reach_one_method_over_the_tasks_hyperparams():
    """``method_hyperparams`` merge over the task's ``hyperparams`` key by key for the methods they
    name and only those: the recipe grid bounds the mean of the policies that have one, its other
    cells are the credit grid's own (same settings, so they count as finished there), and every
    cell's settings load; a spec that names a method it does not run, or maps a method to
    something other than config keys, is refused. Random specs: the merge is the config reader's."""
    import yaml

    from sb3_hepn.run.config import _policy_parameters, default_config, load_config, merge_section

    def read(name):
        return learning.grid_cells(yaml.safe_load((learning.ROOT / "benchmarks" / name).read_text()))

    recipe, credit = read("grid_recipe.yml"), {learning.cell_name(c): c for c in read("grid_credit.yml")}
    assert len(recipe) == len(credit) + 6 == 48  # the credit grid's cells and the task cut's
    bounded = {m for m in learning.METHODS if "mean_radius" in _policy_parameters(learning.ALGOS[m].policy_class)}
    for cell in recipe:
        assert cell["hyperparams"]["reward_credit"] == "difference"
        assert (cell["hyperparams"].get("policy_kwargs") == {"mean_radius": 1.0}) == (cell["method"] in bounded)
        plain = credit.get(learning.cell_name(cell), {"method": "hepn-task"})
        assert (cell == plain) == (cell["method"] not in bounded), cell
        config = load_config(
            default_config(cell["task"]), cell["task"], cell["method"], cell["hyperparams"], learning.GRID_PRESET
        )
        assert config.policy_kwargs.get("mean_radius") == (1.0 if cell["method"] in bounded else None)
    rng = np.random.default_rng(0)
    for _ in range(50):
        shared = {"ent_coef": float(rng.uniform()), "policy_kwargs": {"log_std_init": float(rng.normal())}}
        own = {"policy_kwargs": {"mean_radius": float(rng.uniform(0.1, 2))}, "n_epochs": int(rng.integers(1, 9))}
        methods = list(rng.choice(["mlp", "hepn", "egnn"], size=2, replace=False))
        spec = {
            "tasks": {
                "pursuit": dict(
                    steps=1,
                    n_agents=[3],
                    seeds=[0],
                    methods=methods,
                    hyperparams=shared,
                    method_hyperparams={methods[1]: own},
                )
            }
        }
        first, second = learning.grid_cells(spec)
        assert first["hyperparams"] == shared and second["hyperparams"] == merge_section(shared, own)
        assert second["hyperparams"]["policy_kwargs"].keys() == {"log_std_init", "mean_radius"}
    for bad, message in (
        ("{gnn: {n_epochs: 2}}", "does not run: \\['gnn'\\]"),
        ("{hepn: [n_epochs]}", "must map methods to config keys"),
        ("[hepn]", "must map methods to config keys"),
    ):
        with pytest.raises(ValueError, match=message):
            learning.grid_cells(yaml.safe_load(SPEC.replace("visual_range: 1.0}", f"method_hyperparams: {bad}}}")))


def test_every_committed_grid_spec_builds_cells_whose_configs_load():
    """Each ``benchmarks/grid*.yml`` is a valid spec, and every cell it runs has a config the
    config reader accepts for that method under the grid's preset, so no committed grid fails at a
    cell hours into its run; a spec's cells have distinct names (one file each)."""
    import yaml

    specs = sorted((learning.ROOT / "benchmarks").glob("grid*.yml"))
    assert len(specs) >= 9
    for spec in specs:
        cells = learning.grid_cells(yaml.safe_load(spec.read_text()))
        assert cells and len({learning.cell_name(c) for c in cells}) == len(cells), spec.name
        for cell in cells:
            assert learning.cell_config(cell).n_timesteps > 0, learning.cell_name(cell)


def test_the_hierarchy_grid_shares_the_reward_only_grids_cells():
    """The partition-options grid runs egnn, hepn-nopart and hepn with the settings of the
    reward-only grid wherever both have a cell, so those cells are one and the same (the committed
    ones were copied): every cell name the two grids share has one settings, and the shared cells
    are the three methods' Pursuit and Resource Collection cells at the sizes both grids run."""
    import yaml

    def read(name):
        cells = learning.grid_cells(yaml.safe_load((learning.ROOT / "benchmarks" / name).read_text()))
        return {learning.cell_name(c): c for c in cells}

    hierarchy, grid = read("grid_hierarchy.yml"), read("grid.yml")
    outs = ("grid_hierarchy", "grid")
    shared = hierarchy.keys() & grid.keys()
    assert {(c["task"], c["n_agents"], c["method"]) for c in map(hierarchy.get, shared)} == {
        (task, n, method)
        for task, sizes in (("pursuit", (4, 8)), ("resource_collection", (8,)))
        for n in sizes
        for method in ("egnn", "hepn-nopart", "hepn")
    }
    for name in shared:
        assert hierarchy[name] == grid[name], name
        copied, original = (learning.ROOT / "results" / out / "cells" / f"{name}.json" for out in outs)
        if copied.exists():
            assert copied.read_bytes() == original.read_bytes(), name


def test_a_cell_two_grids_run_with_one_setting_is_one_result():
    """Where two committed grids (``benchmarks/<name>.yml``, results in ``results/<name>``) store a
    cell of the same name, settings and run config, both results are the same file: the cell was
    copied, not rerun under other code. (A cell whose run config differs, because the shipped
    config changed between the two runs, is another run.)"""
    import itertools

    import yaml

    grids = {}
    for spec in sorted((learning.ROOT / "benchmarks").glob("grid*.yml")):
        cells = learning.grid_cells(yaml.safe_load(spec.read_text()))
        grids[spec.stem] = {learning.cell_name(c): c for c in cells}
    compared = 0
    for first, second in itertools.combinations(grids, 2):
        for name in grids[first].keys() & grids[second].keys():
            stored = [learning.ROOT / "results" / grid / "cells" / f"{name}.json" for grid in (first, second)]
            if grids[first][name] != grids[second][name] or not all(path.exists() for path in stored):
                continue
            configs = [json.loads(path.read_text())["config"] for path in stored]
            if configs[0] == configs[1]:
                assert stored[0].read_bytes() == stored[1].read_bytes(), (first, second, name)
                compared += 1
    assert compared >= 3 * 3 * 3 + 3  # grid and grid_hierarchy (9 cells), grid_sac's Pursuit N = 8


def test_grid_command_runs_a_part_and_reports_every_finished_cell(tmp_path, capsys):
    spec = tmp_path / "grid.yml"
    spec.write_text(SPEC)
    args = ["--grid", str(spec), "--out", str(tmp_path), "--workers", "1", "--smoke"]
    learning.main([*args, "--only-methods", "mlp"])
    out = capsys.readouterr().out
    assert "0 cells done, 1 to run" in out and "| mlp |" in out and "| hepn |" not in out
    learning.main(args)  # the rest, and a report of all three
    out = capsys.readouterr().out
    assert "1 cells done, 2 to run" in out and "| mlp |" in out and "| hepn |" in out
    assert "Seeds: mlp [0], hepn [0, 1]." in (tmp_path / "learning.md").read_text()
    (tmp_path / "learning.md").unlink()
    learning.main([*args, "--report-only"])
    assert "0 cells done, 0 to run" in capsys.readouterr().out and "| hepn |" in (tmp_path / "learning.md").read_text()


def test_levels_count_only_what_a_curve_reaches_and_keeps():
    """A curve that peaks at its start and falls does not "reach" its peak; the first point from
    which a curve stays at or above a level is found on random curves, NaN starts included."""

    rng = np.random.default_rng(0)
    grid = np.arange(50.0)
    falling = np.linspace(1.0, 0.2, 50)
    assert learning._first_reach(grid, falling, 0.5) is None
    assert np.nanmax(learning._kept(falling)) == pytest.approx(0.2)
    for _ in range(200):
        curve = rng.normal(size=50).cumsum()
        curve[: rng.integers(0, 10)] = np.nan
        level = rng.uniform(np.nanmin(curve), np.nanmax(curve))
        step = learning._first_reach(grid, curve, level)
        stays = [t for t in range(50) if not np.isnan(curve[t]) and np.all(curve[t:] >= level)]
        assert step == (float(stays[0]) if stays else None)


def test_cells_record_the_code_version_of_the_grid_start(tmp_path, monkeypatch):
    """The version is read once, when the grid starts (the code its workers load), not when a
    cell ends: a commit made while the grid runs did not run."""
    calls = iter(f"version{k}" for k in range(100))
    monkeypatch.setattr(learning, "code_version", lambda: next(calls))
    learning.run_grid(_cells(["mlp"], seeds=(0, 1)), tmp_path, backend="local", workers=1, retries=0)
    versions = {json.loads(p.read_text())["code_version"] for p in (tmp_path / "cells").glob("*.json")}
    assert versions == {"version0"}


def test_a_guided_grid_teaches_every_method_and_keeps_each_ones_partition_loss(tmp_path, capsys):
    """The guided spec's ``hyperparams`` reach every cell of its task (and its transfer), over the
    reward-only preset: the teacher is in each trained config, HEPN
    keeps its partition loss and the ablation stays without; the reward-only grid's cells carry no
    such key, so its finished cells stay finished; a spec whose ``hyperparams`` is not a mapping is
    refused."""
    import yaml

    guided = learning.grid_cells(yaml.safe_load((learning.ROOT / "benchmarks" / "grid_guided.yml").read_text()))
    assert {c["task"] for c in guided} == {"resource_collection"} and len(guided) == 2 * (5 + 5 + 5 * 3)
    assert all(c["hyperparams"]["expert"] == "smooth_assign_and_go" for c in guided)
    plain = learning.grid_cells(yaml.safe_load((learning.ROOT / "benchmarks" / "grid.yml").read_text()))
    assert not any("hyperparams" in c for c in plain)
    with pytest.raises(ValueError, match="hyperparams"):
        learning.grid_cells(yaml.safe_load(SPEC.replace("visual_range: 1.0}", "hyperparams: [expert]}")))

    teacher = {"expert": "smooth_assign_and_go", "imitation_coef": 5.0, "ent_coef": 0.0}
    cells = [dict(c, hyperparams=teacher) for c in _cells(["hepn", "hepn-nopart"], tasks=("resource_collection",))]
    learning.run_grid(cells, tmp_path, backend="local", workers=1, retries=0)
    for method, partition in (("hepn", 1.0), ("hepn-nopart", 0.0)):
        result = json.loads((tmp_path / "cells" / f"resource_collection__N3__{method}__seed0.json").read_text())
        section = result["config"]["resource_collection_v0"][method]
        assert section["expert"] == "smooth_assign_and_go" and section["imitation_coef"] == 5.0
        fixed = learning.ALGOS[method].fixed  # hepn-nopart fixes its partition_coef
        assert section.get("partition_coef", fixed.get("partition_coef")) == partition
        assert result["hyperparams"] == teacher
        assert {"normalised_score", "collisions_mean"} <= set(result["transfer"])
    capsys.readouterr()
    learning.run_grid(cells, tmp_path, backend="local", workers=1, retries=0)
    assert "2 cells done, 0 to run" in capsys.readouterr().out


def test_the_other_trainers_and_an_outside_task_run_in_the_grid(tmp_path):
    """SB3's own PPO, HEPNSAC and MPE2's simple_spread go through the same cells and report, and
    the shipped grid specs of them expand."""
    import yaml

    cells = _cells(["sb3-ppo", "hepn-sac"]) + [
        dict(c, visual_range=None, half_plane=False) for c in _cells(["egnn"], tasks=("mpe2_simple_spread",))
    ]
    learning.run_grid(cells, tmp_path, backend="local", workers=1, retries=0)
    for cell in cells:
        stored = json.loads((tmp_path / "cells" / f"{learning.cell_name(cell)}.json").read_text())
        score = stored["in_dist"]["normalised_score"]
        assert np.isfinite(score) and stored["episodes"], cell["method"]
        assert ("transfer" in stored) == (cell["method"] != "sb3-ppo")  # the graph methods play 2N
    sac = json.loads((tmp_path / "cells" / "pursuit__N3__hepn-sac__seed0.json").read_text())
    assert sac["config"]["pursuit_v0"]["hepn-sac"]["buffer_size"] == 2048  # the smoke setting for SAC
    text = learning.report(cells, tmp_path, "tiny")
    assert "| sb3-ppo |" in text and "| hepn-sac |" in text and "## mpe2_simple_spread, N = 3" in text
    for name, task in (("grid_mpe2.yml", "mpe2_simple_spread"), ("grid_sac.yml", "pursuit")):
        shipped = learning.grid_cells(yaml.safe_load((learning.ROOT / "benchmarks" / name).read_text()))
        assert shipped and any(c["task"] == task for c in shipped)

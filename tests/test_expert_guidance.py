"""HEPNPPO's imitation term: the expert's labels in the rollout, the loss, its checks, save and load."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch as th

from envs.scripted import EXPERTS, ObservationExpert
from sb3_hepn.ppo import HEPNPPO
from sb3_hepn.run.config import ConfigError, default_config, load_config
from sb3_hepn.run.models import build_model
from tests.mappo_helpers import collect

TASK = "resource_collection"
GUIDED = {
    "expert": "reactive_assign_and_go",
    "imitation_coef": 2.0,
    "n_envs": 2,
    "n_steps": 8,
    "env_kwargs": {"n_agents": 3, "max_cycles": 20},
}


def _model(algo: str = "hepn", **overrides):
    th.manual_seed(0)
    return build_model(load_config(default_config(TASK), TASK, algo, {**GUIDED, **overrides}), seed=3)


def _rows(buffer) -> tuple[np.ndarray, np.ndarray]:
    return buffer.observations.reshape(-1, buffer.observations.shape[-1]), buffer.expert_actions.reshape(-1, 2)


@pytest.mark.parametrize("algo", ["hepn", "mlp"])
def test_rollout_stores_the_experts_commands_at_each_observed_row(algo: str) -> None:
    """Every stored row carries the expert's command at that very observation (replayed), and
    those commands are the scripted policy's on the env's state (moving, in the box)."""
    model = _model(algo)
    assert isinstance(model.expert, ObservationExpert)
    collect(model)
    rows, labels = _rows(model.rollout_buffer)
    np.testing.assert_array_equal(labels, model.expert(rows))
    assert np.abs(labels).max() <= 1.0 + 1e-6 and (np.linalg.norm(labels, axis=1) > 1e-3).mean() > 0.5
    assert len(np.unique(labels.round(5), axis=0)) > len(labels) // 2  # one command per row, not a constant


def test_each_expert_labels_rows_with_its_scripted_policys_commands_on_the_state(rng) -> None:
    """Every registered expert labels an env's observation rows with the commands its scripted policy
    (with the registered arguments) gives from the true state, on random states with the agents near
    the pools; there the two approaches (one-step and smooth) label differently, so the arguments
    take effect."""
    from envs import make_parallel_env
    from envs.layout import ObservationLayout

    differ = 0
    for _ in range(15):
        n = int(rng.integers(2, 7))
        env = make_parallel_env(TASK, n_agents=n, n_obstacles=int(rng.integers(0, 4)))
        env.reset(seed=int(rng.integers(10_000)))
        near_pools = env.pool_positions[rng.integers(env.n_pools, size=n)] + rng.uniform(-0.3, 0.3, (n, 2))
        env.reset(
            seed=0,
            options={
                "agent_positions": near_pools,
                "pool_positions": env.pool_positions,
                "obstacle_positions": env.obstacle_positions,
            },
        )
        labels = {}
        for name, (_, policy, arguments) in EXPERTS.items():
            labels[name] = ObservationExpert(name, env, ObservationLayout(env.observation_layout))(env.observation_rows)
            np.testing.assert_allclose(labels[name], policy(**arguments).act(env), atol=1e-4)
        differ += not np.allclose(labels["reactive_assign_and_go"], labels["smooth_assign_and_go"], atol=1e-3)
    assert differ >= 10


def test_imitation_term_is_the_squared_distance_to_the_expert_and_pulls_the_means_to_it() -> None:
    model = _model(learning_rate=1e-3, ent_coef=0.0)
    collect(model)
    buffer = model.rollout_buffer
    batch = next(buffer.get(None, model._team_size()))
    advantages = batch.advantages
    everything = slice(0, len(advantages))
    weights = model.loss_weights()
    base = model.chunk_losses(batch, everything, advantages, replace(weights, imitation_coef=0.0), 0.2, 0.2, None)
    guided = model.chunk_losses(batch, everything, advantages, replace(weights, imitation_coef=3.0), 0.2, 0.2, None)
    mean = model.policy.get_distribution(batch.observations).distribution.mean
    distance = ((mean - batch.expert_actions) ** 2).sum(-1).mean()
    assert "imitation_loss" not in base
    assert guided["imitation_loss"].item() == pytest.approx(distance.item(), rel=1e-5)
    assert (guided["loss"] - base["loss"]).item() == pytest.approx(3.0 * distance.item(), rel=1e-4)

    rows, labels = _rows(buffer)

    def error() -> float:
        with th.no_grad():
            means = model.policy.get_distribution(th.as_tensor(rows)).distribution.mean.numpy()
        return float(((means - labels) ** 2).sum(-1).mean())

    before = error()
    model.imitation_coef = lambda _: 100.0
    for _ in range(4):
        model.train()
    assert error() < 0.5 * before
    assert "train/imitation_loss" in model.logger.name_to_value


def test_expert_settings_are_checked(rng) -> None:
    """Random bad combinations fail at the config with one line naming the key; good ones build."""
    experts = [*EXPERTS, "chase", "", "Reactive_Assign_And_Go", 3]
    tasks = ["rendezvous", "pursuit", TASK]
    bad = 0
    for _ in range(40):
        task = str(rng.choice(tasks))
        expert = experts[int(rng.integers(len(experts)))] if rng.random() < 0.8 else None
        coef = float(rng.choice([0.0, -1.0, 0.5, 2e6, 1.0]))
        overrides = {"imitation_coef": coef, **({"expert": expert} if expert is not None else {})}
        if task == TASK and rng.random() < 0.3:
            overrides["env_kwargs"] = {"pool_visual_range": 1.0}
        valid = (expert is None and coef == 0.0) or (
            expert in EXPERTS and EXPERTS[expert][0] == task and 0 < coef <= 1e6 and "env_kwargs" not in overrides
        )
        if valid:
            load_config(default_config(task), task, "hepn", overrides)
            continue
        bad += 1
        with pytest.raises(ConfigError) as error:
            load_config(default_config(task), task, "hepn", overrides)
        message = str(error.value)
        assert "\n" not in message and ("expert" in message or "imitation_coef" in message), message
    assert bad > 20
    model = _model()
    for expert, coef in ((None, 1.0), (model.expert, 0.0), (model.expert, -1.0)):
        with pytest.raises(ValueError, match="imitation_coef"):
            HEPNPPO("HEPNPolicy", model.env, expert=expert, imitation_coef=coef)


def test_save_and_load_restore_the_expert_and_its_weight(tmp_path) -> None:
    model = _model(imitation_coef="lin_4.0")
    collect(model)
    model.save(tmp_path / "model.zip")
    loaded = HEPNPPO.load(tmp_path / "model.zip", env=model.env)
    rows, _ = _rows(model.rollout_buffer)
    np.testing.assert_array_equal(loaded.expert(rows), model.expert(rows))
    assert (loaded.imitation_coef(1.0), loaded.imitation_coef(0.5)) == (4.0, 2.0)
    for_rows = [m.predict(rows, deterministic=True)[0] for m in (loaded, model)]
    np.testing.assert_array_equal(*for_rows)


def test_reward_only_preset_is_the_trainers_defaults_and_leaves_other_configs_alone() -> None:
    """``reward_only`` sets every key a recipe changes back to HEPNPPO's, the policy's and the
    team reward's defaults, so under it no config is guided or credited, and every shipped section
    that sets none of those keys resolves to what it resolves to without the preset (the grid's
    older cells still match)."""
    import inspect

    from envs import TASKS
    from sb3_hepn.policies import HEPNPolicy
    from sb3_hepn.run.algos import ALGOS
    from sb3_hepn.run.config import PRESETS, _policy_parameters

    preset = PRESETS["reward_only"]
    trainer = inspect.signature(HEPNPPO.__init__).parameters
    policy = _policy_parameters(HEPNPolicy)  # a graph policy's arguments and its bases'
    resolved = load_config(default_config("rendezvous"), "rendezvous", "hepn", preset="reward_only")
    assert preset["reward_credit"] == resolved.reward_credit == "team"  # make_vec_env's default
    for key in set(preset) - {"policy_kwargs", "reward_credit"}:
        default, value = trainer[key].default, resolved.algo_kwargs[key]
        if callable(default):  # a schedule
            assert [value(p) for p in (1.0, 0.5, 0.0)] == pytest.approx([default(p) for p in (1.0, 0.5, 0.0)])
        else:
            assert value == default, key
    for key, value in preset["policy_kwargs"].items():
        assert value == policy[key].default, key

    def section(config) -> dict:
        (algos,) = config.to_yaml_dict().values()
        (settings,) = algos.values()
        kwargs = {k: v for k, v in settings.get("policy_kwargs", {}).items() if k not in preset["policy_kwargs"]}
        return {**{k: v for k, v in settings.items() if k not in preset}, "policy_kwargs": kwargs}

    recipes = []
    for task in TASKS:
        for algo in ALGOS:
            shipped = load_config(default_config(task), task, algo)
            plain = load_config(default_config(task), task, algo, preset="reward_only")
            if ALGOS[algo].off_policy:  # HEPNSAC has no guidance to undo: the preset changes nothing
                assert plain.to_yaml_dict() == shipped.to_yaml_dict(), (task, algo)
                continue
            takes_expert = "imitation_coef" in inspect.signature(ALGOS[algo].algorithm.__init__).parameters
            assert plain.algo_kwargs.get("expert") is None and plain.reward_credit == "team"
            assert plain.algo_kwargs.get("imitation_coef") == (0.0 if takes_expert else None), (task, algo)
            own = set(preset) & set(shipped.algo_kwargs) | set(preset["policy_kwargs"]) & set(shipped.policy_kwargs)
            if own or shipped.reward_credit != "team":
                recipes.append((task, algo))
            else:
                assert section(plain) == section(shipped), (task, algo)
    # Pursuit's residual hierarchy, Resource Collection's difference rewards
    assert recipes == [("pursuit", "hepn"), ("resource_collection", "hepn")]


def test_teacher_preset_is_the_guided_recipe_and_only_resource_collection_has_one() -> None:
    """``--preset teacher`` trains the shipped HEPN with the scripted teacher: the imitation term
    towards ``smooth_assign_and_go``, low noise, no entropy bonus or partition loss, the team
    reward, 400k agent-steps; the command line still wins over it, and a task without a teacher or
    a method without HEPNPPO's imitation term refuses it in one line."""
    from sb3_hepn.run.algos import ALGOS

    config = load_config(default_config(TASK), TASK, "hepn", preset="teacher")
    assert (config.n_timesteps, config.reward_credit) == (400000, "team")
    kwargs = config.algo_kwargs
    assert (kwargs["expert"], kwargs["imitation_coef"], kwargs["ent_coef"], kwargs["partition_coef"]) == (
        "smooth_assign_and_go",
        10.0,
        0.0,
        0.0,
    )
    model = build_model(config, seed=0)
    assert model.expert.name == "smooth_assign_and_go" and model.expert.n_agents == config.env_kwargs["n_agents"]
    assert model.imitation_coef(1.0) == 10.0 and model.lr_schedule(1.0) == pytest.approx(1e-3)
    assert model.max_grad_norm == 1.0 and model.policy.log_std.detach().eq(-2.5).all()
    overridden = load_config(default_config(TASK), TASK, "hepn", {"imitation_coef": 3.0, "n_timesteps": 1e5}, "teacher")
    assert (overridden.algo_kwargs["imitation_coef"], overridden.n_timesteps) == (3.0, 100000)
    for task in ("rendezvous", "pursuit"):
        expected = f"^--preset teacher: its teacher 'smooth_assign_and_go' plays {TASK}; {task} has none$"
        with pytest.raises(ConfigError, match=expected):
            load_config(default_config(task), task, "hepn", preset="teacher")
    off_policy = [algo for algo, spec in ALGOS.items() if spec.off_policy]
    for algo in [*off_policy, "sb3-ppo"]:
        expected = f"^--preset teacher: the teacher's imitation term is HEPNPPO's; {algo} trains with"
        with pytest.raises(ConfigError, match=expected):
            load_config(default_config(TASK), TASK, algo, preset="teacher")

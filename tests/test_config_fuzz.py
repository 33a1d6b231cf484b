"""Seeded fuzzing of configs: every malformed value or file ends in one line naming the file and the key.

Cases are generated per declared field (sb3_hepn.run.schema): values valid by construction (right type,
inside the range) and invalid by construction (wrong types, NaN, inf, outside the range, null where
a value is required), and whole files that are not valid configs (random bytes, non-UTF-8 text, deep
nesting, repeated keys, Python tags).
"""

from __future__ import annotations

import inspect
import math
import random

import numpy as np
import pytest
import torch as th
import yaml

from sb3_hepn.policies.gcs import GCSPolicy
from sb3_hepn.ppo import HEPNPPO
from sb3_hepn.run.algos import ALGOS
from sb3_hepn.run.cli import main
from sb3_hepn.run.config import ConfigError, load_config
from sb3_hepn.run.models import build_model
from sb3_hepn.run.schema import ALGO_FIELDS, POLICY_FIELDS, SAC_FIELDS, SAC_POLICY_FIELDS, ZOO_FIELDS, Field
from sb3_hepn.sac import HEPNSAC

BASE = {
    "n_timesteps": 64,
    "n_envs": 1,
    "env_kwargs": {"n_agents": 2, "max_cycles": 8},
    "n_steps": 8,
    "policy_kwargs": {"hidden_dim": 8, "message_dim": 4},
}
#: the base of an off-policy (HEPNSAC) section: a small replay buffer instead of the rollout
SAC_BASE = {**{k: v for k, v in BASE.items() if k != "n_steps"}, "buffer_size": 256, "batch_size": 4}
# strings that spell a number ("1.0", "1e-3") are numbers (PyYAML reads YAML 1.1); these are not
WRONG_TYPES = ["five", "", [1], {"a": 1}, True, False, "lin_x", "1.0.0", "nan", "inf", "1e", "0x10", "1_000"]


def _valid(field: Field, rng: random.Random):
    """A value that the field accepts, drawn at random (by construction)."""
    if field.optional and rng.random() < 0.15:
        return None
    kind = field.kind
    if kind == "bool":
        return rng.random() < 0.5
    if kind == "choice":
        return rng.choice(field.choices)
    low = field.low if math.isfinite(field.low) else -1e3
    high = min(field.high, 1e6)
    spelled = rng.random() < 0.2  # a number written as a string, as PyYAML reads 1e-3
    if kind in ("int", "count"):
        lo = int(math.floor(low)) + (1 if field.open_low and float(low).is_integer() else 0)
        lo = max(lo, int(math.ceil(low)))
        number = rng.randint(lo, int(min(high, lo + 50)))
        return rng.choice([str(number), f"{number}e0", f"{number}.0"]) if spelled else number
    if kind in ("float", "schedule"):
        value = rng.uniform(low, high) if rng.random() < 0.5 else low + (high - low) * rng.random() ** 8
        if field.open_low and value <= low:
            value = low + (high - low) * 1e-3
        if kind == "schedule" and rng.random() < 0.5:
            return f"lin_{value!r}"
        return rng.choice([repr(float(value)), f"{value:.16e}"]) if spelled else float(value)
    if kind == "auto":  # one of the words (a prefix word with a positive number), or a number
        word = rng.choice([*field.choices, None])
        if word is not None:
            return f"{word}{rng.uniform(1e-3, 2.0)!r}" if word.endswith("_") else word
        return float(rng.uniform(max(low, -10.0), min(high, 10.0)))
    if kind == "widths":
        if field.choices and rng.random() < 0.3:
            return {key: [rng.randint(1, 64)] for key in field.choices}
        return [rng.randint(1, 64) for _ in range(rng.randint(1, 3))]
    if kind == "activation":
        return rng.choice(["ReLU", "Tanh", "SiLU"])
    if kind == "optimizer":
        return rng.choice(["Adam", "AdamW"])
    if kind == "optimizer_kwargs":
        return {"eps": 10 ** rng.uniform(-8, -5)}
    raise AssertionError(kind)


def _invalid(field: Field, rng: random.Random):
    """A value that the field must refuse (by construction)."""
    options = list(WRONG_TYPES)
    if field.kind == "bool":
        options = ["yes", "no", 0, 1, 1.0, "true", None if not field.optional else "off"]
    elif field.kind == "choice":
        options = ["Mean", "", 3, None if not field.optional else "max"]
    elif field.kind in ("int", "count", "float", "schedule", "auto"):
        options = [*options, math.nan, math.inf, -math.inf]
        if math.isfinite(field.high):
            options.append(field.high * 2 + 1)
        if math.isfinite(field.low):
            below = field.low if field.open_low else field.low - 1
            options.append(below - 1 if below in field.also else below)
        if field.kind == "int":
            options.append(2.5)
        if field.kind == "auto":  # a word that is none of them, or a prefix word with a bad number
            options += ["Auto", "auto_", "auto_0", "auto_-1", "auto_nan", f"auto_{field.high * 2}", "auto 1"]
        if not field.optional:
            options.append(None)
    elif field.kind == "widths":
        options = [[0], [-3], [1.5], ["a"], [], {"pi": [8]}, "big", list(range(1, 30))]
        other = {"vf": "qf", "qf": "vf"}[field.choices[-1]]  # the other trainer's mapping form
        options += [{"pi": [8], other: [8]}, {key: [0] for key in field.choices}]
    elif field.kind in ("activation", "optimizer"):
        options = ["relu", "os.system", "torch.nn.ReLU", 3, None]
    elif field.kind == "optimizer_kwargs":
        options = [{"lr": 0.1}, {"eps": "small"}, {"eps": math.nan}, [1], "eps"]
    return rng.choice(options)


def _policy_params(spec) -> set[str]:
    params = set()
    for cls in inspect.getmro(spec.policy_class):
        if "__init__" in vars(cls):
            params |= set(inspect.signature(cls.__init__).parameters)
    return params


def _policy_for(key: str, off_policy: bool = False) -> tuple[str, str]:
    """A method (on- or off-policy) whose policy takes the policy argument ``key``, and which leaves it free."""
    for name, spec in ALGOS.items():
        free = not spec.fixed and key not in spec.policy_fixed
        if spec.off_policy == off_policy and key in _policy_params(spec) and free:
            return name, spec.policy
    raise AssertionError(key)


def _settable(key: str, off_policy: bool) -> bool:
    """Some method of that kind takes the policy argument ``key`` and leaves it to the config (a
    key every method fixes, like HEPNSAC's ``network``, is tested as fixed: see the last test)."""
    return any(
        s.off_policy == off_policy and key in _policy_params(s) and key not in s.policy_fixed for s in ALGOS.values()
    )


def _cases(seed: int, n: int):
    rng = random.Random(seed)
    # expert and imitation_coef are valid only together: tests/test_expert_guidance.py generates those
    paired = ("partition_coef", "expert", "imitation_coef")
    # reward_credit's valid values depend on the task: tests/test_reward_credit.py generates those
    fields = (
        [("algo", k, f, False) for k, f in ALGO_FIELDS.items() if k not in paired]
        + [("algo", k, f, True) for k, f in SAC_FIELDS.items() if k != "partition_coef"]
        + [("zoo", k, f, off) for k, f in ZOO_FIELDS.items() if k != "reward_credit" for off in (False, True)]
        + [("policy", k, f, False) for k, f in POLICY_FIELDS.items() if _settable(k, False)]
        + [("policy", k, f, True) for k, f in SAC_POLICY_FIELDS.items() if _settable(k, True)]
    )
    for _ in range(n):
        where, key, field, off_policy = rng.choice(fields)
        good = rng.random() < 0.4
        value = _valid(field, rng) if good else _invalid(field, rng)
        section = yaml.safe_load(yaml.safe_dump(SAC_BASE if off_policy else BASE))
        algo = "hepn-sac" if off_policy else "hepn"
        if where == "policy":
            algo, _ = _policy_for(key, off_policy)
            if not {"hidden_dim", "message_dim"} <= _policy_params(ALGOS[algo]):  # an MLP (or ESP)
                section["policy_kwargs"] = {}
            section["policy_kwargs"][key] = value
            if (key, value) in (("residual_hierarchy", True), ("cluster_scalars", False)):  # neighbour readout only
                section["policy_kwargs"]["readout"] = "neighbours"
        else:
            section[key] = value
        yield algo, key, value, good, section


def _write(tmp_path, section, algo: str):
    path = tmp_path / "c.yml"
    path.write_text(yaml.safe_dump({"rendezvous_v0": {algo: section}}, allow_unicode=True))
    return path


def test_every_constructor_argument_has_a_declared_field() -> None:
    harness = {
        "self",
        "policy",
        "env",
        "policy_kwargs",
        "verbose",
        "seed",
        "device",
        "tensorboard_log",
        "_init_setup_model",
        "rollout_buffer_class",
        "rollout_buffer_kwargs",
    }
    for name in inspect.signature(HEPNPPO.__init__).parameters:
        assert name in ALGO_FIELDS or name in harness, name
    # HEPNSAC: noise objects, the buffer's class and its memory variant are not config values
    sac_harness = harness | {"action_noise", "replay_buffer_class", "replay_buffer_kwargs", "optimize_memory_usage"}
    for name in inspect.signature(HEPNSAC.__init__).parameters:
        assert name in SAC_FIELDS or name in sac_harness, name
    built_by_harness = {
        "self",
        "observation_space",
        "action_space",
        "lr_schedule",
        "layout",
        "critic_lr_schedule",
        "use_sde",
        "kwargs",
    }
    for spec in ALGOS.values():
        for cls in inspect.getmro(spec.policy_class):
            if "__init__" in vars(cls) and cls.__module__.startswith("sb3_hepn"):
                for name in inspect.signature(cls.__init__).parameters:
                    assert name in spec.policy_fields or name in built_by_harness, f"{cls.__name__}.{name}"


@pytest.mark.parametrize("seed", range(4))
def test_generated_values_are_accepted_or_refused_in_one_line(tmp_path, seed) -> None:
    for algo, key, value, good, section in _cases(seed, 120):
        path = _write(tmp_path, section, algo)
        try:
            config = load_config(path, "rendezvous", algo)
        except ConfigError as error:
            message = str(error)
            assert not good, f"{key}={value!r} was refused: {message}"
            assert "\n" not in message and str(path) in message and key in message, message
        else:
            assert good, f"{key}={value!r} was accepted"
            assert config.n_timesteps >= 1


def _at_start(value) -> tuple:
    """A setting at progress 1 and half way: a schedule's values (SB3 wraps a float clip range in one)."""
    return (value(1.0), value(0.5)) if callable(value) else (value, value)


def _check_acts(model) -> None:
    """The model acts on its env's rows: finite deterministic actions inside the box, the same from the
    local rows alone, finite means (the clipped means are the actions, except for GCS, whose evaluation
    draws the DAG again), one finite value and log-likelihood per row (HEPNSAC: one finite Q per critic
    and row, and finite log-probabilities of its own samples)."""
    obs = model.env.reset()
    rows, low, high = model.env.num_envs, model.action_space.low, model.action_space.high
    actions, _ = model.predict(obs, deterministic=True)
    assert actions.shape == (rows, 2) and np.isfinite(actions).all()
    assert (low <= actions).all() and (actions <= high).all()
    local = model.policy.predict_local(obs[:, model.policy.layout.actor_slice])
    np.testing.assert_allclose(local, actions, atol=1e-6)
    if isinstance(model, HEPNSAC):
        with th.no_grad():
            observations = model.policy.obs_to_tensor(obs)[0]
            sampled, log_prob = model.actor.action_log_prob(observations)
            q_values = model.critic(observations, sampled)
        assert sampled.shape == (rows, 2) and th.isfinite(log_prob).all() and log_prob.shape == (rows,)
        assert len(q_values) == model.policy.n_critics and all(
            q.shape == (rows, 1) and th.isfinite(q).all() for q in q_values
        )
        return
    with th.no_grad():
        evaluation = model.policy.evaluate_actions_normalized(model.policy.obs_to_tensor(obs)[0], th.as_tensor(actions))
    means = evaluation.mean_actions.numpy()
    assert means.shape == (rows, 2) and np.isfinite(means).all()
    if not isinstance(model.policy, GCSPolicy):
        np.testing.assert_allclose(actions, np.clip(means, low, high), atol=1e-5)
    assert evaluation.values.shape == (rows, 1) and th.isfinite(evaluation.values).all()
    assert evaluation.log_prob.shape == (rows,) and th.isfinite(evaluation.log_prob).all()


def _held(model, name: str):
    """The setting ``name`` as the model holds it (SB3's SAC turns some into other forms)."""
    if name == "train_freq" and isinstance(model, HEPNSAC):
        return model.train_freq.frequency
    return getattr(model, name)


def _same_setting(model, name: str, value) -> bool:
    if isinstance(model, HEPNSAC) and name == "target_entropy" and value == "auto":
        return model.target_entropy == -2.0  # SB3's -dim(A)
    if isinstance(value, str):  # HEPNSAC's ent_coef "auto" / "auto_<x>", kept as given
        return _held(model, name) == value
    return _at_start(_held(model, name)) == pytest.approx(_at_start(value))


def test_accepted_values_build_a_model(tmp_path) -> None:
    built, off_policy = 0, 0
    for algo, key, _, good, section in _cases(99, 400):
        # the sizes (memory and time) are the resource tests'; HEPNSAC's buffer_size is kept small
        if not good or key in ("n_envs", "n_steps", "batch_size", "n_timesteps", "gradient_chunk_size", "buffer_size"):
            continue
        config = load_config(_write(tmp_path, section, algo), "rendezvous", algo)
        model = build_model(config, seed=0)  # the constructors take what the schema accepts
        # ... and use it: the method's policy, every setting of the file held by the model or its policy
        assert type(model.policy) is ALGOS[algo].policy_class and model.env.num_envs == config.n_envs * 2
        for name, value in config.algo_kwargs.items():
            assert _same_setting(model, name, value), (algo, name, value)
        sde = {"use_sde": False} if isinstance(model, HEPNSAC) else {}  # SB3's SAC passes it on
        fixed = ALGOS[algo].policy_fixed  # what the method sets (egnn-sac's network)
        assert model.policy_kwargs == {**config.policy_kwargs, **fixed, "layout": model.env.layout, **sde}
        if key in config.policy_kwargs:
            assert getattr(model.policy, key) == config.policy_kwargs[key], (algo, key)
        _check_acts(model)
        built += 1
        off_policy += ALGOS[algo].off_policy
        if built >= 16 and off_policy >= 4:  # enough of both kinds
            break
    assert built >= 16 and off_policy >= 4, (built, off_policy)


@pytest.mark.parametrize("seed", range(3))
def test_generated_malformed_files_are_one_line_exit_2(tmp_path, capsys, seed) -> None:
    rng = np.random.default_rng(seed)
    marker = tmp_path / "pwned"
    makers = [
        lambda: rng.integers(0, 256, rng.integers(1, 400), dtype=np.uint8).tobytes(),
        lambda: b"rendezvous_v0:\n  hepn: {n_timesteps: 10, note: '" + bytes([0xC3, 0x28]) + b"'}\n",
        lambda: ("a: " + "[" * int(rng.integers(40, 3000)) + "]" * 3000).encode(),
        lambda: (
            f"rendezvous_v0:\n  hepn:\n    n_timesteps: 10\n    n_steps: {rng.integers(1, 9)}\n"
            "    n_steps: 4\n".encode()
        ),
        lambda: f"rendezvous_v0: !!python/object/apply:os.system ['touch {marker}']\n".encode(),
        lambda: b"rendezvous_v0:\n  hepn: !!python/name:os.system\n",
        lambda: rng.choice(["- 1\n- 2\n", "42\n", "'text'\n", "null\n", "{}\n: x\n"]).encode(),
        lambda: b"rendezvous_v0: {hepn: {n_timesteps: " + str(rng.integers(1, 9)).encode() + b", policy: [x]}}\n",
    ]
    for case in range(40):
        path = tmp_path / f"f{case}.yml"
        path.write_bytes(makers[case % len(makers)]())
        code = main(["train", "--task", "rendezvous", "--config", str(path), "--runs", str(tmp_path / "runs")])
        err = capsys.readouterr().err
        assert code == 2 and err.startswith("error: ") and err.count("\n") == 1 and str(path) in err, (case, err)
    assert not marker.exists()


def test_resource_limits_fail_fast(tmp_path) -> None:
    for changes, message in (
        ({"n_envs": 1024, "env_kwargs": {"n_agents": 100}}, "n_agents must be at most 64"),
        ({"n_steps": 1_000_000, "n_envs": 64}, "GB"),
    ):
        section = {**BASE, **changes}
        with pytest.raises(ConfigError, match=message):
            load_config(_write(tmp_path, section, "hepn"), "rendezvous", "hepn")


def test_residual_hierarchy_and_cluster_scalars_go_with_the_neighbour_readout(tmp_path) -> None:
    """Every combination of ``residual_hierarchy``, ``cluster_scalars`` and ``readout`` in a file, for
    methods that leave them free and for ones that fix the readout: ``residual_hierarchy: true`` or
    ``cluster_scalars: false`` without the neighbour readout is refused at load time in one line
    naming both keys, the others build with the settings asked for."""
    rng = random.Random(5)
    for _ in range(32):
        algo = rng.choice(["hepn", "hepn-knn", "hepn-nbr", "hepn-sac"])
        section = yaml.safe_load(yaml.safe_dump(SAC_BASE if ALGOS[algo].off_policy else BASE))
        kwargs = section.setdefault("policy_kwargs", {})
        for key in ("residual_hierarchy", "cluster_scalars"):
            if rng.random() < 0.6:
                kwargs[key] = rng.random() < 0.5
        if "readout" not in ALGOS[algo].policy_fixed and rng.random() < 0.7:
            kwargs["readout"] = rng.choice(["eq17", "neighbours"])
        readout = {**kwargs, **ALGOS[algo].policy_fixed}.get("readout", "eq17")
        refused = [
            key for key, needs in (("residual_hierarchy", True), ("cluster_scalars", False)) if kwargs.get(key) is needs
        ]
        if refused and readout != "neighbours":
            with pytest.raises(
                ConfigError, match=f"{refused[0]}: {str(kwargs[refused[0]]).lower()} needs readout: neighbours"
            ) as info:
                load_config(_write(tmp_path, section, algo), "rendezvous", algo)
            assert "\n" not in str(info.value) and f"{algo}" in str(info.value) and "readout" in str(info.value)
        else:
            config = load_config(_write(tmp_path, section, algo), "rendezvous", algo)
            model = build_model(config, seed=0)
            assert model.policy.residual_hierarchy is kwargs.get("residual_hierarchy", False)
            assert model.policy.cluster_scalars is kwargs.get("cluster_scalars", True)


def test_a_method_s_own_policy_arguments_cannot_be_overridden(tmp_path) -> None:
    fixed = [(algo, key, value) for algo, spec in ALGOS.items() for key, value in spec.policy_fixed.items()]
    assert fixed  # the HEPN partition variants
    assert {key for algo, key, _ in fixed if ALGOS[algo].off_policy} == {"network", "q_form"}  # HEPNSAC's
    for algo, key, value in fixed:
        base = SAC_BASE if ALGOS[algo].off_policy else BASE
        section = yaml.safe_load(yaml.safe_dump(base))
        section["policy_kwargs"][key] = "gaussian" if value != "gaussian" else "none"
        with pytest.raises(ConfigError, match=f"policy_kwargs.{key}: fixed to {value!r} by the method {algo!r}"):
            load_config(_write(tmp_path, section, algo), "rendezvous", algo)
        config = load_config(_write(tmp_path, yaml.safe_load(yaml.safe_dump(base)), algo), "rendezvous", algo)
        assert key not in config.policy_kwargs  # the method adds it when it builds the model

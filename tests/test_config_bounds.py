"""Seeded generators of bad input: no file or command line keeps the tools busy, and every refusal is
one bounded line.

Each category is many cases from a seeded ``np.random.default_rng``: yaml alias bombs of random
shapes, long strings and long integers at random keys, numbers written as strings (YAML 1.1 reads
``1e-3`` as one), overrides that must be blamed on their option, every wrong (method, policy) pair,
optimizer arguments the optimizer refuses, env arguments beyond the harness's limits, and bad seeds
in a run's ``config.yml``. A refusal through ``sb3_hepn.run.cli.main`` is exit status 2, exactly
one stderr line of at most ``MAX_MESSAGE_CHARS`` characters after ``error: ``, no traceback, within
:data:`CASE_SECONDS` of CPU time (and :data:`WAIT_SECONDS` of wall-clock time), and nothing written
under the run folder.
"""

from __future__ import annotations

import inspect
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
import yaml

from envs import TASKS
from sb3_hepn.run.algos import ALGOS
from sb3_hepn.run.cli import main
from sb3_hepn.run.config import (
    ENV_LIMITS,
    MAX_AGENTS,
    MAX_CYCLES,
    MAX_ENTITIES,
    MAX_EXPANDED_NODES,
    MAX_INT_DIGITS,
    MAX_MESSAGE_CHARS,
    MAX_SEED,
    PRESETS,
    ConfigError,
    default_config,
    load_config,
    parse_overrides,
    read_run_config,
)
from sb3_hepn.run.schema import ALGO_FIELDS, MAX_REPR_CHARS, POLICY_FIELDS, SAC_FIELDS, ZOO_FIELDS, Field, short_repr

ROOT = Path(__file__).resolve().parents[1]
#: the most CPU seconds one refusal (or one accepted config) may take: the work it does, which other
#: processes on a shared machine do not change
CASE_SECONDS = 2.0
#: the most wall-clock seconds it may take: catches a wait (a hang on a file or a lock), with room
#: for a loaded machine
WAIT_SECONDS = 10.0
PREFIX = "error: "
#: the section every generated file starts from (a tiny, valid run), as yaml text by key
BASE = {"n_timesteps": "1000", "n_envs": "1", "env_kwargs": "{n_agents: 2, max_cycles: 8}", "n_steps": "8"}
#: methods whose policy takes a policy argument, without settings the method fixes
FREE = [name for name, spec in ALGOS.items() if not spec.fixed]


def _section(**lines: str) -> str:
    """The lines of a method section: :data:`BASE` with ``lines`` (yaml text) instead or added."""
    return "".join(f"    {key}: {text}\n" for key, text in {**BASE, **lines}.items())


def _section_of(algo: str, **lines: str) -> str:
    """:func:`_section` for the method ``algo``: an off-policy one (HEPNSAC) has a small replay
    buffer instead of the rollout's ``n_steps``."""
    if not ALGOS[algo].off_policy:
        return _section(**lines)
    base = {**{k: v for k, v in BASE.items() if k != "n_steps"}, "buffer_size": "1000"}
    return "".join(f"    {key}: {text}\n" for key, text in {**base, **lines}.items())


def _flow(value: Any) -> str:
    """``value`` as one line of flow-style yaml."""
    return yaml.safe_dump(value, default_flow_style=True, width=math.inf).strip()


class _Clock:
    """CPU and wall-clock time since it was made; :meth:`check` bounds both (a refusal is quick)."""

    def __init__(self) -> None:
        self.cpu, self.wall = time.process_time(), time.perf_counter()

    def check(self, context: object = "") -> None:
        cpu, wall = time.process_time() - self.cpu, time.perf_counter() - self.wall
        assert cpu < CASE_SECONDS and wall < WAIT_SECONDS, (cpu, wall, context)


def _refused(capsys, args: list[str], runs: Path) -> str:
    """Run the command line: exit 2, one bounded line, no traceback, fast, nothing written; the message."""
    runs.mkdir(exist_ok=True)
    clock = _Clock()
    code = main(args)
    clock.check(args)
    out, err = capsys.readouterr()
    assert code == 2, (code, err[:300])
    assert err.startswith(PREFIX) and err.endswith("\n") and err.count("\n") == 1, err[:300]
    assert len(err) - 1 <= len(PREFIX) + MAX_MESSAGE_CHARS, len(err)
    assert "Traceback" not in out + err, err[:300]
    assert not any(runs.iterdir()), list(runs.iterdir())
    return err[len(PREFIX) : -1]


def _train(runs: Path, *extra: str, task: str = "rendezvous", algo: str = "hepn") -> list[str]:
    return ["train", "--task", task, "--algo", algo, "-f", str(runs), "--no-progress", *extra]


def _timed_error(fn, *args: Any) -> str:
    """``fn(*args)`` raises a bounded one-line ConfigError, fast; its message."""
    clock = _Clock()
    with pytest.raises(ConfigError) as info:
        fn(*args)
    clock.check(info.value)
    message = str(info.value)
    assert "\n" not in message and len(message) <= MAX_MESSAGE_CHARS, message[:300]
    return message


def _policy_args(algo: str) -> set[str]:
    names: set[str] = set()
    for cls in inspect.getmro(ALGOS[algo].policy_class):
        if "__init__" in vars(cls):
            names |= set(inspect.signature(cls.__init__).parameters)
    return names


def _method_for(key: str, rng: np.random.Generator) -> str:
    """A method (without fixed settings) whose policy takes the policy argument ``key``."""
    methods = [name for name in FREE if key in _policy_args(name)]
    assert methods, key
    return methods[int(rng.integers(len(methods)))]


# ------------------------------------------------------------------ 1. alias bombs
def _bomb(rng: np.random.Generator) -> tuple[str, int]:
    """A flow-style "billion laughs" of random width, depth and shape: a list whose items anchor
    each level, the last item the top level; and the expanded size of the top level."""
    width, depth, mapping = int(rng.integers(2, 13)), int(rng.integers(3, 13)), bool(rng.random() < 0.5)

    def level(items: list[str]) -> str:
        return "{" + ", ".join(f"k{i}: {v}" for i, v in enumerate(items)) + "}" if mapping else f"[{', '.join(items)}]"

    parts, size = [f"&l0 {level(['x'] * width)}"], 1 + width * (2 if mapping else 1)
    for d in range(1, depth):
        parts.append(f"&l{d} {level([f'*l{d - 1}'] * width)}")
        size = 1 + width * (size + (1 if mapping else 0))
    return f"[{', '.join(parts)}, *l{depth - 1}]", size


def test_alias_bombs_are_refused_at_once(tmp_path, capsys) -> None:
    rng = np.random.default_rng(1)
    keys = ["n_epochs", "policy_kwargs", "env_kwargs", "learning_rate", "notes"]
    bombs = 0
    for case in range(200):
        bomb, size = _bomb(rng)
        key, runs = keys[int(rng.integers(len(keys)))], tmp_path / f"runs{case}"
        place = case % 4
        if place == 0:  # in a file, the anchors in a key of their own
            path = tmp_path / f"bomb{case}.yml"
            path.write_text(f"bombs: {bomb}\nrendezvous_v0:\n  hepn:\n{_section(**{key: '1'})}")
            message = _refused(capsys, _train(runs, "--config", str(path)), runs)
            assert str(path) in message
        elif place == 1:  # in a file, at a key of the section
            path = tmp_path / f"bomb{case}.yml"
            path.write_text(f"rendezvous_v0:\n  hepn:\n{_section(**{key: bomb})}")
            message = _refused(capsys, _train(runs, "--config", str(path)), runs)
            assert str(path) in message
        elif place == 2:  # a --hyperparams value
            message = _refused(capsys, _train(runs, "--hyperparams", f"{key}:{bomb}"), runs)
            assert message.startswith("--hyperparams")
        else:  # an --env-kwargs value
            message = _refused(capsys, _train(runs, "--env-kwargs", f"visual_range:{bomb}"), runs)
            assert message.startswith("--env-kwargs")
        if size > MAX_EXPANDED_NODES:
            assert f"more than {MAX_EXPANDED_NODES:,} values" in message, message
            bombs += 1
        elif 3 * size < MAX_EXPANDED_NODES:  # small: refused for what it is, not for its size
            assert "values" not in message, message
    assert bombs >= 100


def test_alias_bombs_in_a_run_config(tmp_path) -> None:
    rng = np.random.default_rng(7)
    for case in range(100):
        bomb, size = _bomb(rng)
        run = tmp_path / f"run{case}"
        run.mkdir()
        (run / "config.yml").write_text(f"task: rendezvous\nalgo: hepn\nseed: 0\nenv_kwargs: {{}}\nconfig: {bomb}\n")
        if size > MAX_EXPANDED_NODES:
            message = _timed_error(read_run_config, run)
            assert str(run / "config.yml") in message and f"{MAX_EXPANDED_NODES:,} values" in message
        elif 3 * size < MAX_EXPANDED_NODES:
            assert read_run_config(run)["task"] == "rendezvous"


def test_self_referencing_aliases_are_refused(tmp_path, capsys) -> None:
    rng = np.random.default_rng(3)
    for case in range(100):
        inner = ", ".join(["1"] * int(rng.integers(0, 4)) + ["*a"] + ["2"] * int(rng.integers(0, 4)))
        text = f"&a [{inner}]" if case % 2 else f"&a {{k: [{inner}]}}"
        runs = tmp_path / f"runs{case}"
        message = _refused(capsys, _train(runs, "--hyperparams", f"policy_kwargs:{text}"), runs)
        assert message.startswith("--hyperparams policy_kwargs") and "own anchor" in message, message


# ------------------------------------------------------------------ 2. long values
def _long_string(rng: np.random.Generator) -> str:
    return rng.integers(97, 123, int(rng.integers(10_000, 1_000_000)), dtype=np.uint8).tobytes().decode()


def _long_int(rng: np.random.Generator) -> str:
    digits = rng.integers(0, 10, int(rng.integers(MAX_INT_DIGITS + 1, 20_001)), dtype=np.uint8) + ord("0")
    return str(int(rng.integers(1, 10))) + digits.tobytes().decode()[1:]


@pytest.mark.parametrize("kind", ["string", "integer"])
def test_long_values_give_short_messages(tmp_path, capsys, kind) -> None:
    rng = np.random.default_rng(11 if kind == "string" else 12)
    section_keys = ["n_epochs", "ent_coef", "policy", "expert", "learning_rate", "unknown_key"]
    for case in range(100):
        value = _long_string(rng) if kind == "string" else _long_int(rng)
        scalar = f"'{value}'" if kind == "string" else value
        key, runs, place = section_keys[int(rng.integers(len(section_keys)))], tmp_path / f"runs{case}", case % 6
        path = tmp_path / f"long{case}.yml"
        if place == 0:  # a section's value
            path.write_text(f"rendezvous_v0:\n  hepn:\n{_section(**{key: scalar})}")
        elif place == 1:  # a policy or env argument's value
            mapping, name = [("policy_kwargs", "hidden_dim"), ("env_kwargs", "spawn"), ("policy_kwargs", "pooling")][
                int(rng.integers(3))
            ]
            path.write_text(f"rendezvous_v0:\n  hepn:\n{_section(**{mapping: f'{{{name}: {scalar}}}'})}")
        elif place == 2:  # a key
            path.write_text(f"rendezvous_v0:\n  hepn:\n{_section()}    {scalar}: 1\n")
        if place <= 2:
            message = _refused(capsys, _train(runs, "--config", str(path)), runs)
            assert str(path) in message
        elif place == 3:
            message = _refused(capsys, _train(runs, "--hyperparams", f"{key}:{scalar}"), runs)
            assert message.startswith("--hyperparams")
        elif place == 4:
            message = _refused(capsys, _train(runs, "--env-kwargs", f"spawn:{scalar}"), runs)
            assert message.startswith("--env-kwargs")
        else:  # a long key on the command line
            name = value if kind == "string" else "k" + value
            message = _refused(capsys, _train(runs, "--hyperparams", f"{name}:1"), runs)
            assert message.startswith("--hyperparams")
        if kind == "integer" and place != 5:  # a plain key is at most 1024 characters in yaml
            assert "digits" in message or (place == 2 and "not valid yaml" in message), message


def test_keys_of_any_type_are_one_line(tmp_path, capsys) -> None:
    rng = np.random.default_rng(13)
    keys = ["1", "-2.5", "true", "null", "~", ".inf", "2001-01-01", "[1, 2]", "{a: 1}", "''", "x", "0x1f"]
    for case in range(100):
        key = keys[int(rng.integers(len(keys)))]
        entry = f"? {key}\n  : 1\n" if key.startswith(("[", "{")) else f"{key}: 1\n"
        place, runs = case % 4, tmp_path / f"runs{case}"
        path = tmp_path / f"keys{case}.yml"
        if place == 0:  # beside the env ids, with a string one (sorting mixed keys must not fail)
            text = f"{entry}zz_unknown: 1\nrendezvous_v0:\n  hepn:\n{_section()}"
        elif place == 1:  # beside the method sections
            text = f"rendezvous_v0:\n  zz_unknown: 1\n  hepn:\n{_section()}  " + entry.replace("\n  :", "\n    :")
        else:  # in the section, or in its env arguments
            inner = key if not key.startswith(("[", "{")) else "? " + key
            lines = {"env_kwargs": f"{{{inner}: 1}}"} if place == 3 else {}
            text = f"rendezvous_v0:\n  hepn:\n{_section(**lines)}" + ("" if lines else f"    {inner}: 1\n")
        path.write_text(text)
        message = _refused(capsys, _train(runs, "--config", str(path)), runs)
        assert str(path) in message, message


def test_config_error_and_short_repr_are_bounded() -> None:
    rng = np.random.default_rng(5)
    for _ in range(200):
        n = int(rng.integers(0, 200_000))
        text = rng.integers(32, 127, n, dtype=np.uint8).tobytes().decode()
        if n and rng.random() < 0.5:  # line breaks anywhere
            text = "\n".join(text[i : i + 997] for i in range(0, n, 997))
        message = str(ConfigError(f"some/file.yml: key: {text}"))
        assert "\n" not in message and len(message) <= MAX_MESSAGE_CHARS
        assert message.startswith("some/file.yml: key:")
        if len(text) > MAX_MESSAGE_CHARS:
            assert " ... " in message and message.endswith(" ".join(text.splitlines())[-50:])
        value: Any = [text, {"k": 10 ** int(rng.integers(1, 4000))}, rng.random()] if rng.random() < 0.5 else text
        assert len(short_repr(value)) <= MAX_REPR_CHARS


# ------------------------------------------------------------------ 3. numbers written as strings
NUMERIC = sorted(
    [("algo", k, f) for k, f in ALGO_FIELDS.items() if f.kind in ("int", "float", "schedule")]
    + [("sac", k, f) for k, f in SAC_FIELDS.items() if f.kind in ("int", "count", "float", "schedule", "auto")]
    + [("zoo", k, f) for k, f in ZOO_FIELDS.items() if f.kind in ("int", "count")]
    + [("policy", k, f) for k, f in POLICY_FIELDS.items() if f.kind in ("int", "float")],
    key=lambda item: item[1],
)
NUMERIC = [item for item in NUMERIC if item[1] not in ("expert", "imitation_coef")]  # paired: see _check_expert


def _algo_for(where: str, key: str, rng: np.random.Generator) -> str:
    """The method a generated case sets ``key`` of: one whose policy takes it, HEPNSAC's
    hepn-sac for its own fields (``"sac"``), else hepn."""
    return _method_for(key, rng) if where == "policy" else "hepn-sac" if where == "sac" else "hepn"


def _in_range(field: Field, number: float) -> bool:
    low_ok = number > field.low if field.open_low else number >= field.low
    return low_ok and number <= min(field.high, 1e4)  # small enough for the rollout buffer's limit


def _number_text(field: Field, rng: np.random.Generator) -> str:
    """A number literal that PyYAML may read as a string (``1e-3``, ``5E-4``, ``+2.5e-2``, ``3e2``),
    inside the field's range (and integral for an integer field)."""
    integral = field.kind in ("int", "count")
    for _ in range(1000):
        m, f = int(rng.integers(1, 10)), int(rng.integers(0, 10))
        e = int(rng.integers(0, 4)) if integral else int(rng.integers(-8, 4))
        sign = "-" if field.low < 0 and rng.random() < 0.3 else ""
        form = int(rng.integers(4))
        if form == 0:
            text = f"{sign}{m}e{e}"
        elif form == 1:
            text = f"{sign}{m}E{e}"
        elif form == 2:
            text = f"{sign or '+'}{m}.{f}e{e + (1 if integral else 0)}"
        else:
            text = f"{sign}{m}e+{e}" if e >= 0 else f"{sign}{m}e{e}"
        if _in_range(field, float(text)):
            return text
    raise AssertionError(field)


def test_numbers_written_as_strings_are_numbers(tmp_path) -> None:
    rng = np.random.default_rng(21)
    for case in range(160):
        where, key, field = NUMERIC[int(rng.integers(len(NUMERIC)))]
        text = _number_text(field, rng)
        algo = _algo_for(where, key, rng)
        lin = field.kind == "schedule" and rng.random() < 0.3
        written = f"lin_{text}" if lin else text
        entry = f"policy_kwargs:{{{key}: {written}}}" if where == "policy" else f"{key}:{written}"
        clock = _Clock()
        if case % 2:  # on the command line
            config = load_config(default_config("rendezvous"), "rendezvous", algo, parse_overrides([entry], "x"))
        else:  # in a file, a plain scalar
            path = tmp_path / f"n{case}.yml"
            lines = {"policy_kwargs": f"{{{key}: {written}}}"} if where == "policy" else {key: written}
            path.write_text(f"rendezvous_v0:\n  {algo}:\n{_section_of(algo, **lines)}")
            config = load_config(path, "rendezvous", algo)
        clock.check(entry)
        if where == "policy":
            got = config.policy_kwargs[key]
        else:
            got = getattr(config, key) if where == "zoo" else config.algo_kwargs[key]
        if lin:
            assert got.start == float(text), (key, text)
        elif field.kind in ("int", "count"):
            assert type(got) is int and got == int(float(text)), (key, text, got)
        else:
            assert type(got) is float and got == float(text), (key, text, got)


def test_env_numbers_written_as_strings_are_numbers() -> None:
    rng = np.random.default_rng(22)
    keys = ["dt", "visual_range", "spawn_radius", "action_penalty", "spawn_angle"]
    for _ in range(100):
        key = keys[int(rng.integers(len(keys)))]
        text = f"{int(rng.integers(1, 10))}{rng.choice(['e', 'E'])}{int(rng.integers(-2, 1))}"
        overrides = {"env_kwargs": parse_overrides([f"{key}:{text}"], "--env-kwargs")}
        config = load_config(default_config("rendezvous"), "rendezvous", "hepn", overrides)
        assert config.env_kwargs[key] == float(text)
    config = load_config(default_config("rendezvous"), "rendezvous", "hepn", {"env_kwargs": {"n_agents": "8e0"}})
    assert config.env_kwargs["n_agents"] == 8 and type(config.env_kwargs["n_agents"]) is int


def test_nan_inf_and_bad_number_strings_are_refused(tmp_path, capsys) -> None:
    rng = np.random.default_rng(23)
    bad = ["nan", "NaN", ".nan", "inf", "-inf", ".inf", "-.inf", "1e999", "-1e999", "1e", "e3", "1.2.3", "0x1p3"]
    for case in range(120):
        where, key, field = NUMERIC[int(rng.integers(len(NUMERIC)))]
        text = bad[int(rng.integers(len(bad)))]
        if field.kind in ("int", "count") and rng.random() < 0.3:
            text = f"{int(rng.integers(1, 10))}.5e0"  # not integral
        algo = _algo_for(where, key, rng)
        runs = tmp_path / f"runs{case}"
        entry = f"policy_kwargs:{{{key}: {text}}}" if where == "policy" else f"{key}:{text}"
        message = _refused(capsys, _train(runs, "--hyperparams", entry, algo=algo), runs)
        label = f"--hyperparams policy_kwargs.{key}" if where == "policy" else f"--hyperparams {key}"
        assert message.startswith(f"{label}: expected"), message


# ------------------------------------------------------------------ 3b. the option is named, not the file
WRONG = {
    "int": ["five", "[1]", "{a: 1}", "true", "-1e999", "2.5"],
    "count": ["five", "[1]", "true", "0", "2.5"],
    "float": ["five", "[1]", "{a: 1}", "true", "nan", "1e999"],
    "schedule": ["five", "lin_x", "lin_nan", "[0.1]", "nan"],
    "bool": ["yes_please", "2", "1.0", "'true'"],
    "choice": ["Mean", "3", "[mean]"],
    "widths": ["[0]", "[-3]", "[1.5]", "big", "{pi: [8]}"],
    "activation": ["relu", "os.system", "3"],
    "optimizer": ["adam", "torch.optim.Adam", "[Adam]"],
    "optimizer_kwargs": ["{lr: 0.1}", "{eps: small}", "[1]", "eps"],
}


def test_bad_overrides_name_the_option(tmp_path, capsys) -> None:
    rng = np.random.default_rng(31)
    fields = [("algo", k, f) for k, f in ALGO_FIELDS.items() if k not in ("expert", "imitation_coef")]
    fields += [("zoo", k, f) for k, f in ZOO_FIELDS.items()] + [("policy", k, f) for k, f in POLICY_FIELDS.items()]
    env_bad = [
        ("n_agents", "0"),
        ("n_agents", "2.5"),
        ("dt", "-1"),
        ("dt", "fast"),
        ("visual_range", "nan"),
        ("spawn", "square"),
        ("n_agentz", "3"),
        ("max_cycles", "[8]"),
        ("render_mode", "human"),
    ]
    for case in range(150):
        runs, task = tmp_path / f"runs{case}", TASKS[int(rng.integers(len(TASKS)))]
        shipped = str(default_config(task))
        if case % 3 == 0:
            key, text = env_bad[int(rng.integers(len(env_bad)))]
            message = _refused(capsys, _train(runs, "--env-kwargs", f"{key}:{text}", task=task), runs)
            assert message.startswith("--env-kwargs: ") and key in message, message
        else:
            where, key, field = fields[int(rng.integers(len(fields)))]
            options = WRONG[field.kind]
            text = options[int(rng.integers(len(options)))]
            algo = _algo_for(where, key, rng)
            entry = f"policy_kwargs:{{{key}: {text}}}" if where == "policy" else f"{key}:{text}"
            message = _refused(capsys, _train(runs, "--hyperparams", entry, task=task, algo=algo), runs)
            label = f"--hyperparams policy_kwargs.{key}" if where == "policy" else f"--hyperparams {key}"
            assert message.startswith(label), message
        assert shipped not in message and "zoo_configs" not in message, message


def test_overrides_that_break_a_pair_name_the_option(tmp_path, capsys) -> None:
    runs = tmp_path / "runs"
    for pair_breaker in ("expert:null", "imitation_coef:0.0"):  # the teacher preset's pair, half undone
        args = _train(runs, "--preset", "teacher", "--hyperparams", pair_breaker, task="resource_collection")
        message = _refused(capsys, args, runs)
        assert message.startswith("--hyperparams: expert and imitation_coef go together"), message
    message = _refused(capsys, _train(runs, "--hyperparams", "imitation_coef:5.0", task="resource_collection"), runs)
    assert message.startswith("--hyperparams: expert and imitation_coef go together"), message
    message = _refused(capsys, _train(runs, "--hyperparams", "n_epochz:1"), runs)
    assert message == "--hyperparams: unknown key 'n_epochz'", message
    message = _refused(capsys, _train(runs, "--hyperparams", "policy_kwargs:{hiden_dim: 3}"), runs)
    assert message == "--hyperparams policy_kwargs: unknown key 'hiden_dim'", message


def test_the_teacher_preset_under_random_overrides(tmp_path, capsys) -> None:
    """``--preset teacher`` with random tasks, methods and overrides: a task without the teacher, or
    a method without HEPNPPO's imitation term, is refused first; overrides that leave an expert
    without ``imitation_coef > 0`` (or the reverse) are refused naming ``--hyperparams``; every
    other case loads, each override winning and the preset's own value for every key not given."""
    from sb3_hepn.ppo import HEPNPPO

    rng = np.random.default_rng(61)
    teacher = PRESETS["teacher"]
    choices = {
        "expert": (None, "smooth_assign_and_go"),
        "imitation_coef": (0.0, 1.0, 5.0),
        "ent_coef": (0.0, 0.01),
        "n_timesteps": (1000, 50000),
        "reward_credit": ("team", "difference"),
    }
    outcomes = set()
    for case in range(200):
        task = "resource_collection" if rng.random() < 0.7 else TASKS[int(rng.integers(len(TASKS)))]
        algo = list(ALGOS)[int(rng.integers(len(ALGOS)))] if rng.random() < 0.3 else "hepn"
        keys = rng.choice(list(choices), size=int(rng.integers(0, 4)), replace=False)
        overrides = {str(k): choices[k][int(rng.integers(len(choices[k])))] for k in keys}
        merged = {k: overrides.get(k, teacher[k]) for k in choices}
        if not issubclass(ALGOS[algo].algorithm, HEPNPPO):
            expected, outcome = f"--preset teacher: the teacher's imitation term is HEPNPPO's; {algo} trains", "trainer"
        elif task != "resource_collection":
            expected, outcome = (
                f"--preset teacher: its teacher 'smooth_assign_and_go' plays resource_collection; {task} has none",
                "task",
            )
        elif (merged["expert"] is None) != (merged["imitation_coef"] == 0.0):
            expected, outcome = "--hyperparams: expert and imitation_coef go together", "pair"
        else:
            config = load_config(default_config(task), task, algo, overrides, preset="teacher")
            assert (config.n_timesteps, config.reward_credit) == (merged["n_timesteps"], merged["reward_credit"])
            kwargs = config.algo_kwargs
            got = (kwargs.get("expert"), kwargs.get("imitation_coef", 0.0), kwargs["ent_coef"])
            assert got == (merged["expert"], merged["imitation_coef"], merged["ent_coef"]), (overrides, got)
            outcomes.add("loaded")
            continue
        outcomes.add(outcome)
        if case % 4:
            message = _timed_error(load_config, default_config(task), task, algo, overrides, "teacher")
        else:
            pairs = [f"{k}:{'null' if v is None else v}" for k, v in overrides.items()]
            args = _train(tmp_path / f"runs{case}", "--preset", "teacher", task=task, algo=algo)
            message = _refused(capsys, args + (["--hyperparams", *pairs] if pairs else []), tmp_path / f"runs{case}")
        assert message.startswith(expected), (overrides, message)
    assert outcomes == {"trainer", "task", "pair", "loaded"}


# ------------------------------------------------------------------ 4. a method's own policy
def test_every_other_policy_is_refused_with_its_method(tmp_path, capsys) -> None:
    policies = sorted({spec.policy for spec in ALGOS.values()})
    pairs = [(algo, policy) for algo in ALGOS for policy in policies if policy != ALGOS[algo].policy]
    cases = 0
    for algo, policy in pairs:
        own, trainer = ALGOS[algo].policy, ALGOS[algo].algorithm
        trained = [name for name, spec in ALGOS.items() if spec.policy == policy]
        # the methods of the same trainer (the alias MlpPolicy is mlp's, sb3-ppo's and mlp-sac's),
        # else of the same kind (on- or off-policy), else every method of that policy
        methods = (
            [name for name in trained if ALGOS[name].algorithm is trainer]
            or [name for name in trained if ALGOS[name].off_policy == ALGOS[algo].off_policy]
            or trained
        )
        assert methods and all(ALGOS[name].policy == policy for name in methods)
        expected = f"{algo} trains {own}; {policy} is the method {' or '.join(methods)} (--algo {methods[-1]})"
        for place in ("hyperparams", "section", "defaults"):
            runs = tmp_path / f"runs{cases}"
            if place == "hyperparams":
                message = _refused(capsys, _train(runs, "--hyperparams", f"policy:{policy}", algo=algo), runs)
                assert message == f"--hyperparams policy: {expected}", message
            else:
                path = tmp_path / f"p{cases}.yml"
                shared = _section(policy=policy) if place == "defaults" else _section()
                own = f"\n    policy: {policy}\n" if place == "section" else " {}\n"
                path.write_text(f"rendezvous_v0:\n  defaults:\n{shared}  {algo}:{own}")
                message = _refused(capsys, _train(runs, "--config", str(path), algo=algo), runs)
                assert message == f"{path}: rendezvous_v0.{algo}.policy: {expected}", message
            cases += 1
    assert cases >= 100
    for algo, spec in ALGOS.items():  # the method's own policy, named or not, is fine
        config = load_config(default_config("rendezvous"), "rendezvous", algo, {"policy": spec.policy})
        assert config.policy == spec.policy


def test_shipped_configs_and_grids_are_within_the_limits() -> None:
    for task in TASKS:
        for algo in ALGOS:
            config = load_config(default_config(task), task, algo)
            assert config.env_kwargs.get("n_agents", 4) <= MAX_AGENTS
    for name in ("grid.yml", "grid_guided.yml"):
        grid = yaml.safe_load((ROOT / "benchmarks" / name).read_text())
        defaults = grid["defaults"]
        largest = max(defaults["n_agents"]) * defaults.get("transfer_factor", 1)
        assert largest <= MAX_AGENTS, (name, largest)
        for task, cell in grid["tasks"].items():
            for algo in defaults["methods"]:
                overrides = {**cell.get("hyperparams", {}), "env_kwargs": {"n_agents": largest}}
                overrides["env_kwargs"]["visual_range"] = cell["visual_range"]
                config = load_config(default_config(task), task, algo, overrides, preset="reward_only")
                assert config.env_kwargs["n_agents"] == largest


# ------------------------------------------------------------------ 5. optimizer arguments
def _bad_optimizer_kwargs(rng: np.random.Generator) -> tuple[str, dict[str, Any]]:
    """An optimizer and arguments it refuses, by construction."""
    name = str(rng.choice(["Adam", "AdamW", "SGD", "RMSprop"]))
    params = set(inspect.signature(getattr(th.optim, name).__init__).parameters)
    small = float(rng.uniform(1e-3, 10.0))
    options: list[dict[str, Any]] = [
        {f"zz_{int(rng.integers(1_000_000))}": small},  # not an argument
        {"weight_decay": -small},
    ]
    if "betas" in params:
        beta = [float(rng.uniform(0, 0.99)), float(rng.uniform(0, 0.99))]
        beta[int(rng.integers(2))] = float(rng.choice([1.0 + small, -small]))
        options += [{"betas": beta}, {"eps": -small}, {"betas": [0.9, 0.99, 0.5][: int(rng.choice([1, 3]))]}]
    else:
        options.append({"betas": [0.9, 0.99]})  # SGD and RMSprop take no betas
    if "momentum" in params:
        options.append({"momentum": -small})
    if name == "SGD":
        options += [{"nesterov": True}, {"eps": 1e-8}]
    if name == "RMSprop":
        options.append({"alpha": -small})
    if name in ("Adam", "AdamW"):
        options.append({"momentum": 0.9})
    return name, options[int(rng.integers(len(options)))]


def test_bad_optimizer_kwargs_are_one_line(tmp_path, capsys) -> None:
    rng = np.random.default_rng(41)
    for case in range(120):
        name, kwargs = _bad_optimizer_kwargs(rng)
        algo, runs = FREE[int(rng.integers(len(FREE)))], tmp_path / f"runs{case}"
        policy_kwargs: dict[str, Any] = {"optimizer_kwargs": kwargs}
        if name != "Adam" or case % 2:  # Adam is the default
            policy_kwargs["optimizer_class"] = name
        entry = f"policy_kwargs:{_flow(policy_kwargs)}"
        message = _refused(capsys, _train(runs, "--hyperparams", entry, algo=algo), runs)
        assert message.startswith(f"--hyperparams policy_kwargs.optimizer_kwargs: {name} refuses them ("), message
    for kwargs in ({"eps": "1e-5"}, {"betas": [0.8, "9.9e-1"], "weight_decay": 0}, {"amsgrad": True}):
        overrides = {"policy_kwargs": {"optimizer_kwargs": kwargs}}
        config = load_config(default_config("rendezvous"), "rendezvous", "hepn", overrides)
        assert all(isinstance(v, (bool, int, float, list)) for v in config.policy_kwargs["optimizer_kwargs"].values())


# ------------------------------------------------------------------ 6. env arguments beyond the limits
def test_env_kwargs_beyond_the_limits_fail_before_the_work(tmp_path, capsys) -> None:
    rng = np.random.default_rng(51)
    assert ENV_LIMITS["n_agents"][0] == MAX_AGENTS and ENV_LIMITS["max_cycles"][0] == MAX_CYCLES
    for case in range(120):
        task = TASKS[int(rng.integers(len(TASKS)))]
        keys = ["n_agents", "max_cycles"] + (["n_pools", "n_obstacles"] if task == "resource_collection" else [])
        key = keys[int(rng.integers(len(keys)))]
        limit = {"n_agents": MAX_AGENTS, "max_cycles": MAX_CYCLES}.get(key, MAX_ENTITIES)
        value = int(limit + 1 + rng.integers(0, 10 * limit) if rng.random() < 0.7 else rng.integers(limit + 1, 10**9))
        runs = tmp_path / f"runs{case}"
        if case % 2:
            text = f"{value // 10}e1" if value % 10 == 0 and rng.random() < 0.5 else str(value)
            message = _refused(capsys, _train(runs, "--env-kwargs", f"{key}:{text}", task=task), runs)
            assert message.startswith("--env-kwargs: "), message
        else:
            path = tmp_path / f"env{case}.yml"
            path.write_text(f"{task}_v0:\n  hepn:\n    n_timesteps: 1000\n    env_kwargs: {{{key}: {value}}}\n")
            message = _refused(capsys, _train(runs, "--config", str(path), task=task), runs)
            assert message.startswith(f"{path}: {task}_v0.hepn.env_kwargs: "), message
        assert f"{key} must be at most {limit:,}" in message, message
    for key, (limit, _) in ENV_LIMITS.items():  # the limits themselves are allowed
        task = "resource_collection"
        config = load_config(default_config(task), task, "hepn", {"env_kwargs": {key: limit}, "n_envs": 1})
        assert config.env_kwargs[key] == limit


# ------------------------------------------------------------------ 7. a run's seed
def test_bad_seeds_in_a_run_config_are_refused(tmp_path) -> None:
    rng = np.random.default_rng(61)
    bad: list[Any] = [None, True, False, "0", "seven", 1.5, 0.0, [1], {"a": 1}, -1, MAX_SEED + 1]
    for case in range(120):
        run = tmp_path / f"run{case}"
        run.mkdir()
        if case < len(bad):
            seed = bad[case]
        else:
            seed = [
                -int(rng.integers(1, 2**62)),
                MAX_SEED + int(rng.integers(1, 2**62)),
                10 ** int(rng.integers(10, 4000)),
                float(rng.uniform(-1e9, 1e9)),
            ][case % 4]
        text = f"task: rendezvous\nalgo: hepn\nseed: {_flow([seed])[1:-1]}\nenv_kwargs: {{n_agents: 2}}\n"
        (run / "config.yml").write_text(text)
        message = _timed_error(read_run_config, run)
        assert message.startswith(f"{run / 'config.yml'}: seed: expected an integer in [0, {MAX_SEED}]"), message
    for seed in (0, 1, MAX_SEED, int(rng.integers(0, MAX_SEED))):
        run = tmp_path / f"good{seed}"
        run.mkdir()
        (run / "config.yml").write_text(f"task: rendezvous\nalgo: hepn\nseed: {seed}\n")
        assert read_run_config(run)["seed"] == seed

"""RL-Zoo-style yaml configs: safe loading, validation and schedules.

One file per task, keyed by env id, with one section per method; ``defaults`` (not in RL
Zoo) holds what every method section of the env id shares, and a section states only what
differs from it and from the algorithm's own defaults::

    rendezvous_v0:
      defaults:
        n_timesteps: !!float 2e5
        n_envs: 4
        env_kwargs: {n_agents: 4}
      hepn:
        policy_kwargs: {hidden_dim: 64}
        learning_rate: lin_5e-4      # any other key goes to the algorithm's constructor
      mlp: {}

A section's keys win over ``defaults``; ``env_kwargs`` and ``policy_kwargs`` are merged key by
key. Files are read with ``yaml.safe_load``; nothing from a file is ever evaluated.
``lin_<x>`` becomes SB3's ``LinearSchedule(x, 0, 1)``. Every problem raises
:class:`ConfigError` whose one-line message names the file and the key.
"""

from __future__ import annotations

import functools
import inspect
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from envs import TASKS, make_parallel_env
from envs.scripted import EXPERTS
from sb3_hepn.run.schema import ALGO_FIELDS, POLICY_FIELDS, ZOO_FIELDS, Field, FieldError, check, to_yaml

#: the shipped configs, one ``<task>.yml`` per task (package data; the repository's ``zoo_configs/``)
CONFIG_DIR = Path(__file__).resolve().parents[1] / "zoo_configs"
#: RL Zoo keys that are not constructor arguments of the algorithm
ZOO_KEYS = ("n_timesteps", "policy", "n_envs", "normalize", "policy_kwargs", "env_kwargs", "env_wrapper", "callback")
#: named sets of settings that win over a config file's (and lose to the command line's overrides)
PRESETS: dict[str, dict[str, Any]] = {
    # the supplement's Table 1 (MAPPO/HARL) for the trainer: what HEPNPPO's own defaults are
    "table1": {
        "n_steps": 200,
        "batch_size": None,
        "n_epochs": 5,
        "learning_rate": "lin_5e-4",
        "critic_learning_rate": "lin_5e-4",
        "clip_range": 0.2,
        "clip_range_vf": 0.2,
        "ent_coef": 0.01,
        "vf_coef": 1.0,
        "gamma": 0.99,
        "gae_lambda": 0.95,
        "huber_delta": 10.0,
        "max_grad_norm": 10.0,
        "critic_max_grad_norm": 10.0,
    },
    # learning from the team reward alone: no expert guidance, and HEPNPPO's own noise, entropy
    # bonus and partition loss (the learning grid trains every method so; docs/method.md, "Expert guidance")
    "reward_only": {
        "expert": None,
        "imitation_coef": 0.0,
        "learning_rate": "lin_5e-4",
        "ent_coef": 0.01,
        "max_grad_norm": 10.0,
        "partition_coef": 1.0,
        "policy_kwargs": {"log_std_init": -0.5},
    },
}
#: the key of an env id's shared settings
DEFAULTS_KEY = "defaults"
#: section keys whose mappings are merged with the defaults' key by key
MERGED_KEYS = ("env_kwargs", "policy_kwargs")


class ConfigError(ValueError):
    """A bad config; the message is one line naming the file and the key."""


@dataclass
class RunConfig:
    """A validated config section for one task and one algorithm."""

    task: str
    algo: str
    env_id: str
    n_timesteps: int
    policy: str
    n_envs: int
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    policy_kwargs: dict[str, Any] = field(default_factory=dict)
    algo_kwargs: dict[str, Any] = field(default_factory=dict)

    def to_yaml_dict(self) -> dict[str, Any]:
        """The resolved config in the same schema (schedules written back as ``lin_<x>``)."""
        section = {
            "n_timesteps": self.n_timesteps,
            "policy": self.policy,
            "n_envs": self.n_envs,
            "env_kwargs": dict(self.env_kwargs),
            "policy_kwargs": dict(self.policy_kwargs),
        }
        section["policy_kwargs"] = to_yaml(section["policy_kwargs"])
        section.update(to_yaml(self.algo_kwargs))
        return {self.env_id: {self.algo: section}}


def env_id(task: str) -> str:
    """The env id of a task, the key of its section in a config file (``rendezvous_v0``)."""
    return f"{task}_v0"


def default_config(task: str) -> Path:
    """The shipped config of ``task``."""
    return CONFIG_DIR / f"{task}.yml"


def _parameters(fn) -> dict[str, inspect.Parameter]:
    return {
        name: p
        for name, p in inspect.signature(fn).parameters.items()
        if name != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
    }


def _checked(fields: dict[str, Field], key: str, value: Any, where: str) -> Any:
    """``value`` checked against its declared field (:mod:`sb3_hepn.run.schema`), or ConfigError."""
    try:
        return check(fields[key], value)
    except FieldError as error:
        raise ConfigError(f"{where}.{key}: {error}") from None


#: the largest config file and the deepest nesting a config may have
MAX_FILE_BYTES, MAX_DEPTH = 1_000_000, 32


def read_yaml(path: str | Path) -> dict[str, Any]:
    """``yaml.safe_load`` a config file, with one-line errors.

    Beyond what ``safe_load`` refuses (tags that would build Python objects): files over
    :data:`MAX_FILE_BYTES`, text that is not UTF-8, nesting deeper than :data:`MAX_DEPTH`, and a
    key given twice in one mapping (``safe_load`` would silently keep the last).
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    if path.stat().st_size > MAX_FILE_BYTES:
        raise ConfigError(f"{path}: {path.stat().st_size:,} bytes, more than a config may have ({MAX_FILE_BYTES:,})")
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    try:
        _check_nodes(yaml.compose(text, Loader=yaml.SafeLoader), path)  # nodes only: nothing is constructed
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}: not valid yaml{line}") from None
    except RecursionError:
        raise ConfigError(f"{path}: nested too deeply") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of env ids to sections")
    return data


def _check_nodes(node: yaml.Node | None, path: Path, depth: int = 0) -> None:
    """Refuse nesting deeper than :data:`MAX_DEPTH` and repeated keys, on the composed yaml nodes."""
    if node is None:
        return
    if depth > MAX_DEPTH:
        raise ConfigError(f"{path}: nested deeper than {MAX_DEPTH} levels (line {node.start_mark.line + 1})")
    if isinstance(node, yaml.MappingNode):
        seen: set[str] = set()
        for key, value in node.value:
            if isinstance(key, yaml.ScalarNode):
                if key.value in seen:
                    raise ConfigError(f"{path}: key {key.value!r} given twice (line {key.start_mark.line + 1})")
                seen.add(key.value)
            _check_nodes(value, path, depth + 1)
    elif isinstance(node, yaml.SequenceNode):
        for item in node.value:
            _check_nodes(item, path, depth + 1)


def parse_overrides(pairs: list[str], option: str) -> dict[str, Any]:
    """``key:value`` pairs from the command line (RL Zoo's ``--hyperparams`` form), each value read
    with ``yaml.safe_load`` (``lr:3e-4``, ``net_arch:[64, 64]``, ``policy_kwargs:{n_clusters: 4}``).

    :param pairs: the pairs as given
    :param option: the option's name, for the error messages
    :raises ConfigError: a pair without ``:``, an empty or repeated key, or a value that is not yaml
    """
    overrides: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition(":")
        key = key.strip()
        if not sep or not key.isidentifier():
            raise ConfigError(f"{option} {pair!r}: expected key:value")
        if key in overrides:
            raise ConfigError(f"{option} {pair!r}: {key!r} given twice")
        try:
            overrides[key] = yaml.safe_load(text)
        except yaml.YAMLError:
            raise ConfigError(f"{option} {pair!r}: the value is not valid yaml") from None
    return overrides


def merge_section(base: dict[str, Any], changes: dict[str, Any]) -> dict[str, Any]:
    """``base`` updated by ``changes``; ``env_kwargs`` and ``policy_kwargs`` merged key by key."""
    merged = {**base, **changes}
    for key in MERGED_KEYS:
        if isinstance(base.get(key), dict) and isinstance(changes.get(key), dict):
            merged[key] = {**base[key], **changes[key]}
    return merged


def load_config(
    path: str | Path, task: str, algo: str, overrides: dict[str, Any] | None = None, preset: str | None = None
) -> RunConfig:
    """Read and validate the section ``<task>_v0 -> <algo>`` of ``path``.

    :param path: the yaml file
    :param task: the task
    :param algo: the method (a key of :data:`sb3_hepn.run.algos.ALGOS`)
    :param overrides: section keys that win over the file's (``--hyperparams``, ``--env-kwargs``),
        validated like the file's
    :param preset: a name of :data:`PRESETS`, whose settings win over the file's (``table1``: the
        supplement's Table 1 for the trainer)
    """
    if preset is not None and preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r} (expected one of {', '.join(PRESETS)})")
    from sb3_hepn.run.algos import ALGOS

    path = Path(path)
    if task not in TASKS:
        raise ConfigError(f"{path}: unknown task {task!r} (expected one of {', '.join(TASKS)})")
    if algo not in ALGOS:
        raise ConfigError(f"{path}: unknown algo {algo!r} (expected one of {', '.join(ALGOS)})")
    data = read_yaml(path)
    unknown_ids = sorted(set(data) - {env_id(t) for t in TASKS} - {"default"})
    if unknown_ids:
        raise ConfigError(f"{path}: unknown env id {unknown_ids[0]!r} (expected one of {[env_id(t) for t in TASKS]})")
    entry = data.get(env_id(task), data.get("default"))
    if not isinstance(entry, dict):
        raise ConfigError(f"{path}: no section for {env_id(task)!r}")
    unknown_algos = sorted(set(entry) - set(ALGOS) - {DEFAULTS_KEY})
    if unknown_algos:
        raise ConfigError(f"{path}: {env_id(task)}: unknown algo section {unknown_algos[0]!r}")
    shared, section = entry.get(DEFAULTS_KEY, {}), entry.get(algo)
    if not isinstance(shared, dict):
        raise ConfigError(f"{path}: {env_id(task)}.{DEFAULTS_KEY}: expected a mapping")
    if not isinstance(section, dict):
        raise ConfigError(f"{path}: {env_id(task)}: no mapping for algo {algo!r}")
    # a preset's keys that the method fixes (hepn-nopart's partition_coef) are left to the method
    settings = {k: v for k, v in PRESETS.get(preset or "", {}).items() if k not in ALGOS[algo].fixed}
    merged = merge_section(merge_section(shared, section), settings)
    merged = merge_section(merged, overrides or {})
    return validate_section(merged, task, algo, f"{path}: {env_id(task)}.{algo}")


def validate_section(section: dict[str, Any], task: str, algo: str, where: str) -> RunConfig:
    """Validate one method section (see :func:`load_config`): every key known, every value of its
    declared type and range (:mod:`sb3_hepn.run.schema`), and the run within the resource limits."""
    from sb3_hepn.run.algos import ALGOS

    spec = ALGOS[algo]
    if "n_timesteps" not in section:
        raise ConfigError(f"{where}: missing required key 'n_timesteps'")
    n_timesteps = _checked(ZOO_FIELDS, "n_timesteps", section["n_timesteps"], where)
    policy = section.get("policy", spec.policy)
    aliases = spec.algorithm.policy_aliases
    if not isinstance(policy, str) or policy not in aliases:
        raise ConfigError(f"{where}.policy: unknown policy {policy!r} (expected one of {sorted(aliases)})")
    n_envs = _checked(ZOO_FIELDS, "n_envs", section.get("n_envs", 1), where)
    if section.get("normalize", False):
        raise ConfigError(f"{where}.normalize: VecNormalize scales each axis and breaks equivariance; use ValueNorm")
    for key in ("env_wrapper", "callback"):
        if section.get(key) is not None:
            raise ConfigError(f"{where}.{key}: not supported by this harness")

    env_kwargs = section.get("env_kwargs") or {}
    if not isinstance(env_kwargs, dict):
        raise ConfigError(f"{where}.env_kwargs: expected a mapping, got {type(env_kwargs).__name__}")
    env = validate_env_kwargs(task, env_kwargs, f"{where}.env_kwargs")

    policy_kwargs = section.get("policy_kwargs") or {}
    if not isinstance(policy_kwargs, dict):
        raise ConfigError(f"{where}.policy_kwargs: expected a mapping, got {type(policy_kwargs).__name__}")
    policy_params: dict[str, inspect.Parameter] = {}
    for cls in inspect.getmro(aliases[policy]):
        if "__init__" in vars(cls):
            policy_params = {**_parameters(cls.__init__), **policy_params}
    for key in policy_kwargs:
        if key not in policy_params or key not in POLICY_FIELDS:
            raise ConfigError(f"{where}.policy_kwargs: unknown key {key!r}")
    policy_kwargs = {
        key: _checked(POLICY_FIELDS, key, value, f"{where}.policy_kwargs") for key, value in policy_kwargs.items()
    }

    algo_params = _parameters(spec.algorithm.__init__)
    algo_kwargs: dict[str, Any] = {}
    for key, value in section.items():
        if key in ZOO_KEYS:
            continue
        if key not in algo_params or key not in ALGO_FIELDS:
            raise ConfigError(f"{where}: unknown key {key!r}")
        if key in spec.fixed:
            raise ConfigError(f"{where}.{key}: fixed to {spec.fixed[key]!r} by the method {algo!r}")
        algo_kwargs[key] = _checked(ALGO_FIELDS, key, value, where)
    _check_expert(task, env, algo_kwargs, where)
    _check_resources(env, n_envs, algo_kwargs.get("n_steps", algo_params["n_steps"].default), where)
    return RunConfig(task, algo, env_id(task), n_timesteps, policy, n_envs, env_kwargs, policy_kwargs, algo_kwargs)


def _check_expert(task: str, env: Any, algo_kwargs: dict[str, Any], where: str) -> None:
    """An ``expert`` plays the task, sees every pool, and comes with a positive ``imitation_coef``,
    and only with one."""
    expert, coef = algo_kwargs.get("expert"), algo_kwargs.get("imitation_coef", 0.0)
    if expert is not None and EXPERTS[expert][0] != task:
        raise ConfigError(f"{where}.expert: {expert!r} plays {EXPERTS[expert][0]}, not {task}")
    if expert is not None and getattr(env, "pool_visual_range", math.inf) != math.inf:
        raise ConfigError(f"{where}.expert: {expert!r} plans from every pool; it needs pool_visual_range: .inf")
    if (expert is None) != (coef == 0.0):
        raise ConfigError(
            f"{where}: expert and imitation_coef go together (an expert with imitation_coef > 0, "
            f"or neither); got expert {expert!r}, imitation_coef {coef!r}"
        )


#: the most VecEnv rows (copies x agents), and the largest rollout buffer (bytes of observations)
MAX_ROWS, MAX_BUFFER_BYTES = 65_536, 4e9


def _check_resources(env: Any, n_envs: int, n_steps: int, where: str) -> None:
    """Fail at once, with the numbers, on a run that would allocate more than the limits."""
    rows = n_envs * env.n_agents
    if rows > MAX_ROWS:
        raise ConfigError(
            f"{where}.n_envs: {n_envs} copies x {env.n_agents} agents = {rows:,} rows, "
            f"more than the limit of {MAX_ROWS:,}"
        )
    size = 4 * n_steps * rows * (env.observation_layout.size + env.global_layout.size)
    if size > MAX_BUFFER_BYTES:
        raise ConfigError(
            f"{where}.n_steps: the rollout buffer would hold {size / 1e9:.1f} GB of observations "
            f"(n_steps {n_steps} x {rows:,} rows), more than {MAX_BUFFER_BYTES / 1e9:g} GB"
        )


def read_run_config(run_dir: str | Path) -> dict[str, Any]:
    """Read the ``config.yml`` of a run directory, as :func:`sb3_hepn.run.training.train` writes it.

    The file holds ``task``, ``algo``, ``seed``, ``env_kwargs`` and ``config`` (the resolved
    section, in the schema of :meth:`RunConfig.to_yaml_dict`). A file in that schema alone
    (``{<task>_v0: {<algo>: section}}``) is read as well.

    :param run_dir: the run directory
    :return: the mapping, with ``task`` one of ``envs.TASKS`` and ``env_kwargs`` a dict
    :raises ConfigError: a missing or malformed file (the message names it)
    """
    path = Path(run_dir) / "config.yml"
    data = read_yaml(path)
    if "task" not in data:  # the RL-Zoo schema alone: exactly one env id with one method section
        ids = [key for key in data if isinstance(key, str) and key.endswith("_v0") and key[:-3] in TASKS]
        sections = data[ids[0]] if len(ids) == 1 else None
        if isinstance(sections, dict) and len(sections) == 1 and isinstance(next(iter(sections.values())), dict):
            algo, section = next(iter(sections.items()))
            data = {"task": ids[0][:-3], "algo": algo, "env_kwargs": section.get("env_kwargs"), "config": data}
    if data.get("task") not in TASKS:
        raise ConfigError(f"{path}: task: expected one of {', '.join(TASKS)}, got {data.get('task')!r}")
    env_kwargs = data.get("env_kwargs") or {}
    if not isinstance(env_kwargs, dict):
        raise ConfigError(f"{path}: env_kwargs: expected a mapping, got {type(env_kwargs).__name__}")
    return {**data, "env_kwargs": dict(env_kwargs)}


@functools.cache
def env_parameters(task: str) -> tuple[str, ...]:
    """The constructor arguments of ``task``'s env (its class and the engine's)."""
    names: dict[str, None] = {}
    for cls in inspect.getmro(type(make_parallel_env(task))):
        if "__init__" in vars(cls):
            names.update(dict.fromkeys(_parameters(cls.__init__)))
    return tuple(names)


def validate_env_kwargs(task: str, env_kwargs: dict[str, Any], where: str) -> Any:
    """Check ``env_kwargs`` by name, then by building the env once (its own checks name the argument).

    :return: the env built
    :raises ConfigError: an unknown key, or a value the env rejects
    """
    for key in env_kwargs:
        if key == "render_mode" or key not in env_parameters(task):
            raise ConfigError(
                f"{where}: unknown key {key!r}" + (" (set by the harness)" if key == "render_mode" else "")
            )
    try:
        return make_parallel_env(task, **env_kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None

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
key. Files and the command line's ``KEY:VALUE`` values are read by one checked loader,
:func:`load_yaml_text` (``yaml.SafeLoader``: nothing from a file is ever evaluated, and no
document may expand past the limits below). ``lin_<x>`` becomes SB3's
``LinearSchedule(x, 0, 1)``. Every problem raises :class:`ConfigError` whose one-line message,
at most :data:`MAX_MESSAGE_CHARS` characters, names the file and the key, or the option that set
it (``--hyperparams ent_coef``, ``--env-kwargs``). The harness's limits on files, messages, env
arguments and resources are constants of this module (those on values are the schema's,
:mod:`sb3_hepn.run.schema`), checked before any work starts.
"""

from __future__ import annotations

import functools
import inspect
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch as th
import yaml
from yaml.composer import Composer
from yaml.constructor import SafeConstructor
from yaml.parser import Parser
from yaml.reader import Reader
from yaml.resolver import Resolver
from yaml.scanner import Scanner

import envs
from envs import REGISTRY, make_parallel_env, task_of
from envs.scripted import EXPERTS
from sb3_hepn.run.schema import (
    ZOO_FIELDS,
    Field,
    FieldError,
    check,
    number_from_text,
    short_repr,
    to_yaml,
)

# ------------------------------------------------------------------ the harness's limits
#: the largest config file (and command-line value) in bytes, and the deepest nesting
MAX_FILE_BYTES, MAX_DEPTH = 1_000_000, 32
#: the most values a yaml document may hold once its aliases are expanded (an alias repeats a
#: node: a 556-byte "billion laughs" holds 10^9); a shipped config holds about 100
MAX_EXPANDED_NODES = 100_000
#: the most digits of an integer in yaml (Python's own default limit on ``int(str)``)
MAX_INT_DIGITS = 4300
#: the longest error message (the start and the end are kept, `` ... `` between)
MAX_MESSAGE_CHARS = 400
#: agents per team, pools and obstacles of each kind, and steps per episode: tighter than the
#: envs' own limits (envs.validation), so that a run, and an evaluation of whole episodes, ends in
#: reasonable time (the learning grids go to N = 16, 2N of their largest teams)
MAX_AGENTS, MAX_ENTITIES, MAX_CYCLES = 64, 64, 10_000
#: the most VecEnv rows (copies x agents), and the largest rollout or replay buffer (bytes of observations)
MAX_ROWS, MAX_BUFFER_BYTES = 65_536, 4e9
#: the largest seed of a run (numpy's and torch's seeding; the command line's ``--seed`` too)
MAX_SEED = 2**31 - 1
#: the env arguments bounded by the limits above: name -> (limit, what it counts)
ENV_LIMITS: dict[str, tuple[int, str]] = {
    "n_agents": (MAX_AGENTS, "agents per team"),
    "max_cycles": (MAX_CYCLES, "steps per episode"),
    "n_pools": (MAX_ENTITIES, "pools"),
    "n_obstacles": (MAX_ENTITIES, "obstacles"),
}

#: the shipped configs, one ``<task>.yml`` per task (package data; the repository's ``zoo_configs/``)
CONFIG_DIR = Path(__file__).resolve().parents[1] / "zoo_configs"
#: RL Zoo keys that are not constructor arguments of the algorithm
ZOO_KEYS = (
    "n_timesteps",
    "policy",
    "n_envs",
    "reward_credit",
    "normalize",
    "policy_kwargs",
    "env_kwargs",
    "env_wrapper",
    "callback",
)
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
    # learning from the team reward alone: no expert guidance, every agent's row rewarded with the
    # team reward, and HEPNPPO's own noise, entropy bonus and partition loss, the action mean
    # unbounded, HEPNPolicy's own partition and readout (the learning grid trains every method so,
    # whatever a task's shipped section chose; docs/method.md, "Expert guidance")
    "reward_only": {
        "expert": None,
        "imitation_coef": 0.0,
        "reward_credit": "team",
        "learning_rate": "lin_5e-4",
        "ent_coef": 0.01,
        "max_grad_norm": 10.0,
        "partition_coef": 1.0,
        "policy_kwargs": {
            "log_std_init": -0.5,
            "mean_radius": None,
            "partition": "gaussian",
            "readout": "eq17",
            "residual_hierarchy": False,
            "cluster_scalars": True,
        },
    },
    # Resource Collection's scripted teacher (its only task with one): the imitation term towards
    # smooth_assign_and_go's commands, low noise, no entropy bonus, no partition loss, 400k
    # agent-steps (docs/method.md, "Expert guidance"); another task refuses the expert
    "teacher": {
        "n_timesteps": 400000,
        "expert": "smooth_assign_and_go",
        "imitation_coef": 10.0,
        "reward_credit": "team",
        "learning_rate": "lin_1e-3",
        "ent_coef": 0.0,
        "max_grad_norm": 1.0,
        "partition_coef": 0.0,
        "policy_kwargs": {"log_std_init": -2.5},
    },
}
#: what each preset is to the methods not trained by HEPNPPO (HEPNSAC's, SB3's own PPO), whose
#: trainer none of them describes: ``None``, it changes nothing for them (``reward_only``: they
#: have no expert guidance to undo, and keep their own trainer's settings); else why it is refused
OTHER_TRAINER_PRESETS: dict[str, str | None] = {
    "table1": "the supplement's Table 1 is HEPNPPO's settings",
    "reward_only": None,
    "teacher": "the teacher's imitation term is HEPNPPO's",
}
#: the key of an env id's shared settings
DEFAULTS_KEY = "defaults"
#: section keys whose mappings are merged with the defaults' key by key
MERGED_KEYS = ("env_kwargs", "policy_kwargs")


#: what messages name for a value given on the command line (the options of sb3_hepn.run.cli)
HYPERPARAMS_OPTION, ENV_KWARGS_OPTION = "--hyperparams", "--env-kwargs"


def shorten(message: str, limit: int = MAX_MESSAGE_CHARS) -> str:
    """``message`` on one line, at most ``limit`` characters: its start (the file and the key)
    and its end, `` ... `` between.

    :param message: any text
    :param limit: the most characters
    """
    text = " ".join(message.splitlines())
    if len(text) <= limit:
        return text
    head = (limit - 5) * 2 // 3
    return f"{text[:head]} ... {text[len(text) - (limit - 5 - head) :]}"


class ConfigError(ValueError):
    """A bad config; the message is one line naming the file and the key, shortened to
    :data:`MAX_MESSAGE_CHARS` characters (:func:`shorten`) whatever the raise site put in it."""

    def __init__(self, message: object = "") -> None:
        super().__init__(shorten(str(message)))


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
    #: what each agent's row is rewarded with (``make_vec_env``'s ``reward_credit``)
    reward_credit: str = "team"

    def to_yaml_dict(self) -> dict[str, Any]:
        """The resolved config in the same schema (schedules written back as ``lin_<x>``)."""
        section = {
            "n_timesteps": self.n_timesteps,
            "policy": self.policy,
            "n_envs": self.n_envs,
            "reward_credit": self.reward_credit,
            "env_kwargs": dict(self.env_kwargs),
            "policy_kwargs": dict(self.policy_kwargs),
        }
        section["policy_kwargs"] = to_yaml(section["policy_kwargs"])
        section.update(to_yaml(self.algo_kwargs))
        return {self.env_id: {self.algo: section}}


def env_id(task: str) -> str:
    """The env id of a task, the key of its section in a config file (``rendezvous_v0``)."""
    return envs.env_id(task)


def default_config(task: str) -> Path:
    """The shipped config of ``task``."""
    return CONFIG_DIR / f"{task}.yml"


def _parameters(fn) -> dict[str, inspect.Parameter]:
    return {
        name: p
        for name, p in inspect.signature(fn).parameters.items()
        if name != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
    }


def _policy_parameters(policy_class: type) -> dict[str, inspect.Parameter]:
    """The constructor arguments of a policy class and of the classes it derives from."""
    params: dict[str, inspect.Parameter] = {}
    for cls in inspect.getmro(policy_class):
        if "__init__" in vars(cls):
            params = {**_parameters(cls.__init__), **params}
    return params


def _checked(spec: Field, value: Any, label: str) -> Any:
    """``value`` checked against its declared field (:mod:`sb3_hepn.run.schema`), or ConfigError.

    :param spec: the field
    :param value: the value as read from yaml
    :param label: what the message names (``<file>: rendezvous_v0.hepn.ent_coef``)
    """
    try:
        return check(spec, value)
    except FieldError as error:
        raise ConfigError(f"{label}: {error}") from None


def read_yaml(path: str | Path) -> dict[str, Any]:
    """Read a config file with :func:`load_yaml_text`: a mapping, or ConfigError naming the file.

    :param path: the yaml file
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    size = path.stat().st_size
    if size > MAX_FILE_BYTES:
        raise ConfigError(f"{path}: {size:,} bytes, more than a config may have ({MAX_FILE_BYTES:,})")
    try:
        with path.open("rb") as file:
            data = file.read(MAX_FILE_BYTES + 1)  # a file that grew since is refused below
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read it ({exc.strerror or type(exc).__name__})") from None
    data = load_yaml_text(data, str(path))
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of env ids to sections")
    return data


def load_yaml_text(data: str | bytes, source: str) -> Any:
    """One yaml document read with ``yaml.SafeLoader`` (no tag builds a Python object), with
    one-line errors: the loader of config files and of the command line's values.

    Beyond what ``safe_load`` refuses, checked on the composed nodes before anything is built:
    more than :data:`MAX_FILE_BYTES` bytes, text that is not UTF-8, nesting deeper than
    :data:`MAX_DEPTH`, a key given twice in one mapping (``safe_load`` would keep the last), more
    than :data:`MAX_EXPANDED_NODES` values once the aliases are expanded, an alias inside its own
    anchor, and an integer of more than :data:`MAX_INT_DIGITS` digits.

    :param data: the text, or a file's bytes
    :param source: what the messages name (a file, ``--hyperparams ent_coef``)
    :return: the document (``None`` if empty)
    :raises ConfigError: one line naming ``source``
    """
    if isinstance(data, str):
        try:
            data = data.encode("utf-8")
        except UnicodeEncodeError as exc:  # lone surrogates: command-line bytes that were not UTF-8
            raise ConfigError(f"{source}: not UTF-8 text (character {exc.start})") from None
    if len(data) > MAX_FILE_BYTES:
        raise ConfigError(f"{source}: {len(data):,} bytes, more than a config may have ({MAX_FILE_BYTES:,})")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{source}: not UTF-8 text (byte {exc.start})") from None
    loader = _Loader(text, source)
    try:
        node = loader.get_single_node()
        _check_nodes(node, source)  # nodes only: nothing is constructed yet
        return None if node is None else loader.construct_document(node)
    except ConfigError:
        raise
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None)
        raise ConfigError(f"{source}: not valid yaml{line}" + (f" ({problem})" if problem else "")) from None
    except RecursionError:
        raise ConfigError(f"{source}: nested too deeply") from None
    except (ValueError, OverflowError) as exc:  # a scalar its constructor refuses (a date 2001-13-01)
        raise ConfigError(f"{source}: a value that cannot be read ({type(exc).__name__}: {exc})") from None
    finally:
        loader.dispose()


_INT_TAG = "tag:yaml.org,2002:int"
try:  # the events of libyaml's parser where PyYAML was built with it (about five times as fast)
    from yaml.cyaml import CParser

    _EVENTS: tuple[type, ...] = (CParser,)
except ImportError:
    _EVENTS = (Reader, Scanner, Parser)


class _Loader(Composer, SafeConstructor, Resolver, *_EVENTS):  # type: ignore[misc]
    """``yaml.SafeLoader``'s composer and constructor on the fastest parser, stopping at once at
    more than :data:`MAX_EXPANDED_NODES` nodes or :data:`MAX_DEPTH` levels (before the text is read
    to its end): PyYAML's own composer takes seconds for a megabyte of small values."""

    def __init__(self, text: str, source: str) -> None:
        if _EVENTS[0] is Reader:
            Reader.__init__(self, text)
            Scanner.__init__(self)
            Parser.__init__(self)
        else:
            _EVENTS[0].__init__(self, text)
        Composer.__init__(self)
        SafeConstructor.__init__(self)
        Resolver.__init__(self)
        self.source, self.composed, self.depth = source, 0, 0

    def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node:
        self.composed, self.depth = self.composed + 1, self.depth + 1
        try:
            line = self.peek_event().start_mark.line + 1
            if self.composed > MAX_EXPANDED_NODES:
                raise ConfigError(f"{self.source}: holds more than {MAX_EXPANDED_NODES:,} values (line {line})")
            if self.depth > MAX_DEPTH + 1:  # the root is at depth 0 (see _check_nodes)
                raise ConfigError(f"{self.source}: nested deeper than {MAX_DEPTH} levels (line {line})")
            return super().compose_node(parent, index)
        finally:
            self.depth -= 1


def _check_nodes(root: yaml.Node | None, source: str) -> None:
    """Refuse, on the composed yaml nodes: nesting deeper than :data:`MAX_DEPTH`, repeated keys,
    more than :data:`MAX_EXPANDED_NODES` values once aliases are expanded, an alias inside its own
    anchor, and integers of more than :data:`MAX_INT_DIGITS` digits.

    An alias is the same node object as its anchor: each distinct node is walked once, and its
    expanded size (1 + its children's) and height are memoised, so the walk takes time linear in
    the text whatever the document expands to.
    """
    if root is None:
        return
    done: dict[int, tuple[int, int]] = {}  # id -> (expanded size, height)
    open_ids: set[int] = set()  # the nodes being walked: an alias to one of them is a cycle

    def too_deep(node: yaml.Node) -> ConfigError:
        return ConfigError(f"{source}: nested deeper than {MAX_DEPTH} levels (line {node.start_mark.line + 1})")

    def walk(node: yaml.Node, depth: int) -> tuple[int, int]:
        key = id(node)
        if key in done:
            size, height = done[key]
            if depth + height > MAX_DEPTH:
                raise too_deep(node)
            return size, height
        if key in open_ids:
            raise ConfigError(f"{source}: an alias inside its own anchor (line {node.start_mark.line + 1})")
        if depth > MAX_DEPTH:
            raise too_deep(node)
        if isinstance(node, yaml.ScalarNode):
            if node.tag == _INT_TAG and len(node.value) > MAX_INT_DIGITS:
                raise ConfigError(
                    f"{source}: an integer of {len(node.value):,} characters, more than "
                    f"{MAX_INT_DIGITS:,} digits (line {node.start_mark.line + 1})"
                )
            done[key] = (1, 0)
            return 1, 0
        if isinstance(node, yaml.MappingNode):
            seen: set[tuple[str, str]] = set()
            for name, _ in node.value:
                if isinstance(name, yaml.ScalarNode):
                    if (name.tag, name.value) in seen:
                        raise ConfigError(
                            f"{source}: key {short_repr(name.value)} given twice (line {name.start_mark.line + 1})"
                        )
                    seen.add((name.tag, name.value))
            children = [child for pair in node.value for child in pair]
        else:
            children = list(node.value)
        open_ids.add(key)
        size, height = 1, 0
        for child in children:
            child_size, child_height = walk(child, depth + 1)
            size, height = size + child_size, max(height, child_height + 1)
            if size > MAX_EXPANDED_NODES:
                raise ConfigError(
                    f"{source}: expands to more than {MAX_EXPANDED_NODES:,} values (yaml aliases; "
                    f"line {node.start_mark.line + 1})"
                )
        open_ids.discard(key)
        done[key] = (size, height)
        return size, height

    walk(root, 0)


def parse_overrides(pairs: list[str], option: str) -> dict[str, Any]:
    """``key:value`` pairs from the command line (RL Zoo's ``--hyperparams`` form), each value read
    with :func:`load_yaml_text` (``lr:3e-4``, ``net_arch:[64, 64]``, ``policy_kwargs:{n_clusters: 4}``).

    :param pairs: the pairs as given
    :param option: the option's name, for the error messages
    :raises ConfigError: a pair without ``:``, an empty or repeated key, or a value that is not yaml
        (or is beyond :func:`load_yaml_text`'s limits)
    """
    overrides: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition(":")
        key = key.strip()
        if not sep or not key.isidentifier():
            raise ConfigError(f"{option} {short_repr(pair)}: expected key:value")
        if key in overrides:
            raise ConfigError(f"{option} {short_repr(pair)}: {short_repr(key)} given twice")
        overrides[key] = load_yaml_text(text, f"{option} {key}")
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
        validated like the file's; their messages name the option (:data:`HYPERPARAMS_OPTION`, and
        :data:`ENV_KWARGS_OPTION` for the keys of ``env_kwargs``), not the file
    :param preset: a name of :data:`PRESETS`, whose settings win over the file's (``table1``: the
        supplement's Table 1 for the trainer); for a method not trained by HEPNPPO, what
        :data:`OTHER_TRAINER_PRESETS` says (``reward_only`` changes nothing, ``table1`` is refused)
    """
    if preset is not None and preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r} (expected one of {', '.join(PRESETS)})")
    from sb3_hepn.run.algos import ALGOS

    path = Path(path)
    if task not in REGISTRY:
        raise ConfigError(f"{path}: unknown task {short_repr(task)} (expected one of {', '.join(REGISTRY)})")
    if algo not in ALGOS:
        raise ConfigError(f"{path}: unknown algo {short_repr(algo)} (expected one of {', '.join(ALGOS)})")
    data = read_yaml(path)
    unknown_ids = sorted(set(data) - {env_id(t) for t in REGISTRY} - {"default"}, key=str)  # keys of any type
    if unknown_ids:
        expected = [env_id(t) for t in REGISTRY]
        raise ConfigError(f"{path}: unknown env id {short_repr(unknown_ids[0])} (expected one of {expected})")
    entry = data.get(env_id(task), data.get("default"))
    if not isinstance(entry, dict):
        raise ConfigError(f"{path}: no section for {env_id(task)!r}")
    unknown_algos = sorted(set(entry) - set(ALGOS) - {DEFAULTS_KEY}, key=str)
    if unknown_algos:
        raise ConfigError(f"{path}: {env_id(task)}: unknown algo section {short_repr(unknown_algos[0])}")
    shared, section = entry.get(DEFAULTS_KEY, {}), entry.get(algo)
    if not isinstance(shared, dict):
        raise ConfigError(f"{path}: {env_id(task)}.{DEFAULTS_KEY}: expected a mapping")
    if not isinstance(section, dict):
        raise ConfigError(f"{path}: {env_id(task)}: no mapping for algo {short_repr(algo)}")
    # a key of `defaults` or of a preset that the method's algorithm does not take (SB3's plain PPO
    # has no gradient_chunk_size, HEPNSAC no n_steps) is not for it; one the method fixes
    # (hepn-nopart's partition_coef) is left to the method. A section's own keys are all checked.
    spec = ALGOS[algo]
    takes = set(_parameters(spec.algorithm.__init__)) | set(ZOO_KEYS)
    trainer_keys = {key for other in ALGOS.values() for key in other.algo_fields}
    shared = {k: v for k, v in shared.items() if k in takes or k not in trainer_keys}
    from sb3_hepn.ppo import HEPNPPO

    hepn_ppo = issubclass(spec.algorithm, HEPNPPO)  # the trainer the presets describe
    if preset is not None and not hepn_ppo and OTHER_TRAINER_PRESETS[preset] is not None:
        raise ConfigError(
            f"--preset {preset}: {OTHER_TRAINER_PRESETS[preset]}; {algo} trains with "
            f"{spec.algorithm.__name__}: drop --preset"
        )
    chosen = PRESETS.get(preset or "", {}) if hepn_ppo else {}
    teacher = chosen.get("expert")
    if teacher is not None and EXPERTS[teacher].task != task:
        raise ConfigError(f"--preset {preset}: its teacher {teacher!r} plays {EXPERTS[teacher].task}; {task} has none")
    settings = {k: v for k, v in chosen.items() if k not in spec.fixed and k in takes}
    if "policy_kwargs" in settings:  # a preset's policy settings reach the policies that take them
        section_policy = merge_section(shared, section).get("policy", spec.policy)
        takes_policy = _policy_parameters(spec.algorithm.policy_aliases.get(section_policy, object))
        settings["policy_kwargs"] = {
            k: v for k, v in settings["policy_kwargs"].items() if k in takes_policy and k not in spec.policy_fixed
        }
    merged = merge_section(merge_section(shared, section), settings)
    merged = merge_section(merged, overrides or {})
    return validate_section(merged, task, algo, f"{path}: {env_id(task)}.{algo}", _origins(overrides or {}))


def _origins(overrides: dict[str, Any]) -> dict[str, str]:
    """The option that set each overridden key (``ent_coef``, ``policy_kwargs.hidden_dim``,
    ``env_kwargs.n_agents``): the command line merges ``--env-kwargs`` into ``env_kwargs``."""
    origins: dict[str, str] = {}
    for key, value in overrides.items():
        if key in MERGED_KEYS and isinstance(value, dict):
            option = ENV_KWARGS_OPTION if key == "env_kwargs" else HYPERPARAMS_OPTION
            origins.update({f"{key}.{name}": option for name in value})
        else:
            origins[key] = HYPERPARAMS_OPTION
    return origins


@dataclass(frozen=True)
class _Where:
    """How messages name a section's keys: by the file's section, or by the option that set them.

    :param section: ``<file>: <env id>.<algo>``
    :param origins: dotted key (``ent_coef``, ``policy_kwargs.hidden_dim``) -> the option that set it
    """

    section: str
    origins: Mapping[str, str] = field(default_factory=dict)

    def key(self, dotted: str) -> str:
        """The key itself: ``<section>.policy_kwargs.hidden_dim``, ``--hyperparams ent_coef``."""
        option = self.origins.get(dotted)
        if option is None:
            return f"{self.section}.{dotted}"
        return f"{option} {dotted.partition('.')[2] if option == ENV_KWARGS_OPTION else dotted}"

    def parent(self, dotted: str) -> str:
        """The mapping that holds the key: ``<section>.policy_kwargs``, ``--hyperparams``, ``--env-kwargs``."""
        parent, option = dotted.rpartition(".")[0], self.origins.get(dotted)
        if option is None:
            return f"{self.section}.{parent}" if parent else self.section
        return option if option == ENV_KWARGS_OPTION or not parent else f"{option} {parent}"

    def any_of(self, *keys: str) -> str:
        """For a problem of several keys: the option that set one of them, else the section."""
        return next((self.origins[key] for key in keys if key in self.origins), self.section)


def validate_section(
    section: dict[str, Any], task: str, algo: str, where: str, origins: Mapping[str, str] | None = None
) -> RunConfig:
    """Validate one method section (see :func:`load_config`): every key known, every value of its
    declared type and range (:mod:`sb3_hepn.run.schema`), the method's own policy, optimizer
    arguments its optimizer takes, and the run within the resource limits.

    :param section: the merged section
    :param task: the task
    :param algo: the method
    :param where: what messages name (``<file>: <env id>.<algo>``)
    :param origins: keys set on the command line -> the option, named instead of ``where``
    """
    from sb3_hepn.run.algos import ALGOS

    spec, at = ALGOS[algo], _Where(where, origins or {})
    if "n_timesteps" not in section:
        raise ConfigError(f"{where}: missing required key 'n_timesteps'")
    n_timesteps = _checked(ZOO_FIELDS["n_timesteps"], section["n_timesteps"], at.key("n_timesteps"))
    policy = _check_policy(section.get("policy", spec.policy), algo, at.key("policy"))
    aliases = spec.algorithm.policy_aliases
    n_envs = _checked(ZOO_FIELDS["n_envs"], section.get("n_envs", 1), at.key("n_envs"))
    if section.get("normalize", False):
        raise ConfigError(
            f"{at.key('normalize')}: VecNormalize scales each axis and breaks equivariance; use ValueNorm"
        )
    for key in ("env_wrapper", "callback"):
        if section.get(key) is not None:
            raise ConfigError(f"{at.key(key)}: not supported by this harness")

    env_kwargs = section.get("env_kwargs") or {}
    if not isinstance(env_kwargs, dict):
        raise ConfigError(f"{at.key('env_kwargs')}: expected a mapping, got {type(env_kwargs).__name__}")
    env_kwargs = env_numbers(task, env_kwargs)
    sources = {key: at.parent(f"env_kwargs.{key}") for key in env_kwargs if f"env_kwargs.{key}" in at.origins}
    env = validate_env_kwargs(task, env_kwargs, f"{where}.env_kwargs", sources)
    reward_credit = _checked(ZOO_FIELDS["reward_credit"], section.get("reward_credit", "team"), at.key("reward_credit"))
    if reward_credit == "difference" and not callable(getattr(env, "difference_rewards", None)):
        raise ConfigError(f"{at.key('reward_credit')}: {task} defines no difference rewards; use team")

    policy_kwargs = section.get("policy_kwargs") or {}
    if not isinstance(policy_kwargs, dict):
        raise ConfigError(f"{at.key('policy_kwargs')}: expected a mapping, got {type(policy_kwargs).__name__}")
    policy_params = _policy_parameters(aliases[policy])
    policy_fields, algo_fields = spec.policy_fields, spec.algo_fields
    for key in policy_kwargs:
        if key not in policy_params or key not in policy_fields:
            raise ConfigError(f"{at.parent(f'policy_kwargs.{key}')}: unknown key {short_repr(key)}")
        if key in spec.policy_fixed:
            fixed = spec.policy_fixed[key]
            raise ConfigError(f"{at.key(f'policy_kwargs.{key}')}: fixed to {fixed!r} by the method {algo!r}")
    policy_kwargs = {
        key: _checked(policy_fields[key], value, at.key(f"policy_kwargs.{key}")) for key, value in policy_kwargs.items()
    }
    _check_residual_hierarchy({**policy_kwargs, **spec.policy_fixed}, at)
    default_optimizer = policy_params["optimizer_class"].default if "optimizer_class" in policy_params else None
    _check_optimizer(policy_kwargs, default_optimizer, at)

    algo_params = _parameters(spec.algorithm.__init__)
    algo_kwargs: dict[str, Any] = {}
    for key, value in section.items():
        if key in ZOO_KEYS:
            continue
        if key not in algo_params or key not in algo_fields:
            others = [
                other.algorithm.__name__
                for other in ALGOS.values()
                if other.algorithm is not spec.algorithm
                and key in other.algo_fields
                and key in _parameters(other.algorithm.__init__)
            ]
            whose = f" (a key of {others[0]}, not of {spec.algorithm.__name__})" if others else ""
            raise ConfigError(f"{at.parent(str(key))}: unknown key {short_repr(key)}{whose}")
        if key in spec.fixed:
            raise ConfigError(f"{at.key(key)}: fixed to {spec.fixed[key]!r} by the method {algo!r}")
        algo_kwargs[key] = _checked(algo_fields[key], value, at.key(key))
    _check_expert(task, env, algo_kwargs, at)
    buffer = "buffer_size" if spec.off_policy else "n_steps"
    _check_resources(env, n_envs, algo_kwargs.get(buffer, algo_params[buffer].default), at, spec.off_policy)
    return RunConfig(
        task, algo, env_id(task), n_timesteps, policy, n_envs, env_kwargs, policy_kwargs, algo_kwargs, reward_credit
    )


def _check_policy(policy: Any, algo: str, label: str) -> str:
    """The method's own policy: a method is defined by its policy (``--algo`` picks it)."""
    from sb3_hepn.run.algos import ALGOS

    spec = ALGOS[algo]
    own = spec.policy
    if isinstance(policy, str) and policy == own:
        return policy
    trained = [name for name, other in ALGOS.items() if other.policy == policy]
    if not isinstance(policy, str) or (policy not in spec.algorithm.policy_aliases and not trained):
        raise ConfigError(f"{label}: unknown policy {short_repr(policy)} ({algo} trains {own})")
    # the methods of the same trainer, else of the same kind (on- or off-policy), else any: the
    # alias MlpPolicy is mlp's, sb3-ppo's and mlp-sac's
    methods = (
        [name for name in trained if ALGOS[name].algorithm is spec.algorithm]
        or [name for name in trained if ALGOS[name].off_policy == spec.off_policy]
        or trained
    )
    other = f"the method {' or '.join(methods)} (--algo {methods[-1]})" if methods else "no method's policy"
    raise ConfigError(f"{label}: {algo} trains {own}; {policy} is {other}")


def _check_optimizer(policy_kwargs: dict[str, Any], default: type | None, at: _Where) -> None:
    """``optimizer_kwargs`` that the optimizer takes: it is built on a dummy parameter and takes
    one step (``betas: [0.9, 0.99, 0.5]`` fails only there), except with the device-bound
    ``capturable`` and ``fused``, which a CPU step would refuse for a run on a GPU."""
    kwargs = policy_kwargs.get("optimizer_kwargs")
    optimizer = policy_kwargs.get("optimizer_class", default) or th.optim.Adam
    if not kwargs:
        return
    parameter = th.nn.Parameter(th.zeros(1))
    try:
        built = optimizer([parameter], lr=1e-3, **kwargs)
        if not (kwargs.get("capturable") or kwargs.get("fused")):
            parameter.grad = th.zeros(1)
            built.step()
    except Exception as exc:  # whatever the optimizer raises on its arguments
        raise ConfigError(
            f"{at.key('policy_kwargs.optimizer_kwargs')}: {optimizer.__name__} refuses them "
            f"({type(exc).__name__}: {exc})"
        ) from None


def _check_residual_hierarchy(policy_kwargs: dict[str, Any], at: _Where) -> None:
    """``residual_hierarchy: true`` gates what the hierarchy adds to the neighbour readout, and
    ``cluster_scalars: false`` leaves ``H_map`` out of it: both need ``readout: neighbours`` (the
    method's or the file's)."""
    readout = policy_kwargs.get("readout", "eq17")
    for key, needs in (("residual_hierarchy", True), ("cluster_scalars", False)):
        if key in policy_kwargs and policy_kwargs[key] is needs and readout != "neighbours":
            raise ConfigError(
                f"{at.any_of(f'policy_kwargs.{key}', 'policy_kwargs.readout')}: {key}: "
                f"{str(needs).lower()} needs readout: neighbours, got readout {short_repr(readout)}"
            )


def _check_expert(task: str, env: Any, algo_kwargs: dict[str, Any], at: _Where) -> None:
    """An ``expert`` plays the task, sees every pool, and comes with a positive ``imitation_coef``,
    and only with one."""
    expert, coef = algo_kwargs.get("expert"), algo_kwargs.get("imitation_coef", 0.0)
    if expert is not None and EXPERTS[expert][0] != task:
        raise ConfigError(f"{at.key('expert')}: {expert!r} plays {EXPERTS[expert][0]}, not {task}")
    if expert is not None and getattr(env, "pool_visual_range", math.inf) != math.inf:
        raise ConfigError(f"{at.key('expert')}: {expert!r} plans from every pool; it needs pool_visual_range: .inf")
    if (expert is None) != (coef == 0.0):
        raise ConfigError(
            f"{at.any_of('expert', 'imitation_coef')}: expert and imitation_coef go together (an expert with "
            f"imitation_coef > 0, or neither); got expert {expert!r}, imitation_coef {short_repr(coef)}"
        )


def _check_resources(env: Any, n_envs: int, length: int, at: _Where, off_policy: bool = False) -> None:
    """Fail at once, with the numbers, on a run that would allocate more than the limits.

    :param env: the task's env
    :param n_envs: env copies
    :param length: the rollout's ``n_steps`` (on-policy), or the replay buffer's ``buffer_size``
        in rows (off-policy: it stores each row's observation and next observation)
    :param at: how messages name the keys
    :param off_policy: ``length`` is a replay buffer's
    """
    rows = n_envs * env.n_agents
    if rows > MAX_ROWS:
        raise ConfigError(
            f"{at.key('n_envs')}: {n_envs} copies x {env.n_agents} agents = {rows:,} rows, "
            f"more than the limit of {MAX_ROWS:,}"
        )
    row_size = env.observation_layout.size + env.global_layout.size
    if off_policy:
        size = 4 * 2 * length * row_size
        if size > MAX_BUFFER_BYTES:
            raise ConfigError(
                f"{at.key('buffer_size')}: the replay buffer would hold {size / 1e9:.1f} GB of observations "
                f"(buffer_size {length:,} rows x 2 x {row_size} values x 4 bytes), more than "
                f"{MAX_BUFFER_BYTES / 1e9:g} GB"
            )
        return
    n_steps = length
    size = 4 * n_steps * rows * row_size
    if size > MAX_BUFFER_BYTES:
        raise ConfigError(
            f"{at.key('n_steps')}: the rollout buffer would hold {size / 1e9:.1f} GB of observations "
            f"(n_steps {n_steps} x {rows:,} rows), more than {MAX_BUFFER_BYTES / 1e9:g} GB"
        )


def read_run_config(run_dir: str | Path) -> dict[str, Any]:
    """Read the ``config.yml`` of a run directory, as :func:`sb3_hepn.run.training.train` writes it.

    The file holds ``task``, ``algo``, ``seed``, ``env_kwargs`` and ``config`` (the resolved
    section, in the schema of :meth:`RunConfig.to_yaml_dict`). A file in that schema alone
    (``{<task>_v0: {<algo>: section}}``) is read as well.

    :param run_dir: the run directory
    :return: the mapping, with ``task`` a key of ``envs.REGISTRY``, ``env_kwargs`` a dict, and
        ``seed`` (where given) an integer in ``[0, MAX_SEED]``
    :raises ConfigError: a missing or malformed file (the message names it)
    """
    path = Path(run_dir) / "config.yml"
    data = read_yaml(path)
    if "task" not in data:  # the RL-Zoo schema alone: exactly one env id with one method section
        ids = [key for key in data if isinstance(key, str) and key in {env_id(t) for t in REGISTRY}]
        sections = data[ids[0]] if len(ids) == 1 else None
        if isinstance(sections, dict) and len(sections) == 1 and isinstance(next(iter(sections.values())), dict):
            algo, section = next(iter(sections.items()))
            data = {"task": task_of(ids[0]), "algo": algo, "env_kwargs": section.get("env_kwargs"), "config": data}
    if data.get("task") not in REGISTRY:
        raise ConfigError(f"{path}: task: expected one of {', '.join(REGISTRY)}, got {short_repr(data.get('task'))}")
    seed = data.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise ConfigError(f"{path}: seed: expected an integer in [0, {MAX_SEED}], got {short_repr(seed)}")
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


@functools.cache
def _env_number_kinds(task: str) -> dict[str, bool]:
    """The numeric constructor arguments of ``task``'s env, by annotation: name -> integers only."""
    kinds: dict[str, bool] = {}
    for cls in inspect.getmro(type(make_parallel_env(task))):
        if "__init__" in vars(cls):
            for name, parameter in _parameters(cls.__init__).items():
                text = str(parameter.annotation)
                if re.search(r"\bfloat\b", text):
                    kinds.setdefault(name, False)
                elif re.search(r"\bint\b", text):
                    kinds.setdefault(name, True)
    return kinds


def env_numbers(task: str, env_kwargs: dict[str, Any]) -> dict[str, Any]:
    """``env_kwargs`` with the strings that spell a number (``dt: 5e-2``: a string in YAML 1.1)
    read as one, for the env's numeric arguments (an integral one for an int argument; never
    nan or inf). Every other value is left for the env to check.

    :param task: the task
    :param env_kwargs: the env arguments as read from yaml
    """
    kinds, converted = _env_number_kinds(task), dict(env_kwargs)
    for key, value in env_kwargs.items():
        if isinstance(value, str) and key in kinds:
            number = number_from_text(value)
            if isinstance(number, int) or (number is not None and not kinds[key] and math.isfinite(number)):
                converted[key] = number
    return converted


def validate_env_kwargs(
    task: str, env_kwargs: dict[str, Any], where: str, sources: Mapping[str, str] | None = None
) -> Any:
    """Check ``env_kwargs`` by name and against the harness's limits (:data:`ENV_LIMITS`), then by
    building the env once (its own checks name the argument).

    :param task: the task
    :param env_kwargs: the env arguments (strings that spell numbers are read as numbers)
    :param where: what messages name (``<file>: rendezvous_v0.hepn.env_kwargs``, ``--env-kwargs``)
    :param sources: arguments set elsewhere -> what their messages name instead (``--env-kwargs``)
    :return: the env built
    :raises ConfigError: an unknown key, a value beyond a limit, or a value the env rejects
    """
    sources = sources or {}
    env_kwargs = env_numbers(task, env_kwargs)
    for key, value in env_kwargs.items():
        label = sources.get(key, where)
        if key == "render_mode" or key not in env_parameters(task):
            raise ConfigError(
                f"{label}: unknown key {short_repr(key)}" + (" (set by the harness)" if key == "render_mode" else "")
            )
        limit, what = ENV_LIMITS.get(key, (None, ""))
        if limit is not None and isinstance(value, int) and not isinstance(value, bool) and value > limit:
            raise ConfigError(f"{label}: {key} must be at most {limit:,} ({what}), got {short_repr(value)}")
    try:
        return make_parallel_env(task, **env_kwargs)
    except (TypeError, ValueError) as exc:
        # the env's message starts with the arguments it is about ("n_agents must be", "dt, v_max: ...")
        names = re.findall(r"\w+", re.split(r":| must ", str(exc), maxsplit=1)[0])
        label = next((sources[name] for name in names if name in sources), where)
        raise ConfigError(f"{label}: {exc}") from None

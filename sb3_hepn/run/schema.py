"""The declared type and range of every config value: one schema for the yaml files, the
command line's ``--hyperparams`` and a run's ``config.yml``.

Each key that a method section may set (the RL Zoo keys, every argument of ``HEPNPPO`` and of
every policy) has a :class:`Field`; :func:`check` turns a value read from yaml into the Python
value the constructors take, or raises :class:`FieldError` with a one-line reason, and
:func:`to_yaml` turns it back. Names stand for classes (``activation_fn: Tanh``,
``optimizer_class: AdamW``) through fixed tables: nothing is ever evaluated. The upper limits
are resource limits: a value beyond them fails at once instead of allocating for minutes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch as th
from stable_baselines3.common.utils import LinearSchedule
from torch import nn

from envs.scripted import EXPERTS

#: names the configs may use for classes
ACTIVATIONS: dict[str, type[nn.Module]] = {
    cls.__name__: cls for cls in (nn.ReLU, nn.Tanh, nn.SiLU, nn.ELU, nn.GELU, nn.LeakyReLU)
}
OPTIMIZERS: dict[str, type[th.optim.Optimizer]] = {
    cls.__name__: cls for cls in (th.optim.Adam, th.optim.AdamW, th.optim.SGD, th.optim.RMSprop)
}
#: the largest network width and the most layers a config may ask for
MAX_WIDTH, MAX_LAYERS = 4096, 16


class FieldError(ValueError):
    """A value outside its field's type or range (the message is one line, without the key)."""


@dataclass(frozen=True)
class Field:
    """The type and range of one config value.

    :param kind: ``"int"``, ``"count"`` (an integer, also written as an integral float like
        ``!!float 2e5``), ``"float"``, ``"bool"``, ``"choice"``, ``"schedule"`` (a number or
        ``lin_<number>``), ``"widths"`` (a list of layer sizes, or ``{pi: [...], vf: [...]}``),
        ``"activation"``, ``"optimizer"`` or ``"optimizer_kwargs"``
    :param low: smallest allowed number
    :param high: largest allowed number
    :param open_low: ``low`` itself is not allowed
    :param optional: ``None`` (yaml ``null``) is allowed
    :param choices: the allowed strings of a ``"choice"``
    """

    kind: str
    low: float = -math.inf
    high: float = math.inf
    open_low: bool = False
    optional: bool = False
    choices: tuple[str, ...] = ()

    def describe(self) -> str:
        if self.kind == "choice":
            return f"one of {list(self.choices)}"
        left = "(" if self.open_low else "["
        bounds = f" in {left}{self.low:g}, {self.high:g}]" if self.kind in ("int", "count", "float", "schedule") else ""
        names = {
            "count": "an integer",
            "int": "an integer",
            "float": "a number",
            "bool": "true or false",
            "schedule": "a number or lin_<number>",
            "widths": "a list of layer sizes",
            "activation": f"one of {sorted(ACTIVATIONS)}",
            "optimizer": f"one of {sorted(OPTIMIZERS)}",
            "optimizer_kwargs": "a mapping of optimizer arguments",
        }
        return names[self.kind] + bounds + (" or null" if self.optional else "")


def _positive(high: float, optional: bool = False) -> Field:
    return Field("float", 0.0, high, open_low=True, optional=optional)


def _nonnegative(high: float) -> Field:
    return Field("float", 0.0, high)


def _width(optional: bool = False) -> Field:
    return Field("int", 1, MAX_WIDTH, optional=optional)


#: the keys of a method section other than the algorithm's and the policy's arguments
ZOO_FIELDS: dict[str, Field] = {
    "n_timesteps": Field("count", 1, 1e12),
    "n_envs": Field("int", 1, 1024),
}

#: ``HEPNPPO``'s constructor arguments that a config may set
ALGO_FIELDS: dict[str, Field] = {
    "learning_rate": Field("schedule", 0.0, 1.0, open_low=True),
    "critic_learning_rate": Field("schedule", 0.0, 1.0, open_low=True),
    "n_steps": Field("int", 1, 1_000_000),
    "batch_size": Field("int", 2, 100_000_000, optional=True),
    "n_epochs": Field("int", 1, 1000),
    "gamma": Field("float", 0.0, 1.0, open_low=True),
    "gae_lambda": Field("float", 0.0, 1.0),
    "clip_range": Field("schedule", 0.0, 10.0, open_low=True),
    "clip_range_vf": Field("schedule", 0.0, 1e6, open_low=True, optional=True),
    "normalize_advantage": Field("bool"),
    "ent_coef": _nonnegative(1e3),
    "vf_coef": _nonnegative(1e3),
    "max_grad_norm": _positive(1e6, optional=True),
    "critic_max_grad_norm": _positive(1e6, optional=True),
    "huber_delta": _positive(1e6, optional=True),
    "partition_coef": _nonnegative(1e6),
    "expert": Field("choice", choices=tuple(EXPERTS), optional=True),
    "imitation_coef": Field("schedule", 0.0, 1e6),
    "gradient_chunk_size": Field("int", 1, 100_000_000, optional=True),
    "target_kl": _positive(1e3, optional=True),
    "stats_window_size": Field("int", 1, 1_000_000),
}

#: every policy argument that a config may set (a policy accepts the ones in its signature)
POLICY_FIELDS: dict[str, Field] = {
    # MAPPOPolicy
    "log_std_init": Field("float", -20.0, 5.0),
    "use_value_norm": Field("bool"),
    "optimizer_class": Field("optimizer"),
    "optimizer_kwargs": Field("optimizer_kwargs", optional=True),
    "normalize_images": Field("bool"),
    # the MLP and ESP
    "net_arch": Field("widths", optional=True),
    "activation_fn": Field("activation"),
    "ortho_init": Field("bool"),
    "feature_norm": Field("bool"),
    "hidden_layer_norm": Field("bool"),
    "consistency_coef": _nonnegative(1e6),
    "value_consistency_coef": _nonnegative(1e6),
    "translation_std": _nonnegative(1e6),
    "reflections": Field("bool"),
    # the graph policies
    "hidden_dim": _width(),
    "n_layers": Field("int", 1, MAX_LAYERS),
    "message_dim": _width(optional=True),
    "use_sin": Field("bool"),
    "team_critic": Field("bool"),
    "n_high_layers": Field("int", 1, MAX_LAYERS),
    "n_clusters": Field("int", 1, 64),
    "pooling": Field("choice", choices=("mean", "sum")),
    "sigma": _positive(1e6),
    "beta": _nonnegative(1e6),
    "coord_hidden_dim": _width(optional=True),
    "mean_radius": _positive(1e6, optional=True),
    # GCS
    "max_depth": Field("int", 1, 64),
    "dag_coef": _nonnegative(1e6),
    "depth_coef": _nonnegative(1e6),
}


def _number(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise FieldError(f"got {type(value).__name__} {value!r}")
    if not math.isfinite(value):
        raise FieldError(f"got {value!r}")
    return value


def _in_range(value: float, field: Field) -> None:
    if not (value > field.low if field.open_low else value >= field.low) or value > field.high:
        raise FieldError(f"got {value!r}")


def _widths(value: Any) -> list[int] | dict[str, list[int]]:
    if isinstance(value, dict):
        if set(value) != {"pi", "vf"}:
            raise FieldError(f"a mapping needs exactly the keys pi and vf, got {sorted(map(str, value))}")
        return {key: _widths(value[key]) for key in ("pi", "vf")}  # type: ignore[misc]
    if not isinstance(value, list) or not 1 <= len(value) <= MAX_LAYERS:
        raise FieldError(f"got {value!r}")
    for size in value:
        if isinstance(size, bool) or not isinstance(size, int) or not 1 <= size <= MAX_WIDTH:
            raise FieldError(f"layer sizes must be integers in [1, {MAX_WIDTH}], got {size!r}")
    return list(value)


def _optimizer_kwargs(value: Any) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise FieldError(f"got {type(value).__name__} {value!r}")
    for key, item in value.items():
        if key in ("lr", "params") or not isinstance(key, str):
            raise FieldError(f"{key!r} is not allowed (the learning rate is learning_rate)")
        items = item if isinstance(item, list) else [item]
        if not items or not all(isinstance(x, bool) or math.isfinite(_number(x)) for x in items):
            raise FieldError(f"{key}: got {item!r}")
    return dict(value)


def check(field: Field, value: Any) -> Any:
    """``value`` (as read from yaml) as the constructors take it, or :class:`FieldError`."""
    if value is None:
        if field.optional:
            return None
        raise FieldError(f"expected {field.describe()}, got null")
    try:
        return _convert(field, value)
    except FieldError as error:
        raise FieldError(f"expected {field.describe()}, {error}") from None


def _convert(field: Field, value: Any) -> Any:
    kind = field.kind
    if kind == "bool":
        if not isinstance(value, bool):
            raise FieldError(f"got {type(value).__name__} {value!r}")
        return value
    if kind == "choice":
        if value not in field.choices:
            raise FieldError(f"got {value!r}")
        return value
    if kind == "schedule":
        if isinstance(value, str) and value.startswith("lin_"):
            try:
                start = float(value[4:])
            except ValueError:
                raise FieldError(f"bad schedule {value!r}") from None
            _in_range(_number(start), field)
            return LinearSchedule(start, 0.0, 1.0)
        _in_range(_number(value), field)
        return float(value)
    if kind in ("int", "count"):
        number = _number(value)
        if isinstance(number, float) and not (kind == "count" and number.is_integer()):
            raise FieldError(f"got {type(value).__name__} {value!r}")
        _in_range(number, field)
        return int(number)
    if kind == "float":
        _in_range(_number(value), field)
        return float(value)
    if kind == "widths":
        return _widths(value)
    if kind in ("activation", "optimizer"):
        table = ACTIVATIONS if kind == "activation" else OPTIMIZERS
        if isinstance(value, type) and value in table.values():  # already converted (Python callers)
            return value
        if value not in table:
            raise FieldError(f"got {value!r}")
        return table[value]
    if kind == "optimizer_kwargs":
        return _optimizer_kwargs(value)
    raise AssertionError(f"unknown field kind {kind!r}")


def to_yaml(value: Any) -> Any:
    """The yaml form of a checked value: ``lin_<x>`` for a linear schedule, names for classes."""
    if isinstance(value, LinearSchedule):
        return f"lin_{value.start!r}"
    if isinstance(value, type):
        return value.__name__
    if isinstance(value, dict):
        return {key: to_yaml(item) for key, item in value.items()}
    return value

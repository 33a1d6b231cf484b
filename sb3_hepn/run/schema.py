"""The declared type and range of every config value: one schema for the yaml files, the
command line's ``--hyperparams`` and a run's ``config.yml``.

Each key that a method section may set (the RL Zoo keys, every argument of ``HEPNPPO``, of
``HEPNSAC`` and of every policy) has a :class:`Field`; a key that the two trainers read
differently (``ent_coef``: a number to ``HEPNPPO``, also ``"auto"`` to ``HEPNSAC``;
``batch_size``: rows or teams) has a field per trainer (:data:`ALGO_FIELDS`, :data:`SAC_FIELDS`,
and :data:`SAC_POLICY_FIELDS` for their policies; ``sb3_hepn.run.algos`` says which a method
reads). :func:`check` turns a value read from yaml into the Python value the constructors take,
or raises :class:`FieldError` with a one-line reason (values quoted through :func:`short_repr`,
at most :data:`MAX_REPR_CHARS` characters), and :func:`to_yaml` turns it back. A number field
also takes a number written as a string: PyYAML reads YAML 1.1, where ``1e-3`` and ``5E-4`` (no
dot) are strings (:func:`number_from_text`). Names stand for classes (``activation_fn: Tanh``,
``optimizer_class: AdamW``) through fixed tables: nothing is ever evaluated. The upper limits
are resource limits: a value beyond them fails at once instead of allocating for minutes.
"""

from __future__ import annotations

import math
import re
import reprlib
from dataclasses import dataclass
from decimal import Decimal
from typing import Any

import torch as th
from stable_baselines3.common.utils import LinearSchedule
from torch import nn

from envs.scripted import EXPERTS
from sb3_hepn.common.wrappers import REWARD_CREDITS
from sb3_hepn.nn.hepn import READOUTS
from sb3_hepn.nn.hierarchy import PARTITIONS
from sb3_hepn.policies.base import ACTION_SQUASHES
from sb3_hepn.sac.critics import Q_FORMS
from sb3_hepn.sac.policies import NETWORKS

#: names the configs may use for classes
ACTIVATIONS: dict[str, type[nn.Module]] = {
    cls.__name__: cls for cls in (nn.ReLU, nn.Tanh, nn.SiLU, nn.ELU, nn.GELU, nn.LeakyReLU)
}
OPTIMIZERS: dict[str, type[th.optim.Optimizer]] = {
    cls.__name__: cls for cls in (th.optim.Adam, th.optim.AdamW, th.optim.SGD, th.optim.RMSprop)
}
#: the largest network width and the most layers a config may ask for
MAX_WIDTH, MAX_LAYERS = 4096, 16
#: the longest quoted value in a message, and the longest string read as a number
MAX_REPR_CHARS, MAX_NUMBER_CHARS = 60, 64
#: a decimal or scientific literal (``2``, ``-0.5``, ``.5``, ``1e-3``, ``+2.5E-2``); no nan or inf
NUMBER_LITERAL = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")


class _ShortRepr(reprlib.Repr):
    """``reprlib`` limits, and no ``repr`` of a huge int (Python refuses more than 4,300 digits)."""

    def __init__(self) -> None:
        super().__init__()
        self.maxstring = self.maxother = self.maxlong = MAX_REPR_CHARS
        self.maxlist = self.maxtuple = self.maxdict = self.maxset = 4
        self.maxlevel = 2

    def repr_int(self, x: int, level: int) -> str:
        if x.bit_length() > 3 * MAX_REPR_CHARS:  # more digits than a message shows
            return f"<an integer of about {int(x.bit_length() * math.log10(2)) + 1:,} digits>"
        return super().repr_int(x, level)


_SHORT_REPR = _ShortRepr()


def short_repr(value: Any) -> str:
    """``repr(value)`` for a one-line message: at most :data:`MAX_REPR_CHARS` characters.

    :param value: any value read from yaml (a long string, a huge int, a deep list)
    """
    text = _SHORT_REPR.repr(value)
    return text if len(text) <= MAX_REPR_CHARS else text[: MAX_REPR_CHARS - 3] + "..."


def number_from_text(text: str) -> int | float | None:
    """The number a string spells (``"1e-3"`` -> ``0.001``, ``"3e2"`` -> ``300``), or ``None``.

    Only decimal and scientific literals of at most :data:`MAX_NUMBER_CHARS` characters count
    (no ``nan``, ``inf``, underscores or spaces); an exactly integral one is an ``int``. A literal
    beyond float range gives ``inf``, which the range checks refuse.

    :param text: the string as read from yaml
    """
    if len(text) > MAX_NUMBER_CHARS or not NUMBER_LITERAL.fullmatch(text):
        return None
    if re.fullmatch(r"[+-]?[0-9]+", text):
        return int(text)
    number = float(text)
    if number.is_integer() and abs(number) < 2**53 and Decimal(text) == int(number):
        return int(number)
    return number


class FieldError(ValueError):
    """A value outside its field's type or range (the message is one line, without the key)."""


@dataclass(frozen=True)
class Field:
    """The type and range of one config value.

    :param kind: ``"int"``, ``"count"`` (an integer, also written as an integral float like
        ``!!float 2e5``), ``"float"``, ``"bool"``, ``"choice"``, ``"schedule"`` (a number or
        ``lin_<number>``), ``"auto"`` (a number or one of the words of ``choices``; a word ending
        in ``_`` takes a positive number after it: ``auto_0.1``), ``"widths"`` (a list of layer
        sizes, or a mapping of the two names of ``choices`` to lists: ``{pi: [...], vf: [...]}``),
        ``"activation"``, ``"optimizer"`` or ``"optimizer_kwargs"``
    :param low: smallest allowed number
    :param high: largest allowed number
    :param open_low: ``low`` itself is not allowed
    :param optional: ``None`` (yaml ``null``) is allowed
    :param choices: the allowed strings of a ``"choice"``, the words of an ``"auto"``, the keys of
        the mapping form of ``"widths"``
    :param also: integers allowed besides the range of an ``"int"`` (``gradient_steps: -1``)
    """

    kind: str
    low: float = -math.inf
    high: float = math.inf
    open_low: bool = False
    optional: bool = False
    choices: tuple[str, ...] = ()
    also: tuple[int, ...] = ()

    def describe(self) -> str:
        if self.kind == "choice":
            return f"one of {list(self.choices)}"
        left = "(" if self.open_low else "["
        numeric = ("int", "count", "float", "schedule", "auto")
        bounds = f" in {left}{self.low:g}, {self.high:g}]" if self.kind in numeric else ""
        names = {
            "count": "an integer",
            "int": "an integer",
            "float": "a number",
            "bool": "true or false",
            "schedule": "a number or lin_<number>",
            "auto": " or ".join(w + "<number>" if w.endswith("_") else w for w in self.choices) + " or a number",
            "widths": "a list of layer sizes"
            + (f" or {{{': [...], '.join(self.choices)}: [...]}}" if self.choices else ""),
            "activation": f"one of {sorted(ACTIVATIONS)}",
            "optimizer": f"one of {sorted(OPTIMIZERS)}",
            "optimizer_kwargs": "a mapping of optimizer arguments",
        }
        extra = "".join(f" or {value}" for value in self.also)
        return names[self.kind] + bounds + extra + (" or null" if self.optional else "")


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
    "reward_credit": Field("choice", choices=REWARD_CREDITS),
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

#: ``HEPNSAC``'s constructor arguments that a config may set (the off-policy methods). Its own
#: fields where a key of :data:`ALGO_FIELDS` means something else to it: ``batch_size`` counts
#: teams and is required, ``ent_coef`` may be learned (``auto``, ``auto_<initial value>``)
SAC_FIELDS: dict[str, Field] = {
    "learning_rate": Field("schedule", 0.0, 1.0, open_low=True),
    "buffer_size": Field("count", 1, 1e9),  # rows (agent transitions); the memory is checked too
    "learning_starts": Field("count", 0, 1e12),  # rows collected before the first update
    "batch_size": Field("int", 1, 65_536),  # teams per gradient step (batch_size x N rows)
    "tau": Field("float", 0.0, 1.0, open_low=True),
    "gamma": Field("float", 0.0, 1.0, open_low=True),
    "train_freq": Field("int", 1, 1_000_000),  # VecEnv steps between updates
    "gradient_steps": Field("int", 1, 100_000, also=(-1,)),  # -1: as many as VecEnv steps collected
    "ent_coef": Field("auto", 0.0, 1e3, choices=("auto", "auto_")),
    "target_update_interval": Field("int", 1, 1_000_000),
    "target_entropy": Field("auto", -1e3, 1e3, choices=("auto",)),
    "partition_coef": _nonnegative(1e6),
    "stats_window_size": Field("int", 1, 1_000_000),
}

#: every policy argument that a config may set (a policy accepts the ones in its signature)
POLICY_FIELDS: dict[str, Field] = {
    # MAPPOPolicy
    "log_std_init": Field("float", -20.0, 5.0),
    "use_value_norm": Field("bool"),
    "action_squash": Field("choice", choices=ACTION_SQUASHES, optional=True),
    "optimizer_class": Field("optimizer"),
    "optimizer_kwargs": Field("optimizer_kwargs", optional=True),
    "normalize_images": Field("bool"),
    # the MLP and ESP
    "net_arch": Field("widths", optional=True, choices=("pi", "vf")),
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
    "partition": Field("choice", choices=PARTITIONS),
    "partition_k": Field("int", 1, 64),
    "assignment_temperature": _positive(1e6),
    "readout": Field("choice", choices=READOUTS),
    "residual_hierarchy": Field("bool"),
    "cluster_scalars": Field("bool"),
    "pooling": Field("choice", choices=("mean", "sum")),
    "sigma": _positive(1e6),
    "beta": _nonnegative(1e6),
    "coord_hidden_dim": _width(optional=True),
    "mean_radius": _positive(1e6, optional=True),
    # GCS
    "max_depth": Field("int", 1, 64),
    "dag_coef": _nonnegative(1e6),
    "depth_coef": _nonnegative(1e6),
    # HEPNSAC's policies
    "network": Field("choice", choices=NETWORKS),
    "q_form": Field("choice", choices=Q_FORMS),
    "n_critics": Field("int", 1, 16),
}

#: the policy arguments of ``HEPNSAC``'s policies: :data:`POLICY_FIELDS`, but an MLP's
#: ``net_arch`` maps the actor and the Q networks (``{pi: [...], qf: [...]}``, SB3's SAC)
SAC_POLICY_FIELDS: dict[str, Field] = {
    **POLICY_FIELDS,
    "net_arch": Field("widths", optional=True, choices=("pi", "qf")),
}


def _number(value: Any) -> int | float:
    """An int, a finite float, or a string that spells one (:func:`number_from_text`)."""
    number = number_from_text(value) if isinstance(value, str) else value
    if isinstance(number, bool) or not isinstance(number, (int, float)):
        raise FieldError(f"got {type(value).__name__} {short_repr(value)}")
    if isinstance(number, float) and not math.isfinite(number):  # an int is never inf (and may not fit a float)
        raise FieldError(f"got {short_repr(value)}")
    return number


def _in_range(number: float, field: Field, value: Any) -> None:
    """``number`` (read from ``value``, which the message quotes) within the field's range."""
    if not (number > field.low if field.open_low else number >= field.low) or number > field.high:
        raise FieldError(f"got {short_repr(value)}")


def _widths(value: Any, keys: tuple[str, ...]) -> list[int] | dict[str, list[int]]:
    if isinstance(value, dict) and keys:
        if set(value) != set(keys):
            raise FieldError(
                f"a mapping needs exactly the keys {' and '.join(keys)}, got {short_repr(sorted(map(str, value)))}"
            )
        return {key: _widths(value[key], ()) for key in keys}  # type: ignore[misc]
    if not isinstance(value, list) or not 1 <= len(value) <= MAX_LAYERS:
        raise FieldError(f"got {short_repr(value)}")
    for size in value:
        if isinstance(size, bool) or not isinstance(size, int) or not 1 <= size <= MAX_WIDTH:
            raise FieldError(f"layer sizes must be integers in [1, {MAX_WIDTH}], got {short_repr(size)}")
    return list(value)


def _optimizer_kwargs(value: Any) -> dict[str, Any]:
    """A mapping of names to numbers, booleans or lists of them (numbers as strings converted);
    whether the optimizer takes them is checked by building it (:mod:`sb3_hepn.run.config`)."""
    if not isinstance(value, dict):
        raise FieldError(f"got {type(value).__name__} {short_repr(value)}")
    kwargs: dict[str, Any] = {}
    for key, item in value.items():
        if key in ("lr", "params") or not isinstance(key, str):
            raise FieldError(f"{short_repr(key)} is not allowed (the learning rate is learning_rate)")
        items = item if isinstance(item, list) else [item]
        try:
            numbers = [x if isinstance(x, bool) else _number(x) for x in items]
        except FieldError:
            numbers = []
        if not numbers:
            raise FieldError(f"{key}: got {short_repr(item)}")
        kwargs[key] = numbers if isinstance(item, list) else numbers[0]
    return kwargs


def _auto(field: Field, value: Any) -> str | float:
    """An ``"auto"`` field's value: one of its words (``"auto"``), a word ending in ``_`` and a
    positive number within the range (``"auto_0.1"``, kept as the string SB3 reads), or a number
    within the range."""
    if isinstance(value, str) and value in field.choices and not value.endswith("_"):
        return value
    for word in field.choices:
        if word.endswith("_") and isinstance(value, str) and value.startswith(word):
            number = number_from_text(value[len(word) :])
            if number is None or not 0 < number <= field.high:
                raise FieldError(f"got {short_repr(value)} (the number after {word} must be in (0, {field.high:g}])")
            return value
    number = _number(value)
    _in_range(number, field, value)
    return float(number)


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
            raise FieldError(f"got {type(value).__name__} {short_repr(value)}")
        return value
    if kind == "choice":
        if not isinstance(value, str) or value not in field.choices:
            raise FieldError(f"got {short_repr(value)}")
        return value
    if kind == "schedule":
        if isinstance(value, str) and value.startswith("lin_"):
            start = number_from_text(value[4:])
            if start is None:
                raise FieldError(f"bad schedule {short_repr(value)}")
            _in_range(_number(start), field, value)
            return LinearSchedule(float(start), 0.0, 1.0)
        number = _number(value)
        _in_range(number, field, value)
        return float(number)
    if kind in ("int", "count"):
        number = _number(value)  # a string spelling an integer ("3e2") is already an int
        if isinstance(number, float) and not (kind == "count" and number.is_integer()):
            raise FieldError(f"got {type(value).__name__} {short_repr(value)}")
        if number not in field.also:
            _in_range(number, field, value)
        return int(number)
    if kind == "float":
        number = _number(value)
        _in_range(number, field, value)
        return float(number)
    if kind == "auto":
        return _auto(field, value)
    if kind == "widths":
        return _widths(value, field.choices)
    if kind in ("activation", "optimizer"):
        table = ACTIVATIONS if kind == "activation" else OPTIMIZERS
        if isinstance(value, type) and value in table.values():  # already converted (Python callers)
            return value
        if not isinstance(value, str) or value not in table:
            raise FieldError(f"got {short_repr(value)}")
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

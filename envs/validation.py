"""Checks of the swarm envs' constructor arguments, reset options and actions, shared by every task.

Each check returns the value in its canonical form (``int``, ``float``, ``bool``, ``str`` or a
float64 array) or raises ``ValueError`` with a message that starts with the argument's name (or,
for arrays, with the option key or ``actions[agent]``), then says what was expected and what
was given, e.g. ``"visual_range must be a real number in [1e-06, 1e+06] or inf, got '1.0' (str)"``.
Wrong types raise ``ValueError`` too, so that every bad value is reported the same way.

Numbers must be real ``int`` / ``float`` (numpy scalars allowed), never ``bool``, ``str`` or
``complex``; integers must be integers; booleans must be ``bool``. The limits below keep every
float32 observation and every reward finite (see :class:`envs.engine.SwarmEnv`):

- :data:`MAGNITUDE_LIMIT`: the largest finite real argument, and the largest position bound;
- :data:`POSITIVE_MIN`: the smallest positive length, time or speed;
- :data:`REWARD_LIMIT`: the largest bound on ``|reward|`` of one step a task may have;
- :data:`MAX_AGENTS`, :data:`MAX_ENTITIES`, :data:`MAX_CYCLES`: sizes.
"""

from __future__ import annotations

from typing import Any

import numpy as np

#: largest magnitude of a finite real argument and of any position an observation can hold
MAGNITUDE_LIMIT = 1e6
#: smallest value of a positive argument (lengths, times, speeds): below it float32 has no resolution
#: left next to positions of order one
POSITIVE_MIN = 1e-6
#: largest allowed bound on the magnitude of one step's reward
REWARD_LIMIT = 1e9
#: largest number of agents (observation rows hold ``N - 1`` agent slots each: O(N^2) memory)
MAX_AGENTS = 1024
#: largest number of entities of one kind (pools, obstacles)
MAX_ENTITIES = 1024
#: largest episode length
MAX_CYCLES = 1_000_000

#: ``(low, high)`` of the real arguments: positive, non-negative, any sign
POSITIVE = (POSITIVE_MIN, MAGNITUDE_LIMIT)
NON_NEGATIVE = (0.0, MAGNITUDE_LIMIT)
SIGNED = (-MAGNITUDE_LIMIT, MAGNITUDE_LIMIT)

_REAL_KINDS = "iuf"  # numpy dtype kinds of real numbers (bool, complex, str, object excluded)


def describe(value: Any) -> str:
    """A short ``repr`` of ``value`` and its type name, for error messages."""
    try:
        text = repr(value)
    except ValueError:  # e.g. an int too long to print
        text = f"<{type(value).__name__} object>"
    if len(text) > 80:
        text = text[:77] + "..."
    return f"{text} ({type(value).__name__})"


def is_real(value: Any) -> bool:
    """Whether ``value`` is a real scalar: ``int``, ``float`` or a numpy integer/floating, not ``bool``."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def check_int(name: str, value: Any, low: int, high: int) -> int:
    """An integer in ``[low, high]`` (``int`` or numpy integer, not ``bool``).

    :param name: the argument's name (starts the error message)
    :param value: the value to check
    :param low: smallest allowed value
    :param high: largest allowed value
    :return: ``value`` as ``int``
    """
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or not low <= value <= high:
        raise ValueError(f"{name} must be an integer in [{low}, {high}], got {describe(value)}")
    return int(value)


def check_real(name: str, value: Any, interval: tuple[float, float] = POSITIVE, allow_inf: bool = False) -> float:
    """A real number in ``interval`` (or ``+inf`` if ``allow_inf``).

    :param name: the argument's name (starts the error message)
    :param value: the value to check
    :param interval: ``(low, high)``, both included: :data:`POSITIVE`, :data:`NON_NEGATIVE` or :data:`SIGNED`
    :param allow_inf: also accept ``inf`` (e.g. an unlimited visual range)
    :return: ``value`` as ``float``
    """
    low, high = interval
    # compare before float(): a huge int would overflow, and NaN fails every comparison
    if is_real(value) and ((low <= value <= high) or (allow_inf and value == np.inf)):
        return float(value)
    what = f"a real number in [{low:g}, {high:g}]" + (" or inf" if allow_inf else "")
    raise ValueError(f"{name} must be {what}, got {describe(value)}")


def check_bool(name: str, value: Any) -> bool:
    """``True`` or ``False`` (``bool`` or numpy bool, not ``0``/``1`` or a string)."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False, got {describe(value)}")
    return bool(value)


def check_choice(name: str, value: Any, choices: tuple[str, ...], allow_none: bool = False) -> str | None:
    """One of the strings ``choices`` (or ``None`` if ``allow_none``)."""
    if (value is None and allow_none) or (isinstance(value, str) and value in choices):
        return None if value is None else str(value)
    allowed = ("None or " if allow_none else "") + f"one of {choices}"
    raise ValueError(f"{name} must be {allowed}, got {describe(value)}")


def check_speed_box(name: str, value: Any) -> np.ndarray:
    """A positive number or a pair of them, e.g. the speed limit per axis ``(v_max_x, v_max_y)``.

    :return: ``(2,)`` float64
    """
    items = (value, value) if is_real(value) else value
    sequence = isinstance(items, (tuple, list)) or (isinstance(items, np.ndarray) and items.ndim == 1)
    if sequence and len(items) == 2:  # the elements are checked one by one
        try:
            return np.array([check_real(name, v) for v in items])
        except ValueError:
            pass
    raise ValueError(
        f"{name} must be a real number in [{POSITIVE[0]:g}, {POSITIVE[1]:g}] or a pair of them, got {describe(value)}"
    )


def real_array(name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    """A finite real array of ``shape`` (ints or floats; no bool, complex, str or object entries).

    :param name: how the message names the value (an option key, ``actions['agent_0']``)
    :param value: an array or nested sequence
    :param shape: the required shape
    :return: a float64 copy
    """
    try:
        array = np.asarray(value)
    except (ValueError, TypeError):  # ragged nested sequences
        raise ValueError(f"{name} must be a real array of shape {shape}, got {describe(value)}") from None
    if array.dtype.kind not in _REAL_KINDS:
        raise ValueError(f"{name} must hold real numbers, got dtype {array.dtype} ({describe(value)})")
    if array.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {array.shape}")
    array = array.astype(np.float64)
    if not np.isfinite(array).all():
        raise ValueError(f"{name} contains NaN or inf")
    return array


def check_norms(name: str, vectors: np.ndarray, limit: float, what: str, hint: str = "") -> np.ndarray:
    """Every vector on the last axis of ``vectors`` has norm ``<= limit``.

    :param name: how the message names the value
    :param vectors: ``(..., 2)`` finite array
    :param limit: largest allowed norm
    :param what: what ``limit`` is, for the message
    :param hint: how to raise the limit, appended to the message
    :return: ``vectors``
    """
    norms = np.linalg.norm(vectors, axis=-1)
    if not (norms <= limit).all():
        raise ValueError(
            f"{name}: a vector of norm {norms.max():.6g} exceeds {what} = {limit:.6g}" + (f"; {hint}" if hint else "")
        )
    return vectors


def check_limit(names: str, what: str, value: float, limit: float) -> None:
    """A quantity derived from several arguments stays ``<= limit``.

    :param names: the arguments it depends on, comma-separated (start the message)
    :param what: the quantity, e.g. its formula
    :param value: its value
    :param limit: the largest allowed value
    """
    if not value <= limit:
        raise ValueError(f"{names}: {what} = {value:.6g} exceeds the limit {limit:g}; use smaller values")


__all__ = [
    "MAGNITUDE_LIMIT",
    "POSITIVE_MIN",
    "REWARD_LIMIT",
    "MAX_AGENTS",
    "MAX_ENTITIES",
    "MAX_CYCLES",
    "POSITIVE",
    "NON_NEGATIVE",
    "SIGNED",
    "describe",
    "is_real",
    "check_int",
    "check_real",
    "check_bool",
    "check_choice",
    "check_speed_box",
    "real_array",
    "check_norms",
    "check_limit",
]

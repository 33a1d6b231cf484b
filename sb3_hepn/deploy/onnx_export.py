"""Export the actor of a trained policy to ONNX, and check the export with onnxruntime.

:func:`export_actor_onnx` writes the **actor only** (decentralised: one agent's local
observation in, its mean velocity command out); :func:`export_gcs_onnx` writes GCS's team
decision or its halves (:func:`trace_to_onnx` does the tracing and the metadata of both);
:func:`check_onnx` checks that onnxruntime
reproduces torch on real or synthetic observation rows. Run it from the command line with
``python -m sb3_hepn export``; :class:`sb3_hepn.deploy.controller.Controller` runs an exported file.

Exported graph: input ``"observation"`` ``(B, layout.actor.size)`` float32 (the actor part of
the observation rows, i.e. ``env.observation_rows``), output ``"action"`` ``(B, 2)``
float32, with a dynamic batch axis ``B``. By default the output is the **raw** Gaussian mean,
which may lie outside the action box (the envs clip commands to the box, and so does the
Controller); ``clip=True`` clamps it to the action space's bounds inside the graph. A policy
with ``action_squash`` exports its deterministic action, the squashed mean ``f(mean)`` (inside
the disc of radius ``v_max``), and records the squash in ``sb3_hepn.action_squash``; so does a
HEPNSAC policy, whose actor always squashes (:class:`SACActorView`: the command
``radial_tanh(v * mean, v)`` and the log-std in the env's units).

**Identity and integrity.** Every file records what it is for in its ``metadata_props``
(prefixed ``sb3_hepn.``): the observation layout's slot types (``layout``), and, where the
exporter is told, the ``task``, its ``env_kwargs`` and the ``method``;
:meth:`Controller.from_onnx <sb3_hepn.Controller.from_onnx>` refuses a file of another task or
layout. It also records its own sha256 (``sha256``, taken with that value zeroed), so
:func:`onnx_session` refuses a truncated or damaged file (a one-line ``ValueError``) before
onnxruntime parses it. An export writes a temporary file beside the target, checks it,
fsyncs it and renames it over the target: a failed export leaves the old file as it was.

Only numpy and the numpy-only :mod:`envs` are imported at module level (the Controller uses
:func:`onnx_session` on robots without torch); torch, onnx and onnxruntime where they are used.
"""

from __future__ import annotations

import hashlib
import importlib
import io
import json
import os
import re
import warnings
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from envs import NODE_TYPES, REGISTRY, GraphLayout, make_parallel_env

__all__ = [
    "SACActorView",
    "export_actor_onnx",
    "export_gcs_onnx",
    "check_onnx",
    "synthetic_observations",
    "env_observations",
    "onnx_session",
    "read_onnx",
]

#: ``metadata_props`` keys written into the exported ONNX model
META_PREFIX = "sb3_hepn."
#: the metadata format this version writes (``sb3_hepn.format``); files without it are of
#: format 1 (no identity, no checksum), read with the checks of their time
META_FORMAT = 2
#: the key of the file's own sha256, taken over the file with its 64 hex digits set to ``"0"``
CHECKSUM_KEY = META_PREFIX + "sha256"
_PLACEHOLDER = b"0" * 64
# the serialised StringStringEntryProto of the checksum: key (field 1), value (field 2, 64 bytes)
_CHECKSUM_ENTRY = re.compile(
    b"\x0a" + bytes([len(CHECKSUM_KEY)]) + re.escape(CHECKSUM_KEY.encode()) + b"\x12\x40([0-9a-f]{64})"
)
# names only a file of format 2 holds (its first two entries: a damaged or truncated one keeps one of
# them); a tool that rewrites a file on purpose removes both, and the file is read without a checksum
_FORMAT2_MARKERS = tuple((META_PREFIX + key).encode() for key in ("format", "sha256"))


def as_policy(model_or_policy: Any):
    """The :class:`~sb3_hepn.policies.base.MAPPOPolicy` of a model (``model.policy``) or the policy
    itself; for a :class:`~sb3_hepn.HEPNSAC` model or its
    :class:`~sb3_hepn.sac.policies.TeamSACPolicy`, its actor seen the same way (:class:`SACActorView`)."""
    from sb3_hepn.policies.base import MAPPOPolicy
    from sb3_hepn.sac.policies import TeamSACPolicy

    policy = getattr(model_or_policy, "policy", model_or_policy)
    if isinstance(policy, (MAPPOPolicy, SACActorView)):
        return policy
    if isinstance(policy, TeamSACPolicy):
        return SACActorView(policy)
    raise TypeError(
        f"expected a HEPNPPO or HEPNSAC model, a MAPPOPolicy or a TeamSACPolicy, got {type(model_or_policy).__name__}"
    )


class SACActorView:
    """The actor of a :class:`~sb3_hepn.sac.policies.TeamSACPolicy` as the exporter and the
    :class:`~sb3_hepn.deploy.controller.Controller` read a MAPPOPolicy's (``actor``,
    ``squash_actions``, ``log_std``, ``action_squash``, ``layout``), in the env's units.

    HEPNSAC's actor draws ``u ~ N(mean(o), sigma^2 I)`` and acts ``v f(u)``, with ``f`` the radial
    tanh onto the unit disc and ``v`` the action box's bound (SB3's scaled units). Here ``actor`` is
    the Gaussian mean in the env's units, ``v * mean_net(o)``, and ``squash_actions`` the radial tanh
    of radius ``v``: ``radial_tanh(v * mean, v) = v f(mean)``, the command of the policy's
    deterministic ``predict``. ``log_std`` is the actor's clamped log standard deviation plus
    ``log v``, so the Controller's ``radial_tanh(radial_atanh(action, v) + exp(log_std) z, v)``
    draws ``v f(u)``: the policy's own distribution.

    :param policy: the policy (its weights are used, not copied)
    """

    #: the squash of the deterministic action (the exports record it)
    action_squash = "radial_tanh"

    def __init__(self, policy: Any) -> None:
        self.wrapped = policy
        self.layout, self.action_space = policy.layout, policy.action_space
        self.radius = float(policy.action_radius)
        self.actor = _scaled_mean(policy.actor.mean_net, self.radius)

    @property
    def class_name(self) -> str:
        """The policy's class name (what an export records as ``sb3_hepn.policy``)."""
        return type(self.wrapped).__name__

    @property
    def device(self) -> Any:
        return self.wrapped.device

    @property
    def training(self) -> bool:
        return self.wrapped.training

    def set_training_mode(self, mode: bool) -> None:
        self.wrapped.set_training_mode(mode)

    def to(self, device: Any) -> SACActorView:
        self.wrapped.to(device)
        return self

    @property
    def log_std(self) -> Any:
        """``(1,)`` the log standard deviation in the env's units (``clamped log_std + log v``)."""
        import math

        return self.wrapped.actor.clamped_log_std().detach() + math.log(self.radius)

    def squash_actions(self, mean_actions: Any) -> Any:
        """``radial_tanh(mean_actions, v)``: the deterministic command of the env-unit means."""
        from sb3_hepn.policies.distributions import radial_tanh

        return radial_tanh(mean_actions, self.radius)


def _scaled_mean(mean_net: Any, radius: float) -> Any:
    """A module ``rows -> radius * mean_net(rows)`` over the same ``mean_net`` (not a copy)."""
    from torch import nn

    class ScaledMean(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.mean_net = mean_net

        def forward(self, rows: Any) -> Any:
            return radius * self.mean_net(rows)

    return ScaledMean()


def torch_actor(policy) -> Callable[[np.ndarray], np.ndarray]:
    """``local rows (B, D) -> deterministic actions (B, act_dim)`` of a torch policy (the means, squashed
    with ``action_squash``), in eval mode, no grad."""
    import torch as th

    def run(rows: np.ndarray) -> np.ndarray:
        policy.set_training_mode(False)
        with th.no_grad():
            x = th.as_tensor(np.asarray(rows, dtype=np.float32), device=policy.device)
            return policy.squash_actions(policy.actor(x)).cpu().numpy()

    return run


# ---------------------------------------------------------------------- observations for checks
def synthetic_observations(layout, n: int = 64, seed: int = 0, p_present: float = 0.7) -> np.ndarray:
    """``n`` random but well-formed actor rows of ``layout`` (a :class:`envs.layout.GraphLayout`).

    Each slot is present with probability ``p_present`` (else all zeros, like a node outside
    the visual range); a present slot has its type one-hot, a relative position in the unit
    disc, a velocity in ``[-1, 1]^2``, the matching distance and ``cos``/``sin`` from a random
    ego heading, and random 0/1 extras. At least one row has every slot absent.
    """
    rng = np.random.default_rng(seed)
    from envs.layout import EGO_DIM, NODE_TYPES

    f = layout.offsets()
    rows = np.zeros((n, layout.size), np.float32)
    rows[:, :2] = rng.uniform(-2.0, 2.0, (n, 2))
    rows[:, 2:EGO_DIM] = rng.uniform(-1.0, 1.0, (n, 2))
    slots = rows[:, EGO_DIM:].reshape(n, layout.n_slots, layout.slot_dim)  # a view
    present = rng.random((n, layout.n_slots)) < p_present
    present[0] = False
    r = np.sqrt(rng.random((n, layout.n_slots))) + 1e-3
    phi = rng.uniform(-np.pi, np.pi, (n, layout.n_slots))
    heading = rng.uniform(-np.pi, np.pi, (n, 1))
    types = np.array([NODE_TYPES.index(t) for t in layout.slot_types], dtype=np.int64)
    slots[..., f["present"].start] = 1.0
    slots[:, np.arange(layout.n_slots), f["type"].start + types] = 1.0
    slots[..., f["rel_pos"]] = np.stack([r * np.cos(phi), r * np.sin(phi)], -1)
    slots[..., f["vel"]] = rng.uniform(-1.0, 1.0, (n, layout.n_slots, 2))
    slots[..., f["dist"].start] = r
    slots[..., f["cos"].start] = np.cos(phi - heading)
    slots[..., f["sin"].start] = np.sin(phi - heading)
    slots[..., f["extra"]] = rng.integers(0, 2, (n, layout.n_slots, layout.n_extra))
    slots *= present[..., None]
    return rows


def env_observations(
    task: str | Any, env_kwargs: dict[str, Any] | None = None, n: int = 64, seed: int = 0
) -> np.ndarray:
    """``n`` real actor rows (``env.observation_rows``) of ``task`` from resets and random steps.

    :param task: a task name (one of ``envs.TASKS``) or a swarm env instance
    :param env_kwargs: the task's constructor arguments (with a task name)
    """
    env = make_parallel_env(task, **dict(env_kwargs or {})) if isinstance(task, str) else task.unwrapped
    rng = np.random.default_rng(seed)
    rows: list[np.ndarray] = []
    count, episode = 0, 0
    env.reset(seed=seed)
    while count < n:
        rows.append(np.array(env.observation_rows, dtype=np.float32))
        count += len(rows[-1])
        v = env.v_max
        env.step({a: rng.uniform(-v, v) for a in env.agents})
        if not env.agents:
            episode += 1
            env.reset(seed=seed + episode)
    return np.concatenate(rows)[:n]


# ---------------------------------------------------------------------- ONNX export
def export_actor_onnx(
    model_or_policy: Any,
    path: str | Path,
    opset: int = 17,
    clip: bool = False,
    task: str | None = None,
    env_kwargs: dict[str, Any] | None = None,
    method: str | None = None,
    check: Callable[[Path], Any] | None = None,
) -> Path:
    """Export the actor of a trained policy to ONNX (the critic and ``log_std`` are not in the graph).

    The graph maps ``"observation"`` ``(B, layout.actor.size)`` float32, the actor (local) part
    of the observation rows, to ``"action"`` ``(B, act_dim)`` float32, the mean of the policy
    (its deterministic action; with ``action_squash``, the squashed mean ``f(mean)``). ``B`` is
    a dynamic axis. Uses torch's TorchScript exporter (``dynamo=False``). The model's
    ``metadata_props`` record ``sb3_hepn.format``,
    ``sb3_hepn.sha256`` (the file's checksum), ``sb3_hepn.policy`` (class name),
    ``sb3_hepn.actor_size``, ``sb3_hepn.layout`` (the actor layout's ``slot_types`` and
    ``extra_names``, JSON), ``sb3_hepn.action_low`` / ``action_high`` (JSON lists),
    ``sb3_hepn.log_std`` (for stochastic actions in :class:`Controller`), ``sb3_hepn.clipped``,
    ``sb3_hepn.action_squash`` (only for a policy with the option) and, when given,
    ``sb3_hepn.task``, ``sb3_hepn.env_kwargs`` (JSON) and ``sb3_hepn.method``.

    The file is written atomically (:func:`trace_to_onnx`): a failed export leaves ``path`` as it was.

    :param model_or_policy: a :class:`~sb3_hepn.HEPNPPO` model or its
        :class:`~sb3_hepn.policies.base.MAPPOPolicy` (HEPN or MLP), or a :class:`~sb3_hepn.HEPNSAC`
        model or its policy: its deterministic command ``radial_tanh(v * mean, v)``, with
        ``action_squash="radial_tanh"`` and ``log_std`` in the env's units (:class:`SACActorView`)
    :param path: the ``.onnx`` file to write (parent folders are created)
    :param opset: ONNX opset version
    :param clip: clamp the output to the action space's bounds inside the graph. Default
        ``False``: the raw mean, as the torch actor returns it (the envs clip anyway)
    :param task: the task the policy was trained on (one of ``envs.TASKS``), recorded for
        :meth:`Controller.from_onnx <sb3_hepn.Controller.from_onnx>`; its env (with
        ``env_kwargs``) must have the policy's observation layout
    :param env_kwargs: the task's constructor arguments in training (JSON-serialisable; needs ``task``)
    :param method: the method's name (a key of :data:`sb3_hepn.run.algos.ALGOS`, e.g. ``"hepn"``)
    :param check: called with the complete temporary file before it replaces ``path`` (e.g.
        :func:`check_onnx` on real rows); an exception it raises leaves ``path`` as it was
    :return: the path written
    :raises ValueError: a ``task``, ``env_kwargs`` or ``method`` that does not fit the policy
    """
    import torch as th
    from torch import nn

    policy = as_policy(model_or_policy)
    identity = identity_meta(policy, task, env_kwargs, method)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    low = np.asarray(policy.action_space.low, dtype=np.float32)
    high = np.asarray(policy.action_space.high, dtype=np.float32)
    squash = policy.action_squash is not None
    if squash:
        identity["action_squash"] = policy.action_squash

    class ActorGraph(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.actor = policy.actor
            self.register_buffer("low", th.as_tensor(low), persistent=False)
            self.register_buffer("high", th.as_tensor(high), persistent=False)

        def forward(self, observation: th.Tensor) -> th.Tensor:
            action = self.actor(observation)
            if squash:  # the deterministic action f(mean)
                action = policy.squash_actions(action)
            if clip:
                action = th.minimum(th.maximum(action, self.low), self.high)
            return action

    dummy = th.zeros(2, policy.layout.actor.size, dtype=th.float32)
    return trace_to_onnx(
        policy,
        ActorGraph(),
        (dummy,),
        path,
        ["observation"],
        ["action"],
        {"observation": {0: "batch"}, "action": {0: "batch"}},
        opset,
        {**identity, "clipped": clip},
        check=check,
    )


def describe_layout(layout: GraphLayout) -> str:
    """A layout in a few words, e.g. ``"3 agent + 1 prey slots"`` (with its extras, if any).

    :param layout: an actor layout (:class:`envs.layout.GraphLayout`)
    """
    counts = [f"{layout.slot_types.count(t)} {t}" for t in NODE_TYPES if t in layout.slot_types]
    text = f"{' + '.join(counts) or 'no'} slots"
    return text + (f" (extras {list(layout.extra_names)})" if layout.extra_names else "")


def layout_meta(layout: GraphLayout) -> str:
    """``sb3_hepn.layout``: the layout's slot types and extras as JSON (:func:`layout_from_meta` reads it)."""
    return json.dumps({"slot_types": list(layout.slot_types), "extra_names": list(layout.extra_names)})


def layout_from_meta(value: str) -> GraphLayout:
    """The :class:`~envs.layout.GraphLayout` of ``sb3_hepn.layout``.

    :raises ValueError: malformed JSON or layout
    """
    data = json.loads(value)
    if not isinstance(data, dict) or set(data) != {"slot_types", "extra_names"}:
        raise ValueError(f"expected slot_types and extra_names, got {value[:80]!r}")
    if not all(isinstance(v, list) and all(isinstance(s, str) for s in v) for v in data.values()):
        raise ValueError(f"expected lists of strings, got {value[:80]!r}")
    return GraphLayout(tuple(data["slot_types"]), tuple(data["extra_names"]))


def _json_kwargs(env_kwargs: dict[str, Any]) -> dict[str, Any]:
    """``env_kwargs`` without ``render_mode``, as JSON reads it back (numpy scalars and arrays as numbers and lists)."""

    def plain(value: Any) -> Any:
        if isinstance(value, (np.generic, np.ndarray)):
            return value.tolist()
        raise TypeError(f"{type(value).__name__} is not JSON-serialisable")

    kwargs = {k: v for k, v in dict(env_kwargs).items() if k != "render_mode"}
    try:
        return json.loads(json.dumps(kwargs, default=plain, allow_nan=False, sort_keys=True))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"env_kwargs: not JSON-serialisable ({exc})") from None


def identity_meta(
    policy: Any, task: str | None, env_kwargs: dict[str, Any] | None, method: str | None
) -> dict[str, Any]:
    """The metadata that says what an export is for: ``layout``, and ``task``, ``env_kwargs`` and
    ``method`` where given, each checked against the policy.

    :param policy: the exported policy
    :param task: its task (one of ``envs.TASKS``) or ``None``
    :param env_kwargs: the task's constructor arguments (only with ``task``)
    :param method: the method (a key of :data:`sb3_hepn.run.algos.ALGOS`) or ``None``
    :return: the entries for :func:`trace_to_onnx`'s ``meta``
    :raises ValueError: an unknown task or method, ``env_kwargs`` without a task, an env whose
        observation layout (or team size, for GCS) is not the policy's, or a method of another policy class
    """
    layout = policy.layout.actor
    meta: dict[str, Any] = {"layout": layout_meta(layout)}
    if task is None:
        if env_kwargs is not None:
            raise ValueError("env_kwargs: recorded only with task=; pass the task too")
    else:
        if task not in REGISTRY:
            raise ValueError(f"task must be one of {tuple(REGISTRY)}, got {task!r}")
        kwargs = _json_kwargs(env_kwargs or {})
        env = make_parallel_env(task, **kwargs)
        if env.observation_layout != layout:
            raise ValueError(
                f"task: {task} with env_kwargs={kwargs} observes {describe_layout(env.observation_layout)}, "
                f"but the policy reads {describe_layout(layout)}: pass the training task and env_kwargs"
            )
        team = getattr(policy, "team_size", None)
        if team is not None and team != len(env.possible_agents):
            raise ValueError(
                f"env_kwargs: {task} with {kwargs} has {len(env.possible_agents)} agents, GCS teams {team}"
            )
        meta.update(task=task, env_kwargs=kwargs)
    if method is not None:
        from sb3_hepn.run.algos import ALGOS

        if method not in ALGOS:
            raise ValueError(f"method must be one of {tuple(ALGOS)}, got {method!r}")
        exported = getattr(policy, "wrapped", policy)  # a SACActorView's policy
        if not isinstance(exported, ALGOS[method].policy_class):
            raise ValueError(f"method: {method} trains a {ALGOS[method].policy}, not a {type(exported).__name__}")
        meta["method"] = method
    return meta


def trace_to_onnx(
    policy: Any,
    graph: Any,
    inputs: tuple,
    path: Path,
    input_names: list[str],
    output_names: list[str],
    dynamic_axes: dict[str, dict[int, str]],
    opset: int,
    meta: dict[str, Any],
    check: Callable[[Path], Any] | None = None,
) -> Path:
    """Trace ``graph`` (a module over ``policy``'s networks) to ONNX at ``path`` with TorchScript's
    exporter (``dynamo=False``), in eval mode on the CPU, and record the policy's metadata.

    The ``metadata_props`` hold ``sb3_hepn.format`` and ``sb3_hepn.sha256`` first, then
    ``policy`` (class name), ``actor_size``, ``action_low`` / ``action_high`` (JSON lists),
    ``log_std`` (for stochastic actions in the Controller) and every entry of ``meta`` (JSON
    unless a string), all prefixed ``sb3_hepn.``.

    The file is written atomically: traced in memory, written to a temporary file beside
    ``path``, read back and checked (its bytes and checksum, onnxruntime opens it with the
    expected inputs and outputs and runs it on ``inputs``, then ``check``), fsynced and renamed
    over ``path`` (:func:`sb3_hepn.common.files.atomic_write`). On any error (a full disk
    included) the temporary file is removed and ``path`` is left as it was.

    :param check: called with the complete temporary file before the rename
    :return: ``path``
    """
    import torch as th

    from sb3_hepn.common.files import atomic_write

    onnx = optional_import("onnx", "export")
    optional_import("onnxruntime", "export")  # the written file is checked with it

    buffer = io.BytesIO()
    was_training, device = policy.training, policy.device
    policy.set_training_mode(False)
    try:
        with th.no_grad(), warnings.catch_warnings():
            # the layout's shape checks and the constant channel pairs are fixed by design at trace
            # time; the legacy-exporter notice is expected
            warnings.simplefilter("ignore", category=th.jit.TracerWarning)
            warnings.simplefilter("ignore", category=DeprecationWarning)
            th.onnx.export(
                graph.to("cpu"),
                inputs,
                buffer,
                dynamo=False,
                opset_version=opset,
                input_names=input_names,
                output_names=output_names,
                dynamic_axes=dynamic_axes,
            )
    finally:
        policy.to(device)
        policy.set_training_mode(was_training)
    model = onnx.load_from_string(buffer.getvalue())
    space = policy.action_space
    props = {
        "format": str(META_FORMAT),  # first: a truncated file that keeps any entry keeps these two
        "sha256": _PLACEHOLDER.decode(),
        "policy": getattr(policy, "class_name", type(policy).__name__),
        "actor_size": str(policy.layout.actor.size),
        "action_low": json.dumps(np.asarray(space.low, dtype=float).tolist()),
        "action_high": json.dumps(np.asarray(space.high, dtype=float).tolist()),
        "log_std": json.dumps(policy.log_std.detach().cpu().numpy().astype(float).tolist()),
        **{key: value if isinstance(value, str) else json.dumps(value) for key, value in meta.items()},
    }
    del model.metadata_props[:]
    for key, value in props.items():
        prop = model.metadata_props.add()
        prop.key, prop.value = META_PREFIX + key, value
    onnx.checker.check_model(model)
    data = _with_checksum(model.SerializeToString())
    feeds = {name: tensor.detach().cpu().numpy() for name, tensor in zip(input_names, inputs)}

    def before_rename(tmp: Path) -> None:
        _check_written(tmp, data, feeds, output_names)
        if check is not None:
            check(tmp)

    atomic_write(path, lambda tmp: _write_bytes(tmp, data), before_rename)
    _fsync_directory(path.parent)
    return path


def _with_checksum(data: bytes) -> bytes:
    """``data`` (a serialised model holding the placeholder checksum) with its sha256 in place of the placeholder."""
    placeholder = b"\x0a" + bytes([len(CHECKSUM_KEY)]) + CHECKSUM_KEY.encode() + b"\x12\x40" + _PLACEHOLDER
    if data.count(placeholder) != 1:
        raise RuntimeError("the serialised model does not hold exactly one checksum entry")
    return data.replace(placeholder, placeholder[:-64] + hashlib.sha256(data).hexdigest().encode())


def _write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` (the one place an export writes the file)."""
    with path.open("wb") as file:
        file.write(data)


def _fsync_directory(folder: Path) -> None:
    """fsync a folder, so that a rename in it survives a power loss (a no-op where folders cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _check_written(tmp: Path, data: bytes, feeds: dict[str, np.ndarray], output_names: list[str]) -> None:
    """The written file holds ``data``, and onnxruntime opens it and runs it on ``feeds``.

    :raises OSError: the file does not hold what was written (a short or failed write)
    :raises ValueError: onnxruntime refuses it, or its inputs, outputs or results are not as exported
    """
    if tmp.read_bytes() != data:
        raise OSError(f"{tmp}: the written file differs from the model (a short write?)")
    session = onnx_session(tmp, "export")
    names = [i.name for i in session.get_inputs()], [o.name for o in session.get_outputs()]
    if names != (list(feeds), output_names):
        raise ValueError(f"{tmp}: inputs/outputs {names}, expected {(list(feeds), output_names)}")
    for out in session.run(output_names, feeds):
        if not np.isfinite(out).all():
            raise ValueError(f"{tmp}: the exported graph gives non-finite outputs on zero inputs")


def optional_import(module: str, extra: str) -> ModuleType:
    """Import ``module`` of the optional dependencies ``extra``; missing, a one-line
    ``ModuleNotFoundError`` that says what to install.

    :param module: e.g. ``"onnx"``
    :param extra: the extra that brings it: ``"export"`` (onnx, onnxruntime) or ``"deploy"`` (onnxruntime)
    """
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name != module:
            raise
        raise ModuleNotFoundError(
            f"{module} is not installed; ONNX {extra} needs the {extra!r} extra: pip install 'sb3-hepn[{extra}]' "
            f"(from a checkout: pip install '.[{extra}]')",
            name=module,
        ) from None


# ---------------------------------------------------------------------- reading
def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text[:200]}" if text else type(exc).__name__


def verify_checksum(data: bytes, where: str | Path) -> bool:
    """Check the ``sb3_hepn.sha256`` a file records against its bytes.

    :param data: the file's bytes
    :param where: the file, for messages
    :return: ``True`` if it has a checksum and it matches; ``False`` if it has none and no other
        trace of format 2 (a file of format 1, or not written by sb3_hepn)
    :raises ValueError: a checksum that does not match, or a file of format 2 whose checksum
        entry is missing or damaged (a truncated or corrupt file)
    """
    found = list(_CHECKSUM_ENTRY.finditer(data))
    if not found:
        if any(marker in data for marker in _FORMAT2_MARKERS):
            raise ValueError(
                f"{where}: corrupt or truncated ONNX file (its sb3_hepn.sha256 entry is damaged or missing)"
            )
        return False
    if len(found) > 1:
        raise ValueError(f"{where}: corrupt ONNX file ({len(found)} sb3_hepn.sha256 entries)")
    start, end = found[0].span(1)
    actual = hashlib.sha256(data[:start] + _PLACEHOLDER + data[end:]).hexdigest()
    if actual != found[0].group(1).decode():
        recorded = data[start : start + 12].decode()
        raise ValueError(f"{where}: corrupt or truncated ONNX file (sha256 {actual[:12]}..., recorded {recorded}...)")
    return True


def read_onnx(path: str | Path) -> bytes:
    """The bytes of an ONNX file, its checksum verified where it has one (:func:`verify_checksum`).

    :param path: the ``.onnx`` file
    :raises ValueError: the file cannot be read, is empty, or fails its checksum (one line naming it)
    """
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the ONNX file ({_one_line(exc)})") from None
    if not data:
        raise ValueError(f"{path}: empty file, not an ONNX model")
    verify_checksum(data, path)
    return data


def onnx_session(path: str | Path, extra: str = "deploy"):
    """An onnxruntime session of ``path`` on one CPU thread (``extra``: the extra named if onnxruntime is missing).

    The file is read once, its checksum verified (:func:`read_onnx`), and the session built from
    those bytes.

    :raises ValueError: any failure to read or open the file: missing, unreadable, empty, truncated,
        corrupt, or refused by onnxruntime (one line naming the file)
    """
    ort = optional_import("onnxruntime", extra)

    data = read_onnx(path)
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    try:
        return ort.InferenceSession(data, sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime's InvalidProtobuf, InvalidGraph, Fail, ...: none is a ValueError
        raise ValueError(f"{path}: onnxruntime cannot open it ({_one_line(exc)})") from None


def check_onnx(
    path: str | Path,
    policy: Any,
    n: int = 64,
    atol: float = 1e-5,
    rtol: float = 0.0,
    observations: np.ndarray | None = None,
    task: str | None = None,
    env_kwargs: dict[str, Any] | None = None,
    seed: int = 0,
) -> float:
    """Check that the ONNX actor at ``path`` reproduces the torch actor of ``policy``.

    The observations, in order of preference: ``observations`` (actor rows, or full rows
    ``[local | global]`` whose actor part is taken); else ``n`` real rows of ``task`` (resets
    and random steps, :func:`env_observations`); else ``n`` well-formed random rows of the
    policy's layout (:func:`synthetic_observations`), some with absent neighbours. The
    comparison is with the raw torch mean (squashed with ``action_squash``), or with it clamped
    to the action box if the graph was exported with ``clip=True``.

    :param path: the ``.onnx`` file of :func:`export_actor_onnx`
    :param policy: the model or policy that was exported
    :param atol: allowed absolute difference
    :param rtol: allowed difference relative to the torch output (``|onnx - torch| <= atol +
        rtol |torch|``; only for very large outputs, whose float32 rounding grows with them)
    :return: the maximum absolute difference
    :raises AssertionError: if the tolerance is exceeded (the message gives the difference)
    :raises ValueError: the file cannot be opened (:func:`onnx_session`)
    """
    policy = as_policy(policy)
    layout = policy.layout.actor
    if observations is not None:
        obs = np.asarray(observations, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] not in (layout.size, policy.layout.size):
            raise ValueError(
                f"observations must have shape (B, {layout.size}) or (B, {policy.layout.size}), got {obs.shape}"
            )
        obs = np.ascontiguousarray(obs[:, : layout.size])
    elif task is not None:
        obs = env_observations(task, env_kwargs, n, seed)
    else:
        obs = synthetic_observations(layout, n, seed)
    session = onnx_session(path, "export")
    got = session.run(["action"], {"observation": obs})[0]
    want = torch_actor(policy)(obs)
    if json.loads(session.get_modelmeta().custom_metadata_map.get(META_PREFIX + "clipped", "false")):
        want = np.clip(want, policy.action_space.low, policy.action_space.high)
    if got.shape != want.shape:
        raise AssertionError(f"ONNX output has shape {got.shape}, torch {want.shape}")
    diff = np.abs(got - want)
    err = float(diff.max()) if got.size else 0.0
    if not np.all(diff <= atol + rtol * np.abs(want)):
        raise AssertionError(
            f"ONNX actor differs from torch by {err:.3g} (atol={atol:g}, rtol={rtol:g}) on {len(obs)} rows"
        )
    return err


def export_gcs_onnx(
    model_or_policy: Any,
    path: str | Path,
    part: str = "team",
    opset: int = 17,
    clip: bool = False,
    task: str | None = None,
    env_kwargs: dict[str, Any] | None = None,
    method: str | None = None,
    check: Callable[[Path], Any] | None = None,
) -> Path:
    """Export a GCS actor to ONNX: the whole team decision, or its two halves.

    - ``part="team"``: ``"observation"`` ``(T * N, D)`` local rows of whole teams (row ``k * N + a``
      is agent ``a`` of team ``k``) -> ``"action"`` ``(T * N, A)``, the deterministic decision
      (generator, DAG ``[q > 1/2]``, levels, means level by level) in one graph. It has the
      inputs, outputs and metadata of :func:`~sb3_hepn.deploy.onnx_export.export_actor_onnx` (plus
      ``sb3_hepn.team_size``), so :meth:`Controller.from_onnx <sb3_hepn.Controller.from_onnx>`
      and :func:`~sb3_hepn.deploy.onnx_export.check_onnx` run it: a host that sees the whole team (the
      motion-capture computer) computes every robot's command.
    - ``part="generator"``: ``"observation"`` ``(T * N, D)`` -> ``"structure"`` ``(T, N, N)``
      (``[t, i, j] = 1``: i is a parent of j) and ``"level"`` ``(T, N)``: the coordinator's half.
    - ``part="actor"``: ``"observation"`` ``(B, D)`` and ``"parents"`` ``(B, N - 1, 1 + A)``
      (per other-agent slot of the local view: 1 and that agent's executed command if it is a
      parent, else zeros) -> ``"action"`` ``(B, A)``: one robot's coordinated policy.

    A decentralised deployment runs the generator where all N local observations meet (it is a
    centralised component: each robot sends its local row, the coordinator broadcasts the DAG),
    then the levels in turn: the robots of level d act once their parents, all of lower levels,
    have sent them their commands (up to ``max_depth - 1`` rounds of messages per step). Only the
    stochastic rollout (the state-seeded DAG draw and the Gaussian noise) is not exported: a
    deployment acts deterministically.

    :param model_or_policy: a ``HEPNPPO`` model or its :class:`GCSPolicy`
    :param path: the ``.onnx`` file to write (parent folders are created)
    :param part: ``"team"``, ``"generator"`` or ``"actor"``
    :param opset: ONNX opset version
    :param clip: clamp the actions to the action box inside the graph (``"team"``, ``"actor"``)
    :param task: the task, recorded as by :func:`export_actor_onnx` (its env must have the
        policy's layout and team size)
    :param env_kwargs: the task's constructor arguments in training (needs ``task``)
    :param method: the method's name (``"gcs"``)
    :param check: called with the complete temporary file before it replaces ``path``
    :return: the path written (atomically, as by :func:`export_actor_onnx`)
    :raises ValueError: a ``part``, ``task``, ``env_kwargs`` or ``method`` that does not fit the policy
    """

    import torch as th
    from torch import Tensor, nn

    from sb3_hepn.policies.gcs import ONNX_PARTS, GCSPolicy

    policy = as_policy(model_or_policy)
    if not isinstance(policy, GCSPolicy):
        raise TypeError(f"export_gcs_onnx exports GCSPolicy actors, got {type(policy).__name__}")
    if part not in ONNX_PARTS:
        raise ValueError(f"part must be one of {ONNX_PARTS}, got {part!r}")
    identity = identity_meta(policy, task, env_kwargs, method)
    actor, n, size = policy.actor, policy.team_size, policy.layout.actor.size

    class Graph(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.actor = actor

        def _clip(self, action: Tensor) -> Tensor:
            return th.minimum(th.maximum(action, self.actor.low), self.actor.high) if clip else action

        def forward(self, observation: Tensor, parents: Tensor | None = None):  # type: ignore[override]
            if part == "team":
                return self._clip(self.actor(observation))
            if part == "generator":
                _, structure, level = self.actor.graph(observation.reshape(-1, n, size), sample=False)
                return structure, level
            features = self.actor.body(observation)
            return self._clip(self.actor.head(th.cat([features, parents.flatten(-2)], -1)))  # type: ignore[union-attr]

    inputs: tuple[Tensor, ...] = (th.zeros(2 * n, size),)
    names, outputs = ["observation"], ["action"]
    axes: dict[str, dict[int, str]] = {"observation": {0: "rows"}, "action": {0: "rows"}}
    if part == "generator":
        outputs, axes = (
            ["structure", "level"],
            {"observation": {0: "rows"}, "structure": {0: "teams"}, "level": {0: "teams"}},
        )
    elif part == "actor":
        inputs += (th.zeros(2 * n, n - 1, 1 + actor.action_dim),)
        names.append("parents")
        axes["parents"] = {0: "rows"}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {**identity, "part": part, "team_size": str(n), "max_depth": str(policy.max_depth), "clipped": clip}
    return trace_to_onnx(policy, Graph(), inputs, path, names, outputs, axes, opset, meta, check=check)

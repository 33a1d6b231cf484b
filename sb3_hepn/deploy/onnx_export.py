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
Controller); ``clip=True`` clamps it to the action space's bounds inside the graph.

Only numpy and the numpy-only :mod:`envs` are imported at module level (the Controller uses
:func:`onnx_session` on robots without torch); torch, onnx and onnxruntime where they are used.
"""

from __future__ import annotations

import importlib
import json
import warnings
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from envs import make_parallel_env

__all__ = ["export_actor_onnx", "check_onnx", "synthetic_observations", "env_observations", "onnx_session"]

#: ``metadata_props`` keys written into the exported ONNX model
META_PREFIX = "sb3_hepn."


def as_policy(model_or_policy: Any):
    """The :class:`~sb3_hepn.policies.base.MAPPOPolicy` of a model (``model.policy``) or the policy itself."""
    from sb3_hepn.policies.base import MAPPOPolicy

    policy = getattr(model_or_policy, "policy", model_or_policy)
    if not isinstance(policy, MAPPOPolicy):
        raise TypeError(f"expected a HEPNPPO model or a MAPPOPolicy, got {type(model_or_policy).__name__}")
    return policy


def torch_actor(policy) -> Callable[[np.ndarray], np.ndarray]:
    """``local rows (B, D) -> mean actions (B, act_dim)`` of a torch policy, in eval mode, no grad."""
    import torch as th

    def run(rows: np.ndarray) -> np.ndarray:
        policy.set_training_mode(False)
        with th.no_grad():
            x = th.as_tensor(np.asarray(rows, dtype=np.float32), device=policy.device)
            return policy.actor(x).cpu().numpy()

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
def export_actor_onnx(model_or_policy: Any, path: str | Path, opset: int = 17, clip: bool = False) -> Path:
    """Export the actor of a trained policy to ONNX (the critic and ``log_std`` are not in the graph).

    The graph maps ``"observation"`` ``(B, layout.actor.size)`` float32, the actor (local) part
    of the observation rows, to ``"action"`` ``(B, act_dim)`` float32, the mean of the policy
    (its deterministic action). ``B`` is a dynamic axis. Uses torch's TorchScript exporter
    (``dynamo=False``). The model's ``metadata_props`` record ``sb3_hepn.policy`` (class
    name), ``sb3_hepn.actor_size``, ``sb3_hepn.action_low`` / ``action_high`` (JSON lists),
    ``sb3_hepn.log_std`` (for stochastic actions in :class:`Controller`) and
    ``sb3_hepn.clipped``.

    :param model_or_policy: a :class:`~sb3_hepn.HEPNPPO` model or its
        :class:`~sb3_hepn.policies.base.MAPPOPolicy` (HEPN or MLP)
    :param path: the ``.onnx`` file to write (parent folders are created)
    :param opset: ONNX opset version
    :param clip: clamp the output to the action space's bounds inside the graph. Default
        ``False``: the raw mean, as the torch actor returns it (the envs clip anyway)
    :return: the path written
    """
    import torch as th
    from torch import nn

    policy = as_policy(model_or_policy)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    low = np.asarray(policy.action_space.low, dtype=np.float32)
    high = np.asarray(policy.action_space.high, dtype=np.float32)

    class ActorGraph(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.actor = policy.actor
            self.register_buffer("low", th.as_tensor(low), persistent=False)
            self.register_buffer("high", th.as_tensor(high), persistent=False)

        def forward(self, observation: th.Tensor) -> th.Tensor:
            action = self.actor(observation)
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
        {"clipped": clip},
    )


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
) -> Path:
    """Trace ``graph`` (a module over ``policy``'s networks) to ONNX at ``path`` with TorchScript's
    exporter (``dynamo=False``), in eval mode on the CPU, and record the policy's metadata.

    The ``metadata_props`` hold ``sb3_hepn.policy`` (class name), ``actor_size``, ``action_low`` /
    ``action_high`` (JSON lists), ``log_std`` (for stochastic actions in the Controller) and every
    entry of ``meta`` (JSON), all prefixed ``sb3_hepn.``.

    :return: ``path``
    """
    import torch as th

    onnx = optional_import("onnx", "export")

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
                str(path),
                dynamo=False,
                opset_version=opset,
                input_names=input_names,
                output_names=output_names,
                dynamic_axes=dynamic_axes,
            )
    finally:
        policy.to(device)
        policy.set_training_mode(was_training)
    model = onnx.load(str(path))
    space = policy.action_space
    props = {
        "policy": type(policy).__name__,
        "actor_size": str(policy.layout.actor.size),
        "action_low": json.dumps(np.asarray(space.low, dtype=float).tolist()),
        "action_high": json.dumps(np.asarray(space.high, dtype=float).tolist()),
        "log_std": json.dumps(policy.log_std.detach().cpu().numpy().astype(float).tolist()),
        **{key: value if isinstance(value, str) else json.dumps(value) for key, value in meta.items()},
    }
    for key, value in props.items():
        prop = model.metadata_props.add()
        prop.key, prop.value = META_PREFIX + key, value
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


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


def onnx_session(path: str | Path, extra: str = "deploy"):
    """An onnxruntime session of ``path`` on one CPU thread (``extra``: the extra named if onnxruntime is missing)."""
    ort = optional_import("onnxruntime", extra)

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])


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
    comparison is with the raw torch mean, or with it clamped to the action box if the graph
    was exported with ``clip=True``.

    :param path: the ``.onnx`` file of :func:`export_actor_onnx`
    :param policy: the model or policy that was exported
    :param atol: allowed absolute difference
    :param rtol: allowed difference relative to the torch output (``|onnx - torch| <= atol +
        rtol |torch|``; only for very large outputs, whose float32 rounding grows with them)
    :return: the maximum absolute difference
    :raises AssertionError: if the tolerance is exceeded (the message gives the difference)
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
    model_or_policy: Any, path: str | Path, part: str = "team", opset: int = 17, clip: bool = False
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
    :return: the path written
    """

    import torch as th
    from torch import Tensor, nn

    from sb3_hepn.policies.gcs import ONNX_PARTS, GCSPolicy

    policy = as_policy(model_or_policy)
    if not isinstance(policy, GCSPolicy):
        raise TypeError(f"export_gcs_onnx exports GCSPolicy actors, got {type(policy).__name__}")
    if part not in ONNX_PARTS:
        raise ValueError(f"part must be one of {ONNX_PARTS}, got {part!r}")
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
    meta = {"part": part, "team_size": str(n), "max_depth": str(policy.max_depth), "clipped": clip}
    return trace_to_onnx(policy, Graph(), inputs, path, names, outputs, axes, opset, meta)

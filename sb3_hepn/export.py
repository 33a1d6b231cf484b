"""Deployment: export the actor to ONNX, and run a trained policy as a robot controller.

Two tools, for two ways of putting a trained swarm policy on robots:

- :func:`export_actor_onnx` writes the **actor only** (decentralised: one agent's local
  observation in, its mean velocity command out) as an ONNX graph, and :func:`check_onnx`
  checks with onnxruntime that the graph reproduces torch;
- :class:`Controller` turns the *state* of the swarm (positions, velocities, entities) into
  velocity commands for every robot: it computes each robot's observation row with a
  private copy of the task env (so the observations are exactly those of training) and runs
  the actor on all robots in one batch. It runs from a saved :class:`~sb3_hepn.HEPNPPO` zip
  (torch) or from an exported ONNX file (onnxruntime only, torch is not imported).

Only :mod:`numpy`, :mod:`yaml` and the numpy-only :mod:`envs` are imported at module level;
torch and Stable-Baselines3 are imported where they are used, so that
``Controller.from_onnx(...).act(...)`` works on a robot without torch installed.

A ROS node in a few lines (ROS 2, ``rclpy``; the message handling is the node's)::

    import numpy as np
    from sb3_hepn.export import Controller

    ctrl = Controller.from_model("runs/rendezvous/model.zip")   # task from runs/rendezvous/config.yml
    # or, without torch: Controller.from_onnx("actor.onnx", "rendezvous", {"n_agents": 4})

    def on_state(msg):                       # e.g. from a motion-capture topic
        pos = np.array(msg.positions).reshape(-1, 2)
        vel = np.array(msg.velocities).reshape(-1, 2)
        cmd = ctrl.act(pos, vel)             # (N, 2) velocity commands, inside the action box
        for i, (vx, vy) in enumerate(cmd):
            publishers[i].publish(Twist(linear=Vector3(x=float(vx), y=float(vy))))

Exported graph: input ``"observation"`` ``(B, layout.actor.size)`` float32 (the actor part of
the observation rows, i.e. ``env.observation_rows``), output ``"action"`` ``(B, 2)``
float32, with a dynamic batch axis ``B``. By default the output is the **raw** Gaussian mean,
which may lie outside the action box (the envs clip commands to the box, and so does
:meth:`Controller.act`); ``clip=True`` clamps it to the action space's bounds inside the graph.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from envs import TASKS, make_parallel_env

__all__ = ["export_actor_onnx", "check_onnx", "synthetic_observations", "env_observations", "Controller"]

#: ``metadata_props`` keys written into the exported ONNX model
META_PREFIX = "sb3_hepn."


# ---------------------------------------------------------------------- helpers
def _as_policy(model_or_policy: Any):
    """The :class:`~sb3_hepn.policies.MAPPOPolicy` of a model (``model.policy``) or the policy itself."""
    from sb3_hepn.policies import MAPPOPolicy

    policy = getattr(model_or_policy, "policy", model_or_policy)
    if not isinstance(policy, MAPPOPolicy):
        raise TypeError(
            f"expected a HEPNPPO model or a MAPPOPolicy, got {type(model_or_policy).__name__}"
        )
    return policy


def _torch_actor(policy) -> Callable[[np.ndarray], np.ndarray]:
    """``local rows (B, D) -> mean actions (B, act_dim)`` of a torch policy, in eval mode, no grad."""
    import torch as th

    def run(rows: np.ndarray) -> np.ndarray:
        policy.set_training_mode(False)
        with th.no_grad():
            x = th.as_tensor(np.asarray(rows, dtype=np.float32), device=policy.device)
            return policy.actor(x).cpu().numpy()

    return run


def _base_env(env: Any):
    base = getattr(env, "unwrapped", env)
    for required in ("observation_layout", "observation_rows", "reset", "action_space", "possible_agents"):
        if not hasattr(base, required):
            raise TypeError(f"env: {type(base).__name__} has no {required!r}; expected a swarm env (envs.*)")
    return base


def _task_name(env: Any) -> str:
    name = getattr(env, "metadata", {}).get("name", type(env).__name__)
    return name[:-3] if name.endswith("_v0") else name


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


def env_observations(task: str | Any, env_kwargs: dict[str, Any] | None = None, n: int = 64,
                     seed: int = 0) -> np.ndarray:
    """``n`` real actor rows (``env.observation_rows``) of ``task`` from resets and random steps.

    :param task: a task name (one of ``envs.TASKS``) or a swarm env instance
    :param env_kwargs: the task's constructor arguments (with a task name)
    """
    env = make_parallel_env(task, **dict(env_kwargs or {})) if isinstance(task, str) else _base_env(task)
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
        :class:`~sb3_hepn.policies.MAPPOPolicy` (HEPN or MLP)
    :param path: the ``.onnx`` file to write (parent folders are created)
    :param opset: ONNX opset version
    :param clip: clamp the output to the action space's bounds inside the graph. Default
        ``False``: the raw mean, as the torch actor returns it (the envs clip anyway)
    :return: the path written
    """
    import onnx
    import torch as th
    from torch import nn

    policy = _as_policy(model_or_policy)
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

    was_training, device = policy.training, policy.device
    policy.set_training_mode(False)
    graph = ActorGraph().to("cpu")
    dummy = th.zeros(2, policy.layout.actor.size, dtype=th.float32)
    try:
        with th.no_grad(), warnings.catch_warnings():
            # the layout's shape check and HEPN's constant channel pairs are fixed by
            # design at trace time; the legacy-exporter notice is expected
            warnings.simplefilter("ignore", category=th.jit.TracerWarning)
            warnings.simplefilter("ignore", category=DeprecationWarning)
            th.onnx.export(
                graph, (dummy,), str(path), dynamo=False, opset_version=opset,
                input_names=["observation"], output_names=["action"],
                dynamic_axes={"observation": {0: "batch"}, "action": {0: "batch"}},
            )
    finally:
        policy.to(device)
        policy.set_training_mode(was_training)

    model = onnx.load(str(path))
    meta = {
        "policy": type(policy).__name__,
        "actor_size": str(policy.layout.actor.size),
        "action_low": json.dumps(low.tolist()),
        "action_high": json.dumps(high.tolist()),
        "log_std": json.dumps(policy.log_std.detach().cpu().numpy().astype(float).tolist()),
        "clipped": json.dumps(bool(clip)),
    }
    for key, value in meta.items():
        prop = model.metadata_props.add()
        prop.key, prop.value = META_PREFIX + key, value
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def _onnx_session(path: str | Path):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])


def check_onnx(path: str | Path, policy: Any, n: int = 64, atol: float = 1e-5, rtol: float = 0.0,
               observations: np.ndarray | None = None, task: str | None = None,
               env_kwargs: dict[str, Any] | None = None, seed: int = 0) -> float:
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
    policy = _as_policy(policy)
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
    session = _onnx_session(path)
    got = session.run(["action"], {"observation": obs})[0]
    want = _torch_actor(policy)(obs)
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


# ---------------------------------------------------------------------- controller
def _read_run_config(model_path: Path) -> dict[str, Any] | None:
    """``task`` and ``env_kwargs`` from ``config.yml`` beside the model, if there is one.

    Accepts the top-level form ``{task: ..., env_kwargs: {...}}`` and the RL-Zoo form that
    :meth:`sb3_hepn.config.RunConfig.to_yaml_dict` writes (``{<task>_v0: {<algo>: {env_kwargs: ...}}}``).
    """
    cfg = model_path.parent / "config.yml"
    if not cfg.is_file():
        return None
    data = yaml.safe_load(cfg.read_text())
    if not isinstance(data, dict):
        raise ValueError(f"{cfg}: expected a mapping with the keys 'task' and 'env_kwargs'")
    if "task" in data:
        env_kwargs = data.get("env_kwargs") or {}
        if not isinstance(env_kwargs, dict):
            raise ValueError(f"{cfg}: env_kwargs must be a mapping, got {type(env_kwargs).__name__}")
        return {"task": data["task"], "env_kwargs": dict(env_kwargs)}
    ids = [key for key in data if isinstance(key, str) and key.endswith("_v0") and key[:-3] in TASKS]
    if len(ids) == 1 and isinstance(data[ids[0]], dict) and len(data[ids[0]]) == 1:
        section = next(iter(data[ids[0]].values()))
        if isinstance(section, dict):
            return {"task": ids[0][:-3], "env_kwargs": dict(section.get("env_kwargs") or {})}
    raise ValueError(f"{cfg}: expected the keys 'task' and 'env_kwargs' at the top level")


class Controller:
    """Velocity commands for a swarm of robots from a trained (decentralised) actor.

    :meth:`act` takes the swarm's state, computes every robot's local observation with a
    private instance of the task env (``env.reset(options=state)``, then
    ``env.observation_rows``, so the features are bit for bit those of training), runs the
    actor on all robots in one batch and returns the commands clipped to the env's action box.

    **Headings.** The ``cos``/``sin`` features are measured from each robot's heading. Like
    the env, a moving robot's heading is the direction of its velocity and a stopped robot
    (speed <= 1e-9) keeps its previous heading. The controller remembers the last heading of
    every robot across calls (:attr:`headings`); when ``agent_headings`` is not passed to
    :meth:`act`, stopped robots use that memory (initially ``initial_heading``, the +x axis
    by default). Passed headings are used for stopped robots only (and become the memory).
    :meth:`reset_headings` forgets them. So feed the *measured* velocities (or the last
    commands), and pass the headings once when the robots start at rest if you know them.

    :param policy: a :class:`~sb3_hepn.HEPNPPO` model, its
        :class:`~sb3_hepn.policies.MAPPOPolicy`, or a function ``local rows (B, D) float32 ->
        mean actions (B, 2)`` (numpy), as :meth:`from_onnx` builds
    :param env: an instance of the task env (``envs.<task>_v0.parallel_env(...)``, wrapped
        or not) with the same number of agents and entities as in training; the controller
        resets it at every call, so don't share it
    :param log_std: log standard deviation for ``deterministic=False`` when ``policy`` is a
        function (read from a torch policy otherwise)
    :param initial_heading: heading of stopped robots before any memory
    :param seed: seed of the noise for ``deterministic=False``
    """

    def __init__(self, policy: Any, env: Any, log_std: float | np.ndarray | None = None,
                 initial_heading: tuple[float, float] = (1.0, 0.0), seed: int | None = None) -> None:
        self.env = _base_env(env)
        self.layout = self.env.observation_layout
        space = self.env.action_space(self.env.possible_agents[0])
        self.low = np.asarray(space.low, dtype=np.float32)
        self.high = np.asarray(space.high, dtype=np.float32)
        self.n_agents = len(self.env.possible_agents)
        if callable(policy) and not hasattr(policy, "actor") and not hasattr(policy, "policy"):
            self.policy = None
            self._actor = policy
            self.log_std = None if log_std is None else np.asarray(log_std, dtype=np.float64)
        else:
            self.policy = _as_policy(policy)
            if self.policy.layout.actor != self.layout:
                raise ValueError(
                    "env: its observation layout differs from the policy's (actor rows of "
                    f"{self.layout.size} vs {self.policy.layout.actor.size} values; slots {self.layout.slot_types} "
                    f"vs {self.policy.layout.actor.slot_types}): build it with the training env_kwargs"
                )
            self._actor = _torch_actor(self.policy)
            self.log_std = self.policy.log_std.detach().cpu().numpy().astype(np.float64)
        heading = np.asarray(initial_heading, dtype=np.float64)
        if heading.shape != (2,) or not np.linalg.norm(heading) > 0:
            raise ValueError(f"initial_heading must be a non-zero (2,) vector, got {initial_heading!r}")
        self.initial_heading = heading / np.linalg.norm(heading)
        self.headings = np.tile(self.initial_heading, (self.n_agents, 1))
        self._rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_model(cls, path: str | Path, task: str | None = None, env_kwargs: dict[str, Any] | None = None,
                   device: str = "cpu", **kwargs: Any) -> Controller:
        """Load a saved :class:`~sb3_hepn.HEPNPPO` zip and build the task env.

        ``task`` and ``env_kwargs`` default to those in ``config.yml`` next to the zip (as the
        CLI writes it: ``task`` and ``env_kwargs`` at the top level); arguments given here win.

        :param path: the ``.zip`` of ``model.save`` (the suffix may be left out)
        :param task: the task name (one of ``envs.TASKS``); needed without a ``config.yml``
        :param env_kwargs: the task's constructor arguments (``n_agents`` etc., as in training)
        :param device: torch device of the policy
        :param kwargs: the remaining arguments of :class:`Controller`
        """
        from sb3_hepn.ppo import HEPNPPO

        path = Path(path)
        zip_path = path if path.suffix == ".zip" or not path.with_suffix(".zip").exists() else path.with_suffix(".zip")
        config = _read_run_config(zip_path)
        if task is None:
            if config is None:
                raise ValueError(f"from_model: no config.yml next to {zip_path}; pass task= (and env_kwargs=)")
            task = config["task"]
            if env_kwargs is None:
                env_kwargs = config["env_kwargs"]
        elif env_kwargs is None and config is not None and config["task"] == task:
            env_kwargs = config["env_kwargs"]
        model = HEPNPPO.load(zip_path, device=device)
        return cls(model.policy, cls._make_env(task, env_kwargs), **kwargs)

    @classmethod
    def from_onnx(cls, path: str | Path, task: str, env_kwargs: dict[str, Any] | None = None,
                  **kwargs: Any) -> Controller:
        """A controller that runs the ONNX actor of :func:`export_actor_onnx` with onnxruntime (no torch).

        :param path: the ``.onnx`` file
        :param task: the task name (one of ``envs.TASKS``)
        :param env_kwargs: the task's constructor arguments, as in training
        :param kwargs: the remaining arguments of :class:`Controller`
        """
        session = _onnx_session(path)
        meta = session.get_modelmeta().custom_metadata_map
        env = cls._make_env(task, env_kwargs)
        width = session.get_inputs()[0].shape[1]
        size = int(meta.get(META_PREFIX + "actor_size", width if isinstance(width, int) else -1))
        if size != env.observation_layout.size:
            raise ValueError(
                f"{path}: the actor reads rows of {size} values, but {task} with env_kwargs={env_kwargs} "
                f"has rows of {env.observation_layout.size}: build it with the training env_kwargs"
            )
        if "log_std" not in kwargs and META_PREFIX + "log_std" in meta:
            kwargs["log_std"] = np.asarray(json.loads(meta[META_PREFIX + "log_std"]))

        def run(rows: np.ndarray) -> np.ndarray:
            return session.run(["action"], {"observation": np.ascontiguousarray(rows, dtype=np.float32)})[0]

        controller = cls(run, env, **kwargs)
        controller.session = session
        return controller

    @staticmethod
    def _make_env(task: str, env_kwargs: dict[str, Any] | None):
        if task not in TASKS:
            raise ValueError(f"task must be one of {TASKS}, got {task!r}")
        env_kwargs = {k: v for k, v in dict(env_kwargs or {}).items() if k != "render_mode"}
        return make_parallel_env(task, **env_kwargs)

    # ------------------------------------------------------------------ control
    def reset_headings(self, headings: np.ndarray | None = None) -> None:
        """Forget the remembered headings (back to ``initial_heading``), or set them ``(N, 2)``."""
        if headings is None:
            self.headings = np.tile(self.initial_heading, (self.n_agents, 1))
            return
        h = np.asarray(headings, dtype=np.float64)
        if h.shape != (self.n_agents, 2):
            raise ValueError(f"headings must have shape {(self.n_agents, 2)}, got {h.shape}")
        norm = np.linalg.norm(h, axis=-1, keepdims=True)
        if not np.all(norm > 0):
            raise ValueError("headings must be non-zero vectors")
        self.headings = h / norm

    def _options(self, state: dict[str, Any]) -> dict[str, Any]:
        accepted = tuple(self.env.base_option_keys) + tuple(getattr(self.env, "option_keys", ()))
        task = _task_name(self.env)
        options: dict[str, Any] = {}
        for key, value in state.items():
            if value is None:
                continue
            if key not in accepted:
                raise ValueError(f"{key}: the {task} task has no such entity (it accepts {list(accepted)})")
            options[key] = value
        for key in getattr(self.env, "option_keys", ()):
            if key in options or key.endswith("_velocity"):  # entity velocities default to zero
                continue
            if key == "obstacle_positions" and getattr(self.env, "n_obstacles", None) == 0:
                options[key] = np.zeros((0, 2))
                continue
            raise ValueError(f"{key}: the {task} task needs it to compute the observations")
        return options

    def observations(self, agent_positions: np.ndarray, agent_velocities: np.ndarray, **state: Any) -> np.ndarray:
        """The ``(N, layout.size)`` local observation rows of a state (updates the heading memory).

        Arguments as in :meth:`act`, without ``deterministic``.
        """
        if state.get("agent_headings") is None:
            state["agent_headings"] = self.headings
        options = self._options({"agent_positions": agent_positions, "agent_velocities": agent_velocities, **state})
        self.env.reset(options=options)  # validates every shape (ValueError naming the key)
        self.headings = np.array(self.env.agent_headings, dtype=np.float64)
        return np.array(self.env.observation_rows, dtype=np.float32)

    def act(
        self,
        agent_positions: np.ndarray,
        agent_velocities: np.ndarray,
        agent_headings: np.ndarray | None = None,
        prey_position: np.ndarray | None = None,
        prey_velocity: np.ndarray | None = None,
        pool_positions: np.ndarray | None = None,
        obstacle_positions: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> np.ndarray:
        """Velocity commands ``(N, 2)`` for every robot, clipped to the action box.

        Pass the entities the task has (Pursuit: ``prey_position``, optionally
        ``prey_velocity``, default zero; Resource Collection: ``pool_positions`` and, if it has
        obstacles, ``obstacle_positions``) and no others (``ValueError``).

        :param agent_positions: ``(N, 2)`` positions
        :param agent_velocities: ``(N, 2)`` current velocities (measured, or the last commands)
        :param agent_headings: ``(N, 2)`` headings of stopped robots (see the class docstring);
            ``None``: the remembered ones
        :param deterministic: the mean action (default) or a sample of the Gaussian policy
        :raises ValueError: a wrongly shaped or non-finite array (the message names it), a
            missing or foreign entity
        """
        rows = self.observations(
            agent_positions, agent_velocities, agent_headings=agent_headings, prey_position=prey_position,
            prey_velocity=prey_velocity, pool_positions=pool_positions, obstacle_positions=obstacle_positions,
        )
        action = np.asarray(self._actor(rows[:, : self.layout.size]), dtype=np.float64)
        if not deterministic:
            if self.log_std is None:
                raise ValueError("deterministic=False needs log_std (give it to the Controller)")
            action = action + np.exp(self.log_std) * self._rng.standard_normal(action.shape)
        return np.clip(action, self.low, self.high).astype(np.float32)

    __call__ = act

"""The robot-side Controller: velocity commands for a swarm from a trained decentralised actor.

:class:`Controller` turns the *state* of the swarm (positions, velocities, entities) into
velocity commands for every robot: it computes each robot's observation row with a private
copy of the task env (so the observations are exactly those of training) and runs the actor
on all robots in one batch. It runs from a saved :class:`~sb3_hepn.HEPNPPO` zip (torch) or
from an exported ONNX file (:mod:`sb3_hepn.deploy.onnx_export`; onnxruntime only, torch is not
imported).

A ROS node in a few lines (ROS 2, ``rclpy``; the message handling is the node's)::

    import numpy as np
    from sb3_hepn.deploy.controller import Controller

    ctrl = Controller.from_model("runs/rendezvous/model.zip")   # task from runs/rendezvous/config.yml
    # or, without torch: Controller.from_onnx("actor.onnx", "rendezvous", {"n_agents": 4})

    def on_state(msg):                       # e.g. from a motion-capture topic
        pos = np.array(msg.positions).reshape(-1, 2)
        vel = np.array(msg.velocities).reshape(-1, 2)
        cmd = ctrl.act(pos, vel)             # (N, 2) velocity commands, inside the action box
        for i, (vx, vy) in enumerate(cmd):
            publishers[i].publish(Twist(linear=Vector3(x=float(vx), y=float(vy))))
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from envs import REGISTRY, make_parallel_env
from envs.validation import MAGNITUDE_LIMIT
from sb3_hepn.deploy.onnx_export import (
    META_PREFIX,
    as_policy,
    describe_layout,
    layout_from_meta,
    onnx_session,
    torch_actor,
)

__all__ = ["Controller"]


def _base_env(env: Any):
    base = getattr(env, "unwrapped", env)
    for required in ("observation_layout", "observation_rows", "reset", "action_space", "possible_agents"):
        if not hasattr(base, required):
            raise TypeError(f"env: {type(base).__name__} has no {required!r}; expected a swarm env (envs.*)")
    return base


def _task_name(env: Any) -> str:
    name = getattr(env, "metadata", {}).get("name", type(env).__name__)
    return name[:-3] if name.endswith("_v0") else name


def _real_array(name: str, value: Any, max_abs: float = math.inf) -> np.ndarray:
    """``value`` as a float64 array of finite real numbers of magnitude at most ``max_abs``.

    :param name: the argument's name (starts every error message)
    :param value: an array-like of real numbers
    :param max_abs: the largest magnitude allowed
    :return: a new float64 array
    :raises ValueError: ``None``, a complex, boolean or non-numeric value, NaN or inf, or a larger
        magnitude
    """
    if value is None:
        raise ValueError(f"{name}: required, got None")
    try:
        array = np.asarray(value)
    except Exception as exc:  # ragged lists, objects whose __array__ fails
        raise ValueError(f"{name}: not an array of numbers ({type(exc).__name__})") from None
    if array.dtype.kind not in "iuf":
        raise ValueError(f"{name}: expected real numbers, got an array of dtype {array.dtype}")
    array = array.astype(np.float64)
    if not np.isfinite(array).all():
        raise ValueError(f"{name}: contains NaN or inf")
    if array.size and np.abs(array).max() > max_abs:
        raise ValueError(f"{name}: magnitude {np.abs(array).max():.3g} exceeds {max_abs:g}")
    return array


#: the largest pre-squash component before :func:`_radial_tanh` (its norm stays finite)
_PRE_SQUASH_LIMIT = 1e150


def _radial_tanh(u: np.ndarray, radius: float) -> np.ndarray:
    """``radius * tanh(|u| / radius) * u / |u|`` per row (``RadialSquashedGaussian``'s map), in numpy."""
    u = np.clip(u, -_PRE_SQUASH_LIMIT, _PRE_SQUASH_LIMIT)
    norm = np.linalg.norm(u, axis=-1, keepdims=True)
    safe = np.where(norm > 0, norm, 1.0)
    return (radius * np.tanh(safe / radius)) * (u / safe)


def _radial_atanh(a: np.ndarray, radius: float) -> np.ndarray:
    """The inverse of :func:`_radial_tanh`, with ``|a| / radius`` clamped to ``1 - eps`` of float32
    (the actor's outputs are float32)."""
    norm = np.linalg.norm(a, axis=-1, keepdims=True)
    safe = np.where(norm > 0, norm, 1.0)
    y = np.minimum(safe / radius, 1.0 - np.finfo(np.float32).eps)
    return (radius * np.arctanh(y)) * (a / safe)


def _meta_json(path: str | Path, meta: dict[str, str], key: str, kind: type) -> Any:
    """The JSON value of ``sb3_hepn.<key>``, of type ``kind``.

    :raises ValueError: malformed JSON or another type (one line naming the file and the key)
    """
    try:
        value = json.loads(meta[key])
    except ValueError:
        value = None
    if not isinstance(value, kind) or isinstance(value, bool):
        raise ValueError(f"{path}: malformed metadata sb3_hepn.{key}: {meta[key][:80]!r}")
    return value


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

    **Safety.** :meth:`act` never returns a command that is not finite or outside the action
    box: it rejects ``None``, complex, non-numeric, wrongly shaped or non-finite inputs
    (``ValueError`` naming the argument), and raises ``ValueError`` naming ``policy`` if the
    actor's output is not finite.

    **Limits.** Every position (robots, prey, pools, obstacles) must have norm at most
    :attr:`max_position`, the env's start bound ``R = spawn_radius + max_cycles * dt * |v_max|``
    (``1 + 200 * 0.1 * sqrt(2) = 29.28`` with the default arguments): the farthest a robot gets
    from the origin in a training episode. Beyond it ``act`` raises a ``ValueError`` that names
    the argument and states ``R``; a larger ``spawn_radius`` or ``max_cycles`` in the env's
    arguments widens it (neither changes an observation). Velocities and headings may have any
    magnitude up to :attr:`max_abs_state` (1e6); velocities are clipped to the action box, as
    the env does.

    :param policy: a :class:`~sb3_hepn.HEPNPPO` model, its
        :class:`~sb3_hepn.policies.base.MAPPOPolicy`, or a function ``local rows (B, D) float32 ->
        mean actions (B, 2)`` (numpy), as :meth:`from_onnx` builds
    :param env: an instance of the task env (``envs.<task>_v0.parallel_env(...)``, wrapped
        or not) with the same number of agents and entities as in training; the controller
        resets it at every call, so don't share it
    :param log_std: log standard deviation for ``deterministic=False`` when ``policy`` is a
        function (read from a torch policy otherwise)
    :param initial_heading: heading of stopped robots before any memory
    :param seed: seed of the noise for ``deterministic=False``
    :param action_squash: when ``policy`` is a function: ``"radial_tanh"`` if its outputs are
        the squashed means ``f(mean)`` of a policy trained with ``action_squash`` (as
        :meth:`from_onnx` reads it from the file), so that ``deterministic=False`` draws
        ``f(f^{-1}(action) + noise)``; read from a torch policy otherwise
    :raises ValueError: a ``log_std`` that is not finite, or neither one value nor one per action
        axis; an ``action_squash`` that is unknown, or with an action box that is not ``[-v, v]^n``
    """

    #: the largest magnitude of a velocity or heading value: the envs' own limit on any finite
    #: argument; beyond it a measurement is no physical state. Positions have the tighter
    #: :attr:`max_position`
    max_abs_state = MAGNITUDE_LIMIT
    #: the largest norm of a position (set per instance: the env's ``start_bound``)
    max_position: float

    def __init__(
        self,
        policy: Any,
        env: Any,
        log_std: float | np.ndarray | None = None,
        initial_heading: tuple[float, float] = (1.0, 0.0),
        seed: int | None = None,
        action_squash: str | None = None,
    ) -> None:
        self.env = _base_env(env)
        self.layout = self.env.observation_layout
        space = self.env.action_space(self.env.possible_agents[0])
        self.low = np.asarray(space.low, dtype=np.float32)
        self.high = np.asarray(space.high, dtype=np.float32)
        self.n_agents = len(self.env.possible_agents)
        self.max_position = float(self.env.start_bound)
        if callable(policy) and not hasattr(policy, "actor") and not hasattr(policy, "policy"):
            self.policy = None
            self._actor = policy
        else:
            self.policy = as_policy(policy)
            if self.policy.layout.actor != self.layout:
                raise ValueError(
                    "env: its observation layout differs from the policy's (actor rows of "
                    f"{self.layout.size} vs {self.policy.layout.actor.size} values; slots {self.layout.slot_types} "
                    f"vs {self.policy.layout.actor.slot_types}): build it with the training env_kwargs"
                )
            self._actor = torch_actor(self.policy)  # the deterministic action: squashed with action_squash
            log_std = self.policy.log_std.detach().cpu().numpy()
            action_squash = self.policy.action_squash
        self.action_squash = action_squash
        if action_squash is not None:
            if action_squash != "radial_tanh":
                raise ValueError(f"action_squash must be None or 'radial_tanh', got {action_squash!r}")
            radius = float(self.high.flat[0])
            if not (np.all(self.high == radius) and np.all(self.low == -self.high) and radius > 0):
                raise ValueError(f"action_squash: needs an action box [-v, v]^n, got {self.low} to {self.high}")
        self.log_std = None
        if log_std is not None:
            self.log_std = _real_array("log_std", log_std)
            if self.log_std.ndim > 1 or self.log_std.size not in (1, self.low.size):
                raise ValueError(f"log_std: expected one value or {self.low.size}, got shape {self.log_std.shape}")
        heading = _real_array("initial_heading", initial_heading, self.max_abs_state)
        if heading.shape != (2,) or not np.linalg.norm(heading) > 0:
            raise ValueError(f"initial_heading must be a non-zero (2,) vector, got {initial_heading!r}")
        self.initial_heading = heading / np.linalg.norm(heading)
        self.headings = np.tile(self.initial_heading, (self.n_agents, 1))
        self._rng = np.random.default_rng(seed)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_model(
        cls,
        path: str | Path,
        task: str | None = None,
        env_kwargs: dict[str, Any] | None = None,
        device: str = "cpu",
        safe: bool = False,
        **kwargs: Any,
    ) -> Controller:
        """Load a saved :class:`~sb3_hepn.HEPNPPO` or :class:`~sb3_hepn.HEPNSAC` zip and build the task env.

        ``task`` and ``env_kwargs`` default to those in ``config.yml`` next to the zip (as the
        CLI writes it: ``task`` and ``env_kwargs`` at the top level); arguments given here win.

        :param path: the ``.zip`` of ``model.save`` (the suffix may be left out)
        :param task: the task name (one of ``envs.TASKS``); needed without a ``config.yml``
        :param env_kwargs: the task's constructor arguments (``n_agents`` etc., as in training)
        :param device: torch device of the policy
        :param safe: never unpickle the zip: rebuild the model from the run's ``config.yml`` (as
            the CLI writes it) with trusted code and read its tensors only, as ``eval --safe``
            does (:func:`sb3_hepn.run.models.load_model`). Otherwise the ``load`` of the zip's
            algorithm (the method of ``config.yml``, else the one the zip records, else
            ``HEPNPPO``), which unpickles the zip (only for files you trust)
        :param kwargs: the remaining arguments of :class:`Controller`
        :raises ConfigError: (a ``ValueError``) a malformed zip or run config, in one line
        :raises ValueError: a ``task`` other than the one of ``config.yml``, or an env whose
            observation layout is not the policy's
        """
        from sb3_hepn.run.config import read_run_config
        from sb3_hepn.run.models import algorithm_of, load_model, load_trusted_zip

        path = Path(path)
        zip_path = path if path.suffix == ".zip" or not path.with_suffix(".zip").exists() else path.with_suffix(".zip")
        if safe:
            model, config = load_model(zip_path, safe=True, device=device)
        else:
            config = read_run_config(zip_path.parent) if (zip_path.parent / "config.yml").is_file() else None
        if task is None:
            if config is None:
                raise ValueError(f"from_model: no config.yml next to {zip_path}; pass task= (and env_kwargs=)")
            task = config["task"]
            if env_kwargs is None:
                env_kwargs = config["env_kwargs"]
        elif config is not None and config["task"] != task:
            raise ValueError(f"from_model: {zip_path} was trained on {config['task']} (its config.yml), not {task}")
        elif env_kwargs is None and config is not None:
            env_kwargs = config["env_kwargs"]
        if not safe:
            model = load_trusted_zip(zip_path, algorithm_of(zip_path, config), device=device)
        policy, env = as_policy(model), cls._make_env(task, env_kwargs)
        if policy.layout.actor != env.observation_layout:
            raise ValueError(
                f"from_model: {zip_path} holds a policy that reads {describe_layout(policy.layout.actor)}, but {task} "
                f"with env_kwargs={env_kwargs} observes {describe_layout(env.observation_layout)}"
            )
        return cls(policy, env, **kwargs)

    @classmethod
    def from_onnx(
        cls, path: str | Path, task: str | None = None, env_kwargs: dict[str, Any] | None = None, **kwargs: Any
    ) -> Controller:
        """A controller that runs the ONNX actor of :func:`export_actor_onnx` with onnxruntime (no torch).

        The file must be an actor (``export_actor_onnx``) or a GCS team decision
        (``export_gcs_onnx(part="team")``). A file that records what it is for (written by this
        version) is refused, with a one-line ``ValueError`` naming both, if it was exported for
        another task, for another observation layout (slot types and counts, which tell the tasks
        and the team sizes apart) or, for a GCS team, another team size. A file of an older
        version records only its row size, and only that is compared.

        :param path: the ``.onnx`` file
        :param task: the task name (one of ``envs.TASKS``); default: the one the file records
        :param env_kwargs: the task's constructor arguments, as in training; default: those the
            file records if it records this task (else the task's defaults)
        :param kwargs: the remaining arguments of :class:`Controller`
        :raises ValueError: a file that cannot be read or opened (missing, truncated, corrupt: one
            line naming it), that is not an actor graph, or that was exported for another task or layout
        """
        session = onnx_session(path)  # any failure to open it: a ValueError naming it
        meta = {
            key[len(META_PREFIX) :]: value
            for key, value in session.get_modelmeta().custom_metadata_map.items()
            if key.startswith(META_PREFIX)
        }
        if "actor_size" not in meta:  # every version records it; none: not ours, or stripped
            raise ValueError(f"{path}: no sb3_hepn metadata: not an actor of export_actor_onnx")
        inputs = [(i.name, i.shape) for i in session.get_inputs()]
        outputs = [o.name for o in session.get_outputs()]
        if [name for name, _ in inputs] != ["observation"] or outputs != ["action"] or len(inputs[0][1]) != 2:
            part = meta.get("part", "?")
            raise ValueError(f"{path}: a graph of {[n for n, _ in inputs]} -> {outputs} (part {part!r}), not an actor")
        recorded = meta.get("task")
        if task is None:
            if recorded is None:
                raise ValueError(f"{path}: records no task; pass task= (one of {tuple(REGISTRY)})")
            task = recorded
        elif recorded is not None and recorded != task:
            raise ValueError(f"{path}: an actor exported for the {recorded} task, not for {task}")
        if env_kwargs is None and recorded == task and "env_kwargs" in meta:
            env_kwargs = _meta_json(path, meta, "env_kwargs", dict)
        env = cls._make_env(task, env_kwargs)
        layout = env.observation_layout
        if "layout" in meta:
            try:
                exported = layout_from_meta(meta["layout"])
            except ValueError as exc:
                raise ValueError(f"{path}: malformed metadata sb3_hepn.layout ({exc})") from None
            if exported != layout:
                what = f"{recorded} with " if recorded else ""
                raise ValueError(
                    f"{path}: the actor was exported for {what}{describe_layout(exported)}, "
                    f"but {task} with env_kwargs={env_kwargs} observes {describe_layout(layout)}: "
                    "build it with the training env_kwargs"
                )
        else:  # format 1: only the row size is known
            size = _meta_json(path, meta, "actor_size", int)
            if size != layout.size:
                raise ValueError(
                    f"{path}: the actor reads rows of {size} values, but {task} with env_kwargs={env_kwargs} "
                    f"has rows of {layout.size}: build it with the training env_kwargs"
                )
        if meta.get("part") == "team" and "team_size" in meta:
            team = _meta_json(path, meta, "team_size", int)
            if team != len(env.possible_agents):
                raise ValueError(
                    f"{path}: a GCS team decision for teams of {team}, but {task} with env_kwargs={env_kwargs} "
                    f"has {len(env.possible_agents)} agents"
                )
        if "log_std" not in kwargs and "log_std" in meta:
            kwargs["log_std"] = np.asarray(_meta_json(path, meta, "log_std", list))
        if "action_squash" not in kwargs and "action_squash" in meta:
            kwargs["action_squash"] = meta["action_squash"]

        def run(rows: np.ndarray) -> np.ndarray:
            return session.run(["action"], {"observation": np.ascontiguousarray(rows, dtype=np.float32)})[0]

        controller = cls(run, env, **kwargs)
        controller.session = session
        controller.metadata = meta
        return controller

    @staticmethod
    def _make_env(task: str, env_kwargs: dict[str, Any] | None):
        if task not in REGISTRY:
            raise ValueError(f"task must be one of {tuple(REGISTRY)}, got {task!r}")
        env_kwargs = {k: v for k, v in dict(env_kwargs or {}).items() if k != "render_mode"}
        return make_parallel_env(task, **env_kwargs)

    # ------------------------------------------------------------------ control
    def reset_headings(self, headings: np.ndarray | None = None) -> None:
        """Forget the remembered headings (back to ``initial_heading``), or set them ``(N, 2)``."""
        if headings is None:
            self.headings = np.tile(self.initial_heading, (self.n_agents, 1))
            return
        h = _real_array("headings", headings, self.max_abs_state)
        if h.shape != (self.n_agents, 2):
            raise ValueError(f"headings must have shape {(self.n_agents, 2)}, got {h.shape}")
        norm = np.linalg.norm(h, axis=-1, keepdims=True)
        if not np.all(norm > 0):
            raise ValueError("headings must be non-zero vectors")
        self.headings = h / norm

    def _options(self, state: dict[str, Any]) -> dict[str, Any]:
        """The reset options of a state: every value checked (finite, real, bounded), the agents' arrays shaped."""
        accepted, task = self.env.accepted_options, _task_name(self.env)
        options: dict[str, Any] = {}
        for key, value in state.items():
            if value is None and key not in ("agent_positions", "agent_velocities"):  # never a random state
                continue
            if key not in accepted:
                raise ValueError(f"{key}: the {task} task has no such entity (it accepts {list(accepted)})")
            is_position = key.endswith(("_position", "_positions"))
            options[key] = _real_array(key, value, math.inf if is_position else self.max_abs_state)
            if is_position:
                self._check_position(key, options[key])
            if key.startswith("agent_") and options[key].shape != (self.n_agents, 2):
                raise ValueError(f"{key} must have shape {(self.n_agents, 2)}, got {options[key].shape}")
        for key in self.env.required_state:
            if key not in options:
                raise ValueError(f"{key}: the {task} task needs it to compute the observations")
        return options

    def _check_position(self, key: str, array: np.ndarray) -> None:
        """Positions ``(..., 2)`` of norm at most :attr:`max_position` (the env's own test, so that
        both agree to the last bit); other shapes are left to the env's shape check."""
        if not array.size or array.shape[-1:] != (2,):
            return
        limit = self.max_position
        largest = float(np.abs(array).max())
        if largest <= limit:  # no overflow: the norm exactly as env.reset computes it
            norm = float(np.linalg.norm(array, axis=-1).max())
            if norm <= limit:
                return
        else:  # the message's norm without overflow
            norm = largest * float(np.linalg.norm(array / largest, axis=-1).max())
        raise ValueError(
            f"{key}: a position of norm {norm:.6g} lies beyond the start bound R = {limit:.6g} of this env "
            "(spawn_radius + max_cycles * dt * |v_max|); a larger spawn_radius or max_cycles widens it"
        )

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
        :param deterministic: the mean action (default; squashed with ``action_squash``) or a
            sample of the Gaussian policy (of its squash with ``action_squash``)
        :return: finite float32 commands inside the action box
        :raises ValueError: ``None``, a complex, non-numeric, wrongly shaped or non-finite array, a
            position of norm beyond :attr:`max_position` or a velocity or heading beyond
            :attr:`max_abs_state` (the message names it), a missing or foreign entity;
            an actor output that is not ``(N, 2)`` finite real numbers (the message names ``policy``)
        """
        rows = self.observations(
            agent_positions,
            agent_velocities,
            agent_headings=agent_headings,
            prey_position=prey_position,
            prey_velocity=prey_velocity,
            pool_positions=pool_positions,
            obstacle_positions=obstacle_positions,
        )
        try:
            action = _real_array("the actor's output", self._actor(rows[:, : self.layout.size]))
        except ValueError as exc:
            raise ValueError(f"policy: {exc}: the model is broken, or the state is far from training") from None
        shape = (self.n_agents, *self.low.shape)
        if action.shape != shape:
            raise ValueError(f"policy: the actor's output has shape {action.shape}, expected {shape}")
        if not deterministic:
            if self.log_std is None:
                raise ValueError("deterministic=False needs log_std (give it to the Controller)")
            squash = None if self.action_squash is None else float(self.high.flat[0])
            if squash is not None:  # the noise acts before the squash: back to the Gaussian's space
                action = _radial_atanh(action, squash)
            with np.errstate(over="ignore", invalid="ignore"):  # a huge std: infinite noise, clipped below
                noise = np.exp(self.log_std) * self._rng.standard_normal(action.shape)
                action = action + np.nan_to_num(noise, nan=0.0, posinf=np.inf, neginf=-np.inf)  # inf * 0
            if squash is not None:
                action = _radial_tanh(action, squash)
        return np.clip(action, self.low, self.high).astype(np.float32)

    __call__ = act

"""The model of a run: built from its config, loaded from a zip (trusted) or rebuilt and checked (safe).

Plain loading (``HEPNPPO.load``) unpickles the zip's ``data``: only for files you trust. Safe
loading never does: the model is rebuilt from the run's config with trusted code, and the zip's
structure, declared sizes and tensor shapes are checked before any tensor is read.
"""

from __future__ import annotations

import copy
import json
import re
import tempfile
import zipfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.save_util import recursive_getattr

from envs.scripted import make_expert
from sb3_hepn.common.vec_env import make_vec_env
from sb3_hepn.run.algos import ALGOS
from sb3_hepn.run.config import ConfigError, RunConfig, env_id, read_run_config, validate_env_kwargs, validate_section
from sb3_hepn.run.run_files import (
    IDENTITY_MEMBER,
    MANIFEST,
    REPLAY_ARRAYS,
    checkpoints,
    config_errors,
    read_identity,
    read_manifest,
    replay_path,
    sha256,
)

#: the members of an SB3 zip besides the ``<name>.pth`` of ``_get_torch_save_params`` (and the run's identity)
ZIP_EXTRAS = ("data", "pytorch_variables.pth", "_stable_baselines3_version", "system_info.txt", IDENTITY_MEMBER)
#: the most bytes of a zip's ``data`` member read (as JSON text, never unpickled) to check an old zip's spaces
MAX_DATA_BYTES = 16_000_000
#: a zip may declare at most this many times its size on disk (deflate bombs declare thousands)
MAX_EXPANSION = 20


def training_vec_env(config: RunConfig, seed: int):
    """The VecEnv a config trains on: its task, copies and env arguments, the method's rows, the
    config's reward credit; copy ``k`` seeded with ``seed + k``."""
    spec = ALGOS[config.algo]
    return make_vec_env(
        config.task,
        config.n_envs,
        config.env_kwargs,
        seed=seed,
        centralised_critic=spec.centralised_critic,
        reward_credit=config.reward_credit,
    )


def build_model(config: RunConfig, seed: int, tensorboard_log: str | None = None, verbose: int = 0):
    """The model a config describes, on a fresh VecEnv (trusted code: nothing unpickled)."""
    spec = ALGOS[config.algo]
    venv = training_vec_env(config, seed)
    policy_kwargs = dict(config.policy_kwargs, **spec.policy_fixed)
    if spec.takes_layout:
        policy_kwargs["layout"] = venv.layout
    kwargs = {**config.algo_kwargs, **spec.fixed}
    if kwargs.get("expert") is not None:  # the config names the expert; the trainer takes the labeller
        kwargs["expert"] = make_expert(kwargs["expert"], config.task, config.env_kwargs, venv.layout)
    return spec.algorithm(
        config.policy,
        venv,
        policy_kwargs=policy_kwargs,
        seed=seed,
        tensorboard_log=tensorboard_log,
        verbose=verbose,
        **kwargs,
    )


def load_model(model_path: str | Path, safe: bool = False, device: str = "cpu") -> tuple[Any, dict[str, Any]]:
    """Load a run's model and its run config (``config.yml`` of its run directory).

    :param model_path: the ``model.zip`` or a ``checkpoints/ckpt_<steps>.zip`` of a run directory
    :param safe: never unpickle the zip: rebuild the model from the run's config with trusted
        code and read tensors only (:func:`set_parameters_safely`); otherwise ``HEPNPPO.load``,
        which unpickles the zip's data (only for files you trust), after :func:`check_model_zip`
    :param device: torch device
    :return: ``(model, run config)``
    :raises ConfigError: a missing or malformed run config or zip (one line naming the file)
    """
    model_path = Path(model_path)
    run_dir = model_path.parent
    if run_dir.name == "checkpoints" and not (run_dir / "config.yml").is_file():
        run_dir = run_dir.parent  # a checkpoint: the run's config is one level up
    where = run_dir / "config.yml"
    with config_errors(where, "unreadable run config"):
        run = read_run_config(run_dir)
        task, algo = run["task"], run.get("algo")
        if algo not in ALGOS:
            raise ConfigError(f"{where}: unknown algo {algo!r}")
    check_model_identity(model_path, run, where)
    if not safe:
        return load_trusted_zip(model_path, ALGOS[algo].algorithm, device=device), run
    with config_errors(where, "cannot build the model it describes"):
        config = validate_section(_run_section(run, where), task, algo, str(where))
        # the zip's identity was checked against the run's env_kwargs: the section must build that env
        if json.loads(json.dumps(config.env_kwargs)) != json.loads(json.dumps(run.get("env_kwargs") or {})):
            raise ConfigError(
                f"{where}: its section's env_kwargs {config.env_kwargs} are not the run's env_kwargs "
                f"{run.get('env_kwargs') or {}}: the model would be rebuilt for another env"
            )
        model = build_model(config, seed=int(run.get("seed", 0)))
    set_parameters_safely(model, model_path, device=device)
    return model, run


def check_model_identity(model_path: Path, run: dict[str, Any], where: Path) -> None:
    """Refuse a model zip that is not the model of the run ``where`` describes.

    A zip a run wrote records its task, method and env arguments (``sb3_hepn.json``); each must
    be the run's. A zip without them (saved by ``model.save``, or by an older version) must at
    least have the run's policy class and observation space (shape, and bounds where it declares
    them), read from its ``data`` as JSON text, never unpickled.

    :raises ConfigError: one line naming both
    """
    identity = read_identity(model_path)
    wanted = {"task": run["task"], "algo": run.get("algo"), "env_kwargs": run.get("env_kwargs") or {}}
    wanted = json.loads(json.dumps(wanted))
    if identity is not None:
        differ = [key for key in wanted if identity.get(key) != wanted[key]]
        if differ:
            raise ConfigError(
                f"{model_path}: a model of {identity.get('task')}/{identity.get('algo')} "
                f"(env_kwargs {identity.get('env_kwargs')}), but {where} is a run of {wanted['task']}/{wanted['algo']} "
                f"(env_kwargs {wanted['env_kwargs']}): they differ in {', '.join(differ)}"
            )
        return
    _check_saved_spaces(model_path, run, where)


def _space_numbers(text: Any) -> np.ndarray | None:
    """The numbers of a space bound as SB3 writes it (``str`` of an array), ``None`` if summarised."""
    if not isinstance(text, str) or "..." in text:
        return None
    return np.array([float(t) for t in re.findall(r"[-+]?(?:inf|nan|\d+\.?\d*(?:e[-+]?\d+)?)", text)])


def _check_saved_spaces(model_path: Path, run: dict[str, Any], where: Path) -> None:
    """An old zip's policy class and observation space are the run's (see :func:`check_model_identity`)."""
    with config_errors(model_path, "not a readable zip file"), zipfile.ZipFile(model_path) as archive:
        if "data" not in archive.namelist() or archive.getinfo("data").file_size > MAX_DATA_BYTES:
            return  # a tensors-only zip: the safe loader's shape checks are all there is to compare
        data = json.loads(archive.read("data"))
    task, algo = run["task"], run.get("algo")
    policy = re.search(r"<function (\w+)\.__init__", str((data.get("policy_class") or {}).get("__init__", "")))
    wanted_policy = ALGOS[algo].policy_class
    if policy is not None and policy.group(1) not in {c.__name__ for c in wanted_policy.__mro__}:
        raise ConfigError(
            f"{model_path}: a {policy.group(1)} model, but {where} is a run of {algo} ({wanted_policy.__name__})"
        )
    saved = data.get("observation_space") or {}
    with config_errors(where, "cannot build the env it describes"):
        space = make_vec_env(task, 1, run.get("env_kwargs") or {}).observation_space
    shape = re.findall(r"\d+", str(saved.get("_shape", "")))
    if shape and tuple(int(n) for n in shape) != space.shape:
        raise ConfigError(
            f"{model_path}: observations of shape ({', '.join(shape)}), but {where} describes "
            f"{task} rows of shape {space.shape}: the model of another task or team size"
        )
    for bound, expected in (("low", space.low), ("high", space.high)):
        numbers = _space_numbers(saved.get(bound))
        if numbers is None or numbers.shape != expected.shape or np.all(np.isinf(numbers)):
            continue  # summarised, or unbounded (0.1.0 declared no bounds)
        if not np.allclose(numbers, expected, rtol=1e-5, atol=1e-6, equal_nan=True):
            raise ConfigError(
                f"{model_path}: its observation bounds are not those of the {task} env "
                f"{where} describes: the model of another task or env"
            )


def _run_section(run: dict[str, Any], where: Path) -> dict[str, Any]:
    """The method section a run config holds (its ``config``: the section it trained with)."""
    task, algo = run["task"], run.get("algo")
    section = (run.get("config") or {}).get(env_id(task), {}).get(algo)
    if not isinstance(section, dict):
        raise ConfigError(f"{where}: config: no section {env_id(task)}.{algo}")
    return section


def with_policy_of(model: Any, config: RunConfig, seed: int) -> Any:
    """A model built for ``config`` that holds ``model``'s policy weights.

    A graph policy's weights do not depend on the team size, so a model trained on N agents acts
    on another N this way unchanged (zero-shot transfer); a policy whose input grows with N (MLP,
    ESP, GCS) has no weights for another N and is refused.

    :raises ConfigError: the observation size changes and the method is not a graph method
    """
    other = build_model(config, seed)
    shapes = model.observation_space.shape, other.observation_space.shape
    if shapes[0] != shapes[1] and not ALGOS[config.algo].is_graph:
        raise ConfigError(
            f"{config.algo} reads a fixed-size observation ({shapes[0][0]} values) and the new env "
            f"gives {shapes[1][0]}: only the graph methods "
            f"({', '.join(a for a, spec in ALGOS.items() if spec.is_graph)}) act on another team size"
        )
    other.policy.load_state_dict(model.policy.state_dict())
    return other


def with_env_kwargs(model: Any, run: dict[str, Any], env_kwargs: dict[str, Any], run_dir: Path) -> tuple[Any, dict]:
    """The run's model on its task with ``env_kwargs`` over the run's own (another team size, visual
    range or start region: ``sb3_hepn eval --env-kwargs``), by :func:`with_policy_of`.

    :param model: the run's loaded model
    :param run: its run config
    :param env_kwargs: the env arguments that change (validated like a config's, named ``--env-kwargs``)
    :param run_dir: the run directory, for messages
    :return: ``(model, the env arguments it now plays with)``
    :raises ConfigError: an unknown or out-of-range argument, or a non-graph method on another team size
    """
    task, algo = run["task"], run["algo"]
    where = run_dir / "config.yml"
    section = _run_section(run, where)
    merged = {**(section.get("env_kwargs") or {}), **env_kwargs}
    validate_env_kwargs(task, merged, "--env-kwargs")
    config = validate_section({**section, "env_kwargs": merged}, task, algo, f"{where} with --env-kwargs")
    return with_policy_of(model, config, int(run.get("seed", 0))), config.env_kwargs


# ---------------------------------------------------------------------- model zips
def _tensor_files(algorithm: type) -> tuple[list[str], list[str]]:
    """The ``<name>.pth`` members of a zip of ``algorithm``: those every zip of it holds, and those
    only some do (SAC's ``ent_coef_optimizer``, saved with a learned entropy coefficient only).

    ``_get_torch_save_params`` reads no attribute but SAC's ``ent_coef_optimizer``, set here both ways.
    """
    variants = []
    for ent_coef_optimizer in (None, object()):
        blank = object.__new__(algorithm)
        blank.ent_coef_optimizer = ent_coef_optimizer
        variants.append([f"{name}.pth" for name in blank._get_torch_save_params()[0]])
    required = [name for name in variants[0] if name in variants[1]]
    optional = sorted({*variants[0], *variants[1]} - set(required))
    return required, optional


def check_model_zip(
    path: str | Path,
    tensor_files: Iterable[str],
    require_data: bool = True,
    max_member_bytes: int | None = None,
    optional_files: Iterable[str] = (),
) -> None:
    """Check an SB3 model zip's structure without unpickling anything.

    It must be a zip whose members are exactly SB3's (``tensor_files``, ``data`` and SB3's extras;
    no other name, no path, no duplicate), whose declared sizes stay within :data:`MAX_EXPANSION`
    times its size on disk (and ``max_member_bytes`` per ``.pth`` member), and whose members all
    match their CRC.

    :param path: the zip
    :param tensor_files: the ``.pth`` members it must hold
    :param require_data: it must hold ``data`` (the pickled attributes ``HEPNPPO.load`` needs)
    :param max_member_bytes: the most bytes a ``.pth`` member may declare
    :param optional_files: ``.pth`` members it may hold (SAC's ``ent_coef_optimizer.pth``)
    :raises ConfigError: one line naming the file and the problem
    """
    path = Path(path)
    required = [*tensor_files, *(["data"] if require_data else [])]
    allowed = {*required, *optional_files, *ZIP_EXTRAS}
    if not path.is_file():
        raise ConfigError(f"{path}: model not found")
    with config_errors(path, "not a readable zip file"), zipfile.ZipFile(path) as archive:
        infos = archive.infolist()
        names: set[str] = set()
        for info in infos:
            if info.filename not in allowed:
                raise ConfigError(f"{path}: unexpected member {info.filename!r} (a model zip holds {sorted(allowed)})")
            if info.filename in names:
                raise ConfigError(f"{path}: member {info.filename!r} appears twice")
            names.add(info.filename)
        for name in required:
            if name not in names:
                raise ConfigError(f"{path}: missing member {name!r}")
        declared = sum(info.file_size for info in infos)
        if declared > MAX_EXPANSION * path.stat().st_size + (1 << 20):
            raise ConfigError(
                f"{path}: its members declare {declared} bytes, far more than the zip's "
                f"{path.stat().st_size} (a zip bomb?)"
            )
        for info in infos:
            if max_member_bytes is not None and info.filename.endswith(".pth") and info.file_size > max_member_bytes:
                raise ConfigError(
                    f"{path}: member {info.filename!r} declares {info.file_size} bytes, more than "
                    f"the {max_member_bytes} the model it describes can need"
                )
        bad = archive.testzip()  # reads every member in blocks: bounded by the checks above
        if bad is not None:
            raise ConfigError(f"{path}: member {bad!r} is corrupt (CRC mismatch)")


def _tensor_bytes(module: th.nn.Module) -> int:
    """The bytes of a module's state dict."""
    return sum(t.numel() * t.element_size() for t in module.state_dict().values())


def _shape(value: Any) -> str:
    """A tensor's shape and dtype, or another value's type, for messages."""
    return f"{tuple(value.shape)} {value.dtype}" if isinstance(value, th.Tensor) else type(value).__name__


def _check_module_state(loaded: Any, module: th.nn.Module, where: str) -> None:
    """The loaded state dict has exactly ``module``'s keys, each a tensor of its shape and dtype."""
    reference = module.state_dict()
    if not isinstance(loaded, dict) or not all(isinstance(key, str) for key in loaded):
        raise ConfigError(f"{where}: expected a state dict, got {type(loaded).__name__}")
    missing, unexpected = sorted(set(reference) - set(loaded)), sorted(set(loaded) - set(reference))
    if missing or unexpected:
        raise ConfigError(f"{where}: its keys are not the model's (missing {missing[:3]}, unexpected {unexpected[:3]})")
    for key, want in reference.items():
        got = loaded[key]
        if not isinstance(got, th.Tensor) or got.shape != want.shape or got.dtype != want.dtype:
            raise ConfigError(f"{where}: {key} is {_shape(got)}, the model's is {_shape(want)}")


def _stepped_state(optimizer: th.optim.Optimizer) -> dict[str, Any]:
    """The state dict ``optimizer`` would have after one step: a copy steps on copies of its
    parameters, with zero gradients (the model is untouched)."""
    clone = copy.deepcopy(optimizer)
    for group in clone.param_groups:
        for param in group["params"]:
            param.grad = th.zeros_like(param)
    clone.step()
    return clone.state_dict()


def _check_optimizer_state(loaded: Any, optimizer: th.optim.Optimizer, where: str) -> None:
    """The loaded optimizer state has ``optimizer``'s parameter groups, plain hyperparameters, and
    per parameter the entries of a stepped ``optimizer``, each of the same shape and dtype."""
    reference = _stepped_state(optimizer)
    groups = reference["param_groups"]
    if not isinstance(loaded, dict) or set(loaded) != {"state", "param_groups"}:
        raise ConfigError(f"{where}: expected an optimizer state dict")
    loaded_groups, state = loaded["param_groups"], loaded["state"]
    if (
        not isinstance(loaded_groups, list)
        or len(loaded_groups) != len(groups)
        or any(not isinstance(g, dict) or g.get("params") != r["params"] for g, r in zip(loaded_groups, groups))
    ):
        raise ConfigError(f"{where}: its parameter groups are not the model's")
    for group in loaded_groups:
        for key, value in group.items():
            values = value if isinstance(value, (list, tuple)) else [value]
            if not all(v is None or isinstance(v, (bool, int, float)) for v in values):
                raise ConfigError(f"{where}: hyperparameter {key!r} is {type(value).__name__}")
    if not isinstance(state, dict) or not set(state) <= set(reference["state"]):
        raise ConfigError(f"{where}: its state is not of the model's parameters")
    for index, entry in state.items():
        want = reference["state"][index]
        if not isinstance(entry, dict) or set(entry) != set(want):
            raise ConfigError(f"{where}: the state of parameter {index} is not {sorted(want)}")
        for key, value in entry.items():
            scalar = isinstance(value, (int, float)) and not isinstance(value, bool) and want[key].dim() == 0
            if not scalar and not (
                isinstance(value, th.Tensor) and value.shape == want[key].shape and value.dtype == want[key].dtype
            ):  # a number: "step" of older torch
                raise ConfigError(
                    f"{where}: state {key!r} of parameter {index} is {_shape(value)}, "
                    f"the model's is {_shape(want[key])}"
                )


def _storage_bytes(obj: Any, seen: dict[int, int] | None = None) -> int:
    """The bytes of the distinct storages of every tensor in a loaded object."""
    seen = {} if seen is None else seen
    if isinstance(obj, th.Tensor):
        storage = obj.untyped_storage()
        seen[storage.data_ptr()] = storage.nbytes()
    elif isinstance(obj, dict):
        for value in obj.values():
            _storage_bytes(value, seen)
    elif isinstance(obj, (list, tuple)):
        for value in obj:
            _storage_bytes(value, seen)
    return sum(seen.values())


def _record_bytes(torch_file: Path) -> int:
    """The bytes of the tensor records (``<archive>/data/<key>``) of a torch zip file."""
    with zipfile.ZipFile(torch_file) as archive:
        return sum(info.file_size for info in archive.infolist() if re.search(r"/data/\d+$", info.filename))


def _in_memory(obj: Any) -> Any:
    """Copy every tensor of a loaded (memory-mapped) object into memory."""
    if isinstance(obj, th.Tensor):
        return obj.clone()
    if isinstance(obj, dict):
        for key in obj:
            obj[key] = _in_memory(obj[key])
        return obj
    if isinstance(obj, (list, tuple)):
        return type(obj)(_in_memory(v) for v in obj)
    return obj


def set_parameters_safely(model: Any, zip_path: str | Path, device: str = "cpu") -> None:
    """Load the tensors of a model zip into ``model`` (built with trusted code) without unpickling code.

    Checks the zip's structure (:func:`check_model_zip`, with declared sizes bounded by the
    model's), opens every ``.pth`` member with ``torch.load(weights_only=True, mmap=True)`` (so no
    tensor data is read yet), checks that the storages it declares are the records it holds,
    compares every tensor's shape and dtype with the model's, and only then calls
    ``set_parameters``. The zip's ``data`` is never read. Nothing in ``model`` changes unless
    every check passes.

    :param model: the model the zip's config describes
    :param zip_path: the ``model.zip`` or checkpoint
    :param device: torch device of the tensors
    :raises ConfigError: one line naming the file and the problem
    """
    zip_path = Path(zip_path)
    names, variable_names = model._get_torch_save_params()
    limit = 4 * _tensor_bytes(model.policy) + (1 << 20)  # the policy, Adam's two moments, headers
    # the tensors outside the state dicts (SAC's log_ent_coef), where the model has any
    files = [f"{name}.pth" for name in names] + (["pytorch_variables.pth"] if variable_names else [])
    check_model_zip(zip_path, files, require_data=False, max_member_bytes=limit)
    params, variables = {}, {}
    with zipfile.ZipFile(zip_path) as archive, tempfile.TemporaryDirectory() as tmp:
        for name in [*names, *(["pytorch_variables"] if variable_names else [])]:
            where = f"{zip_path}: {name}.pth"
            member = Path(tmp) / f"{name}.pth"
            member.write_bytes(archive.read(f"{name}.pth"))
            with config_errors(where, "not a tensors-only torch file"):
                loaded = th.load(member, map_location="cpu", weights_only=True, mmap=True)
                declared, records = _storage_bytes(loaded), _record_bytes(member)
            if declared != records:  # memory-mapped storages stop at the file's end: a larger one lied
                raise ConfigError(f"{where}: its tensors declare {declared} bytes, its records hold {records}")
            if name == "pytorch_variables":
                _check_variables(loaded, model, variable_names, where)
                variables = _in_memory(loaded)
                continue
            target = recursive_getattr(model, name)
            if isinstance(target, th.optim.Optimizer):
                _check_optimizer_state(loaded, target, where)
            else:
                _check_module_state(loaded, target, where)
            params[name] = _in_memory(loaded)
    with config_errors(zip_path, "cannot set the model's parameters"):
        model.set_parameters(params, exact_match=True, device=device)
        for name, value in variables.items():  # in place, as SB3's load: the optimizers hold them
            recursive_getattr(model, name).data.copy_(value.data)


def _check_variables(loaded: Any, model: Any, names: list[str], where: str) -> None:
    """The loaded ``pytorch_variables`` are exactly the model's (``names``), each a tensor of its shape and dtype."""
    if not isinstance(loaded, dict) or sorted(loaded) != sorted(names):
        got = sorted(map(str, loaded)) if isinstance(loaded, dict) else type(loaded).__name__
        raise ConfigError(f"{where}: expected the tensors {sorted(names)}, got {got}")
    for name in names:
        want, got = recursive_getattr(model, name), loaded[name]
        if not isinstance(got, th.Tensor) or got.shape != want.shape or got.dtype != want.dtype:
            raise ConfigError(f"{where}: {name} is {_shape(got)}, the model's is {_shape(want)}")


def _load_unchecked(path: Path, algorithm: type, **kwargs: Any) -> Any:
    """``algorithm.load`` with every failure as one ConfigError line."""
    with config_errors(path, "cannot load the model"):
        return algorithm.load(path, **kwargs)


def algorithm_of(model_path: Path, run: dict[str, Any] | None) -> type:
    """The algorithm class that loads a model zip: that of the run config's method if there is a
    run config, else that of the method the zip records (:func:`read_identity`), else ``HEPNPPO``
    (a zip of ``model.save`` without a run).

    :raises ConfigError: a method that is not one of ``ALGOS``, in one line naming the file
    """
    where, algo = (model_path.parent / "config.yml", run.get("algo")) if run is not None else (model_path, None)
    if algo is None:
        identity = read_identity(model_path)
        where, algo = model_path, identity.get("algo") if identity is not None else "hepn"
    if algo not in ALGOS:
        raise ConfigError(f"{where}: unknown algo {algo!r}")
    return ALGOS[algo].algorithm


def load_trusted_zip(path: str | Path, algorithm: type, **kwargs: Any) -> Any:
    """``algorithm.load(path, **kwargs)`` (which unpickles the zip's ``data``: trusted files only)
    after :func:`check_model_zip`, with every failure as one :class:`ConfigError` line.

    :param path: the model zip
    :param algorithm: the algorithm class (``HEPNPPO``)
    :param kwargs: passed to ``algorithm.load``
    :return: the model
    """
    path = Path(path)
    required, optional = _tensor_files(algorithm)
    check_model_zip(path, required, optional_files=optional)
    return _load_unchecked(path, algorithm, **kwargs)


def resume_model(ckpt_dir: Path, config: RunConfig, seed: int, **kwargs: Any) -> Any:
    """The model of the newest checkpoint of ``ckpt_dir`` that loads, on a fresh VecEnv.

    An unreadable checkpoint (empty, truncated, corrupt) is skipped with one printed line. A
    readable one is unpickled only if the manifest holds its sha256 (this run wrote it).

    :param ckpt_dir: the run's checkpoint directory
    :param config: the run's config (its VecEnv)
    :param seed: the run's seed; the VecEnv is seeded ``seed + agent_steps``
    :param kwargs: passed to ``load`` (``tensorboard_log``, ``verbose``)
    :raises FileNotFoundError: no checkpoint, or none readable
    :raises ConfigError: the newest readable checkpoint is not one this run wrote
    """
    spec = ALGOS[config.algo]
    algorithm = spec.algorithm
    required, optional = _tensor_files(algorithm)
    found = checkpoints(ckpt_dir)
    if not found:
        raise FileNotFoundError(f"{ckpt_dir}: no checkpoint to resume from")
    manifest = read_manifest(ckpt_dir)
    for steps, path in found:
        try:
            check_model_zip(path, required, optional_files=optional)
        except ConfigError as exc:
            print(f"resume: skipping {exc}")
            continue
        if manifest.get(path.name) != sha256(path):
            state = "is not in" if path.name not in manifest else "differs from the one in"
            raise ConfigError(
                f"{path}: not a checkpoint this run wrote (its sha256 {state} {ckpt_dir / MANIFEST}); "
                "refusing to unpickle it: remove it to resume from an older checkpoint"
            )
        # fresh episodes after a resume, not a replay of the first ones
        venv = training_vec_env(config, seed + steps)
        try:
            model = _load_unchecked(path, algorithm, env=venv, **kwargs)
        except ConfigError as exc:
            print(f"resume: skipping {exc}")
            continue
        if spec.off_policy:  # the transitions the next updates sample from
            restore_replay_buffer(model, path, manifest)
        return model
    raise FileNotFoundError(f"{ckpt_dir}: no readable checkpoint to resume from ({len(found)} skipped)")


def restore_replay_buffer(model: Any, checkpoint: Path, manifest: dict[str, str]) -> None:
    """Fill an off-policy model's (empty) replay buffer with the one saved beside ``checkpoint``
    (:func:`~sb3_hepn.run.run_files.save_replay_buffer`): numpy arrays only, never unpickled.

    Without that file (removed, or an older checkpoint's, which a newer one replaces) the buffer
    starts empty, with one printed line: the updates then sample the transitions collected since.

    :param model: the model loaded from ``checkpoint``
    :param checkpoint: the checkpoint zip
    :param manifest: the checkpoint directory's manifest
    :raises ConfigError: a buffer file this run did not write (its sha256 is not the manifest's),
        or whose arrays are not the model's buffer's
    """
    buffer, path = model.replay_buffer, replay_path(checkpoint)
    if not path.is_file():
        print(f"resume: {checkpoint.name} has no saved replay buffer ({path.name}): it starts empty")
        return
    if manifest.get(path.name) != sha256(path):
        raise ConfigError(
            f"{path}: not a replay buffer this run wrote (its sha256 is not in {checkpoint.parent / MANIFEST}); "
            "remove it to resume with an empty replay buffer"
        )
    with config_errors(path, "not a replay buffer of this run"), np.load(path, allow_pickle=False) as data:
        if sorted(data.files) != sorted([*REPLAY_ARRAYS, "pos", "full"]):
            raise ValueError(f"members {sorted(data.files)}")
        pos, full = int(data["pos"]), bool(data["full"])
        filled = buffer.buffer_size if full else pos
        if not 0 <= pos < buffer.buffer_size:
            raise ValueError(f"pos {pos} of a buffer of {buffer.buffer_size} steps")
        arrays = {}
        for name in REPLAY_ARRAYS:
            want, got = getattr(buffer, name), data[name]
            if got.shape != (filled, *want.shape[1:]) or got.dtype != want.dtype:
                raise ValueError(
                    f"{name} is {got.shape} {got.dtype}, the model's {(filled, *want.shape[1:])} {want.dtype}"
                )
            arrays[name] = got
    for name, values in arrays.items():
        getattr(buffer, name)[:filled] = values
    buffer.pos, buffer.full = pos, full

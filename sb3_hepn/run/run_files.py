"""The files of a run directory: atomic writes, the lock, ``config.yml``, checkpoints and their manifest.

- ``config.yml``: the resolved config (task, algo, seed, env_kwargs and the config section);
- ``checkpoints/ckpt_<agent_steps>.zip``: checkpoints at update boundaries, and
  ``checkpoints/manifest.json``: the sha256 of every checkpoint this run wrote; an off-policy run
  (HEPNSAC) also keeps the replay buffer of its newest checkpoint, ``ckpt_<agent_steps>.replay.npz``
  (numpy arrays, no pickle), so that a resumed run samples the transitions it had collected;
- ``.lock``: locked (``fcntl.flock``) by the training that uses the directory, holding its pid.

Every model zip a run writes records what it is in its member ``sb3_hepn.json`` (task, method,
policy, env arguments, observation size: :func:`model_identity`), which every loader checks
against the run it is asked to run.

Every file is written to a temporary name, fsynced and renamed
(:func:`sb3_hepn.common.files.atomic_write`), so a crash never leaves one half-written.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import re
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from sb3_hepn.common.files import TMP_PREFIX, atomic_write, write_text
from sb3_hepn.run.config import ConfigError, RunConfig, read_yaml

CHECKPOINT_PATTERN = re.compile(r"ckpt_(\d+)\.zip$")
#: the replay buffer saved beside an off-policy checkpoint ``ckpt_<steps>.zip``: ``ckpt_<steps>.replay.npz``
REPLAY_SUFFIX = ".replay.npz"
REPLAY_PATTERN = re.compile(r"ckpt_(\d+)\.replay\.npz$")
#: the arrays of SB3's ``ReplayBuffer`` a saved buffer holds (their filled steps), with ``pos`` and ``full``
REPLAY_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")
#: the checkpoints' sha256 digests, in the checkpoint directory
MANIFEST = "manifest.json"
#: the lock file of a run directory
LOCK_FILE = ".lock"


#: the zip member in which a run's model records what it is
IDENTITY_MEMBER = "sb3_hepn.json"
#: the most bytes an identity member may hold
MAX_IDENTITY_BYTES = 64_000


def run_directory(root: str | Path, task: str, algo: str, seed: int) -> Path:
    """The run directory ``<root>/<task>/<algo>_seed<seed>``."""
    return Path(root) / task / f"{algo}_seed{seed}"


# ---------------------------------------------------------------------- files
def one_line(exc: BaseException) -> str:
    """An exception as one short line: its type and its message, whitespace collapsed.

    :param exc: the exception
    :return: ``"<type>: <message>"``, at most about 300 characters
    """
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text[:300]}" if text else type(exc).__name__


@contextlib.contextmanager
def config_errors(where: str | Path, what: str) -> Iterator[None]:
    """Turn any error but :class:`ConfigError` raised in the block into a one-line ConfigError.

    :param where: the file the message names
    :param what: what failed, e.g. ``"not a readable zip file"``
    """
    try:
        yield
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(f"{where}: {what} ({one_line(exc)})") from None


def sha256(path: Path) -> str:
    """The hex sha256 digest of a file.

    :param path: the file
    :return: 64 hex digits
    """
    digest = hashlib.sha256()
    with path.open("rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _held_message(run_dir: Path, holder: str) -> str:
    return f"{run_dir}: another training (pid {holder}) is using this run directory"


def check_unlocked(run_dir: Path) -> None:
    """Refuse a run directory another training holds, without creating or changing anything.

    :raises FileExistsError: the lock is held (the message names the holder's pid)
    """
    try:
        fd = os.open(run_dir / LOCK_FILE, os.O_RDONLY)
    except FileNotFoundError:
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
        raise FileExistsError(_held_message(run_dir, holder)) from None
    finally:
        os.close(fd)  # closing releases a shared lock taken here


@contextlib.contextmanager
def lock_run_directory(run_dir: Path) -> Iterator[None]:
    """Hold an exclusive lock on a run directory for the block (``run_dir/.lock``, ``fcntl.flock``).

    The lock file holds the holder's pid. The kernel releases the lock when the holder's process
    dies, so a killed training leaves no stale lock.

    :param run_dir: the run directory (created if missing)
    :raises FileExistsError: another process holds the lock (the message names it and its pid)
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(run_dir / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            raise FileExistsError(_held_message(run_dir, holder)) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)


def remove_temporaries(*directories: Path) -> None:
    """Delete the temporary files killed writers left (call with the run directory locked).

    :param directories: the directories to clean
    """
    for directory in directories:
        for path in directory.glob(f"{TMP_PREFIX}*"):
            path.unlink(missing_ok=True)


# ---------------------------------------------------------------------- the state of a run directory
#: the files a run writes in its directory, besides ``checkpoints/`` and ``tb/``
RUN_FILES = ("config.yml", "returns.csv", "model.zip", "learning_curve.png", LOCK_FILE)


def run_state(run_dir: Path) -> str:
    """What a run directory holds, which decides what ``train`` may do with it.

    :return: ``"new"`` (no run file), ``"resumable"`` (a checkpoint), ``"started"`` (a run that
        stopped before its first checkpoint: a config, returns or logs, but no weights) or
        ``"finished"`` (a ``model.zip``, but no checkpoint to resume from)
    """
    if latest_checkpoint(run_dir / "checkpoints") is not None:
        return "resumable"
    if (run_dir / "model.zip").exists():
        return "finished"
    written = [name for name in RUN_FILES if name != LOCK_FILE and (run_dir / name).exists()]
    return "started" if written or (run_dir / "tb").exists() else "new"


# ---------------------------------------------------------------------- what a command may write
#: the longest name of one path component (most file systems)
MAX_NAME_BYTES = 255
#: how each kind of output starts: an existing file that does not is not replaced
OUTPUT_SIGNATURES = {"json": (b"{",), "gif": (b"GIF87a", b"GIF89a"), "onnx": (b"\x08",)}


def check_output(path: str | Path, option: str, kind: str, inputs: tuple[Path, ...] = ()) -> Path:
    """Check, before any work, that a command may write its output ``path``.

    Refused: an output that is one of the command's ``inputs`` (by any name: links included) or a
    file of a run directory (``config.yml``, ``model.zip``, ``returns.csv``, checkpoints,
    TensorBoard logs, ...); an existing path that is not a regular file (a folder, ``/dev/full``)
    or not an output of the same ``kind`` (only an earlier JSON, GIF or ONNX is replaced, atomically);
    a folder that does not exist or cannot be written; a name longer than :data:`MAX_NAME_BYTES`;
    a GIF or ONNX path without its extension.

    :param path: the output path
    :param option: the option that named it, for messages (``--out``)
    :param kind: ``"json"``, ``"gif"`` or ``"onnx"``
    :param inputs: the files the command reads
    :return: the path
    :raises ConfigError: one line naming the option, the path and the reason
    """
    target = Path(path)
    where = f"{option} {path}"
    if kind in ("gif", "onnx") and target.suffix.lower() != f".{kind}":
        raise ConfigError(f"{where}: expected a .{kind} file name")
    too_long = [part for part in target.parts if len(part.encode()) > MAX_NAME_BYTES]
    if too_long:
        raise ConfigError(f"{where}: a name of {len(too_long[0].encode())} bytes, more than {MAX_NAME_BYTES}")
    folder = target.absolute().parent
    if not folder.is_dir():
        raise ConfigError(f"{where}: the folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ConfigError(f"{where}: the folder {folder} cannot be written")
    for source in inputs:
        if _same_file(target, Path(source)):
            raise ConfigError(f"{where}: that is the command's own input {source}; choose another path")
    run_file = _run_file(target)
    if run_file is not None:
        raise ConfigError(f"{where}: {run_file}; choose another path")
    if target.exists() or target.is_symlink():
        if not target.is_file() or target.is_symlink():
            raise ConfigError(f"{where}: exists and is not a regular file")
        with target.open("rb") as file:
            head = file.read(8).lstrip()
        if target.stat().st_size and not head.startswith(OUTPUT_SIGNATURES[kind]):
            raise ConfigError(f"{where}: exists and is not a {kind} output of this tool: it is not replaced")
    return target


def _same_file(a: Path, b: Path) -> bool:
    """``a`` and ``b`` are one file (one path resolved, or one inode)."""
    if a.absolute().resolve() == b.absolute().resolve():
        return True
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def _run_file(path: Path) -> str | None:
    """Why ``path`` is a file of a run directory that no output may replace (``None``: it is not)."""
    resolved = path.absolute().resolve()
    for folder in (resolved.parent, *resolved.parent.parents):
        if (folder / "config.yml").is_file():
            inside = resolved.relative_to(folder).parts
            if inside[0] in ("checkpoints", "tb") or (len(inside) == 1 and inside[0] in RUN_FILES):
                return f"a file of the run {folder} ({'/'.join(inside)})"
            return None
    return None


# ---------------------------------------------------------------------- config.yml
def _run_payload(config: RunConfig, seed: int) -> dict[str, Any]:
    """The content of a run's ``config.yml``."""
    return {
        "task": config.task,
        "algo": config.algo,
        "seed": seed,
        "env_kwargs": config.env_kwargs,
        "config": config.to_yaml_dict(),
    }


def write_config(run_dir: Path, config: RunConfig, seed: int) -> None:
    """Write the run's ``config.yml`` (atomically).

    :param run_dir: the run directory
    :param config: the run's config
    :param seed: the run's seed
    """
    write_text(run_dir / "config.yml", yaml.safe_dump(_run_payload(config, seed), sort_keys=False))


def _flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}`` (empty mappings stay values)."""
    if not (isinstance(tree, dict) and tree):
        return {prefix[:-1]: tree}
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        flat.update(_flatten(value, f"{prefix}{key}."))
    return flat


def check_resumed_config(run_dir: Path, config: RunConfig, seed: int) -> None:
    """Refuse to resume a run with a config other than its own, but for the budget (``n_timesteps``).

    :param run_dir: the run directory, with its ``config.yml``
    :param config: the config of the resumed run
    :param seed: its seed
    :raises ConfigError: ``config.yml`` is missing or malformed, or differs (the message names the keys)
    """
    path = run_dir / "config.yml"
    section = f"config.{config.env_id}.{config.algo}."
    stored = _flatten(read_yaml(path))
    wanted = _flatten(yaml.safe_load(yaml.safe_dump(_run_payload(config, seed))))  # as it would be stored
    missing = object()
    differ = sorted(
        {
            key.removeprefix(section)
            for key in stored.keys() | wanted.keys()
            if key != section + "n_timesteps" and stored.get(key, missing) != wanted.get(key, missing)
        }
    )
    if differ:
        raise ConfigError(
            f"{path}: the resumed config differs from the run's in {', '.join(differ)} (only "
            "n_timesteps may change): resume with the run's config or train in a new directory"
        )


# ---------------------------------------------------------------------- checkpoints
def read_manifest(directory: Path) -> dict[str, str]:
    """The ``checkpoint name -> sha256`` manifest of a checkpoint directory.

    :param directory: the checkpoint directory
    :return: the manifest; empty if there is none
    :raises ConfigError: a manifest that is not a JSON mapping of names to digests
    """
    path = directory / MANIFEST
    if not path.is_file():
        return {}
    with config_errors(path, "not a checkpoint manifest"):
        manifest = json.loads(path.read_text())
        if not (isinstance(manifest, dict) and all(isinstance(v, str) for v in manifest.values())):
            raise ValueError("expected a mapping of names to digests")
    return manifest


# ---------------------------------------------------------------------- model zips
def model_identity(config: RunConfig, observation_size: int) -> dict[str, Any]:
    """What a run's model is: the task, method, policy and env arguments it trained with, and the
    length of its observation rows (JSON values: the form in which it is stored and compared)."""
    identity = {
        "task": config.task,
        "algo": config.algo,
        "policy": config.policy,
        "env_kwargs": config.env_kwargs,
        "observation_size": int(observation_size),
    }
    return json.loads(json.dumps(identity))


def save_model(model: Any, path: Path, identity: dict[str, Any] | None) -> None:
    """``model.save(path)``, plus the zip member :data:`IDENTITY_MEMBER` holding ``identity``."""
    model.save(path)
    if identity is not None:
        with zipfile.ZipFile(path, "a") as archive:
            archive.writestr(IDENTITY_MEMBER, json.dumps(identity, sort_keys=True))


def read_identity(path: Path) -> dict[str, Any] | None:
    """The identity a model zip records (``None``: a zip saved without one, e.g. by ``model.save``).

    :raises ConfigError: an identity member that is too large or not a JSON mapping
    """
    with config_errors(path, "not a readable zip file"), zipfile.ZipFile(path) as archive:
        if IDENTITY_MEMBER not in archive.namelist():
            return None
        info = archive.getinfo(IDENTITY_MEMBER)
        if info.file_size > MAX_IDENTITY_BYTES:
            raise ConfigError(f"{path}: {IDENTITY_MEMBER} declares {info.file_size:,} bytes")
        identity = json.loads(archive.read(info))
    if not isinstance(identity, dict):
        raise ConfigError(f"{path}: {IDENTITY_MEMBER} is not a mapping")
    return identity


def replay_path(checkpoint: Path) -> Path:
    """The replay buffer saved beside the checkpoint ``ckpt_<steps>.zip``: ``ckpt_<steps>.replay.npz``."""
    return checkpoint.with_name(checkpoint.stem + REPLAY_SUFFIX)


def save_replay_buffer(buffer: Any, path: Path) -> None:
    """Write the filled steps of SB3's ``ReplayBuffer`` (:data:`REPLAY_ARRAYS`), ``pos`` and ``full``
    to ``path`` as an uncompressed ``.npz`` (plain arrays: read back without unpickling)."""
    filled = buffer.buffer_size if buffer.full else buffer.pos
    arrays = {name: getattr(buffer, name)[:filled] for name in REPLAY_ARRAYS}
    with path.open("wb") as file:
        np.savez(file, pos=np.int64(buffer.pos), full=np.bool_(buffer.full), **arrays)


def save_checkpoint(model: Any, directory: Path, identity: dict[str, Any] | None = None) -> Path:
    """Save ``directory/ckpt_<num_timesteps>.zip`` atomically and record its sha256 in the manifest.

    The manifest is written before the checkpoint takes its name, so every checkpoint under its
    real name is in it. A checkpoint of the same step counter in the manifest is this same update
    boundary, and is kept. An off-policy model's replay buffer is saved first, beside it
    (:func:`replay_path`, in the manifest too), and the older checkpoints' buffers are removed
    once the checkpoint has its name: only the newest checkpoint keeps its buffer.

    :param model: the model, at an update boundary
    :param directory: the checkpoint directory (created if missing)
    :param identity: what the model is (:func:`model_identity`), recorded in the zip
    :return: the checkpoint's path
    """
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"ckpt_{model.num_timesteps}.zip"
    manifest = read_manifest(directory)
    if path.is_file() and manifest.get(path.name) == sha256(path):
        return path

    def record(name: str) -> Any:
        def write(tmp: Path) -> None:
            manifest[name] = sha256(tmp)
            write_text(directory / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True))

        return write

    buffer = getattr(model, "replay_buffer", None)
    if buffer is not None:
        replay = replay_path(path)
        atomic_write(replay, lambda tmp: save_replay_buffer(buffer, tmp), before_rename=record(replay.name))
    atomic_write(path, lambda tmp: save_model(model, tmp, identity), before_rename=record(path.name))
    if buffer is not None:
        _remove_older_replay_buffers(directory, model.num_timesteps, manifest)
    return path


def _remove_older_replay_buffers(directory: Path, steps: int, manifest: dict[str, str]) -> None:
    """Delete the replay buffers of checkpoints older than ``steps`` (and their manifest entries)."""
    older = [
        p
        for p in directory.glob(f"ckpt_*{REPLAY_SUFFIX}")
        if (m := REPLAY_PATTERN.search(p.name)) and int(m.group(1)) < steps
    ]
    for old in older:
        old.unlink(missing_ok=True)
        manifest.pop(old.name, None)
    if older:
        write_text(directory / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True))


def checkpoints(directory: Path) -> list[tuple[int, Path]]:
    """``(agent_steps, path)`` of every checkpoint in ``directory``, newest first."""
    found = [(int(m.group(1)), p) for p in directory.glob("ckpt_*.zip") if (m := CHECKPOINT_PATTERN.search(p.name))]
    return sorted(found, reverse=True)


def latest_checkpoint(directory: Path) -> Path | None:
    """The checkpoint of ``directory`` with the largest step counter, or ``None``."""
    found = checkpoints(directory)
    return found[0][1] if found else None

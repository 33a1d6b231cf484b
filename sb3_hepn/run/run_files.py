"""The files of a run directory: atomic writes, the lock, ``config.yml``, checkpoints and their manifest.

- ``config.yml``: the resolved config (task, algo, seed, env_kwargs and the config section);
- ``checkpoints/ckpt_<agent_steps>.zip``: checkpoints at update boundaries, and
  ``checkpoints/manifest.json``: the sha256 of every checkpoint this run wrote;
- ``.lock``: locked (``fcntl.flock``) by the training that uses the directory, holding its pid.

Every file is written to a temporary name, fsynced and renamed, so a crash never leaves one
half-written.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import re
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import yaml

from sb3_hepn.run.config import ConfigError, RunConfig, read_yaml

CHECKPOINT_PATTERN = re.compile(r"ckpt_(\d+)\.zip$")
#: the checkpoints' sha256 digests, in the checkpoint directory
MANIFEST = "manifest.json"
#: the lock file of a run directory
LOCK_FILE = ".lock"
#: name prefix of the temporary files of atomic writes
TMP_PREFIX = ".tmp_"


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


def atomic_write(path: Path, write: Callable[[Path], Any], before_rename: Callable[[Path], Any] | None = None) -> Path:
    """Write ``path`` with ``write(tmp)`` on a temporary file beside it, fsync it, then rename it.

    :param path: the file to (re)place
    :param write: writes the temporary file it is given
    :param before_rename: called with the complete temporary file just before the rename
    :return: ``path``
    """
    tmp = path.with_name(f"{TMP_PREFIX}{os.getpid()}_{path.name}")
    try:
        write(tmp)
        with tmp.open("rb") as file:
            os.fsync(file.fileno())
        if before_rename is not None:
            before_rename(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _write_text(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (:func:`atomic_write`)."""
    return atomic_write(path, lambda tmp: tmp.write_text(text))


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
            raise FileExistsError(f"{run_dir}: another training (pid {holder}) is using this run directory") from None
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
    _write_text(run_dir / "config.yml", yaml.safe_dump(_run_payload(config, seed), sort_keys=False))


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


def save_checkpoint(model: Any, directory: Path) -> Path:
    """Save ``directory/ckpt_<num_timesteps>.zip`` atomically and record its sha256 in the manifest.

    The manifest is written before the checkpoint takes its name, so every checkpoint under its
    real name is in it. A checkpoint of the same step counter in the manifest is this same update
    boundary, and is kept.

    :param model: the model, at an update boundary
    :param directory: the checkpoint directory (created if missing)
    :return: the checkpoint's path
    """
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"ckpt_{model.num_timesteps}.zip"
    manifest = read_manifest(directory)
    if path.is_file() and manifest.get(path.name) == sha256(path):
        return path

    def record(tmp: Path) -> None:
        _write_text(directory / MANIFEST, json.dumps({**manifest, path.name: sha256(tmp)}, indent=1, sort_keys=True))

    return atomic_write(path, model.save, before_rename=record)


def checkpoints(directory: Path) -> list[tuple[int, Path]]:
    """``(agent_steps, path)`` of every checkpoint in ``directory``, newest first."""
    found = [(int(m.group(1)), p) for p in directory.glob("ckpt_*.zip") if (m := CHECKPOINT_PATTERN.search(p.name))]
    return sorted(found, reverse=True)


def latest_checkpoint(directory: Path) -> Path | None:
    """The checkpoint of ``directory`` with the largest step counter, or ``None``."""
    found = checkpoints(directory)
    return found[0][1] if found else None

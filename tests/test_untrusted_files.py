"""Untrusted model zips, run configs and checkpoints: seeded mutations of a real tiny run, each ending
in one ConfigError line (exit status 2 from the CLI) or a correct model, quickly, with no payload run."""

from __future__ import annotations

import base64
import io
import json
import pickle
import resource
import shutil
import struct
import time
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
import yaml

from sb3_hepn import HEPNPPO
from sb3_hepn.deploy.onnx_export import env_observations
from sb3_hepn.run.cli import main
from sb3_hepn.run.config import ConfigError
from sb3_hepn.run.models import build_model, load_model, load_trusted_zip, resume_model, set_parameters_safely
from sb3_hepn.run.run_files import MANIFEST, read_manifest
from tests.test_cli import _cli, _config
from tests.test_run_directory import ROLLOUT, _copy, _run_config, _state, _train

#: seconds one malformed file may take to be refused (the slowest well-formed load takes ~0.1 s)
QUICK = 2.0


class _Payload:
    """Pickles to code that creates ``marker`` when unpickled: a stand-in for any attack."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, ...]:
        return open, (str(self.marker), "w")


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny trained run (one update: both optimizers have state)."""
    return _train(tmp_path_factory.mktemp("runs"), config=_run_config(n_timesteps=ROLLOUT))


@pytest.fixture(scope="module")
def members(run: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(run / "model.zip") as archive:
        return {name: archive.read(name) for name in archive.namelist()}


@pytest.fixture(scope="module")
def observations(run: Path) -> th.Tensor:
    config = yaml.safe_load((run / "config.yml").read_text())
    return th.as_tensor(env_observations("rendezvous", config["env_kwargs"], n=12))


@pytest.fixture
def marker(tmp_path: Path) -> Path:
    path = tmp_path / "payload_ran"
    yield path
    assert not path.exists(), "a payload ran"


def _zip(
    members: list[tuple[str, bytes]] | dict[str, bytes],
    declared: dict[str, int] | None = None,
    deflated: set[str] = frozenset(),
) -> bytes:
    """A zip written by hand, so that it can lie: ``declared`` sizes instead of the real ones,
    ``deflated`` members given as raw deflate streams (of ``declared`` bytes), any name, twice."""
    items = list(members.items()) if isinstance(members, dict) else members
    local, central = io.BytesIO(), io.BytesIO()
    for name, data in items:
        size = (declared or {}).get(name, len(data))
        crc = _zeros_crc(size) if name in deflated else zlib.crc32(data)
        method, encoded, offset = (8 if name in deflated else 0), name.encode(), local.tell()
        local.write(
            struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, method, 0, 0, crc, len(data), size, len(encoded), 0)
            + encoded
            + data
        )
        central.write(
            struct.pack(
                "<IHHHHHHIIIHHHHHII",
                0x02014B50,
                20,
                20,
                0,
                method,
                0,
                0,
                crc,
                len(data),
                size,
                len(encoded),
                0,
                0,
                0,
                0,
                0,
                offset,
            )
            + encoded
        )
    directory = central.getvalue()
    end = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(items), len(items), len(directory), local.tell(), 0)
    return local.getvalue() + directory + end


_CRCS: dict[int, int] = {}


def _zeros_crc(size: int) -> int:
    if size not in _CRCS:
        crc, block = 0, bytes(1 << 20)
        for start in range(0, size, len(block)):
            crc = zlib.crc32(block[: size - start], crc)
        _CRCS[size] = crc
    return _CRCS[size]


def _deflated_zeros(size: int) -> bytes:
    """A raw deflate stream of ``size`` (a multiple of 1 MiB) zero bytes, built from one repeated block."""
    compressor = zlib.compressobj(9, zlib.DEFLATED, -15)
    block = compressor.compress(bytes(1 << 20)) + compressor.flush(zlib.Z_FULL_FLUSH)
    return block * (size >> 20) + compressor.flush()


def _torch_file(obj: Any) -> bytes:
    buffer = io.BytesIO()
    th.save(obj, buffer)
    return buffer.getvalue()


def _with_inner(pth: bytes, name: str, data: bytes) -> bytes:
    """A torch file with its member ending in ``name`` replaced by ``data``."""
    inner = zipfile.ZipFile(io.BytesIO(pth))
    return _zip([(n, data if n.endswith(name) else inner.read(n)) for n in inner.namelist()])


def _check_error(exc: ConfigError, path: Path) -> None:
    message = str(exc)
    assert "\n" not in message and str(path) in message and len(message) < 600, message


def _outcome(load: Callable[[], Any], path: Path, observations: th.Tensor) -> str:
    """``"refused"`` (one ConfigError line naming the file) or ``"loaded"`` (finite actions), quickly."""
    start = time.perf_counter()
    try:
        model = load()
    except ConfigError as exc:
        _check_error(exc, path)
        outcome = "refused"
    else:
        model = model[0] if isinstance(model, tuple) else model
        with th.no_grad():
            assert th.isfinite(model.policy.actor(observations)).all()
        outcome = "loaded"
    assert time.perf_counter() - start < QUICK
    return outcome


class _Mutations:
    """Seeded malformed versions of a real model zip, by category."""

    HOSTILE = [
        "../..",
        "../../policy.pth",
        "/etc/passwd",
        "policy.pth/",
        "policy.pth/../data",
        "Policy.pth",
        "policy.pth ",
        "policy.pth\x00x",
        "data/../policy.pth",
        "..\\..\\x.pth",
        "policy",
        "policy.pt",
        "__class__.pth",
        "env.pth",
        "policy.optimizer.pth.bak",
        "é.pth",
        ".pth",
    ]

    def __init__(self, members: dict[str, bytes], marker: Path, seed: int) -> None:
        self.members, self.marker, self.rng = members, marker, np.random.default_rng(seed)
        self.original = _zip(members)

    # each returns the zip and whether safe loading must refuse it (``None``: either)
    def truncated(self) -> tuple[bytes, bool]:
        return self.original[: self.rng.integers(0, len(self.original))], True

    def flipped(self) -> tuple[bytes, bool | None]:
        data = bytearray(self.original)
        for offset in self.rng.integers(0, len(data), self.rng.integers(1, 9)):
            data[offset] ^= int(self.rng.integers(1, 256))
        return bytes(data), None  # a flip in a field nobody reads is harmless

    def renamed(self) -> tuple[bytes, bool]:
        items = list(self.members.items())
        k = self.rng.integers(len(items))
        name = str(self.rng.choice(self.HOSTILE))
        items[k], old = (name, items[k][1]), items[k][0]
        return _zip(items), zipfile.ZipInfo(name).filename != old  # zipfile reads names up to a NUL

    def extra(self) -> tuple[bytes, bool]:
        items = list(self.members.items())
        name = str(self.rng.choice([*self.HOSTILE, *self.members]))  # an existing name: a duplicate
        content = pickle.dumps(_Payload(self.marker)) if self.rng.random() < 0.5 else self.rng.bytes(64)
        items.insert(int(self.rng.integers(len(items) + 1)), (name, content))
        return _zip(items), True

    def removed(self) -> tuple[bytes, bool]:
        names = list(self.members)
        gone = set(self.rng.choice(names, self.rng.integers(1, len(names)), replace=False))
        kept = {n: d for n, d in self.members.items() if n not in gone}
        return _zip(kept), any(n.startswith("policy") for n in gone)

    def reshaped(self) -> tuple[bytes, bool]:
        """A tensor of another shape, dtype or name in one of the state dicts (safe mode refuses all)."""
        name = str(self.rng.choice(["policy.pth", "policy.optimizer.pth", "policy.critic_optimizer.pth"]))
        state = th.load(io.BytesIO(self.members[name]), weights_only=True)
        tensors = state if name == "policy.pth" else next(iter(state["state"].values()))
        key = str(self.rng.choice(list(tensors)))
        value = tensors[key]
        change = self.rng.integers(4)
        if change == 0:
            tensors[key] = th.zeros(*value.shape, 2) if value.dim() else th.zeros(3)
        elif change == 1:
            tensors[key] = value.to(th.float64) if value.is_floating_point() else value.float()
        elif change == 2:
            tensors[key + "_extra"] = value
        else:
            tensors[key] = value.reshape(-1)[:-1] if value.numel() > 1 else value.reshape(1, 1, 1)
        return _zip({**self.members, name: _torch_file(state)}), True

    def huge(self) -> tuple[bytes, bool]:
        """Members declaring sizes they do not have, or deflate bombs, or a record that declares more elements."""
        kind = self.rng.integers(3)
        name = str(self.rng.choice(list(self.members)))
        if kind == 0:  # a lying header
            size = int(self.rng.integers(len(self.members[name]) + 1, 2**32))
            return _zip(self.members, declared={name: size}), True
        if kind == 1:  # zeros deflated ~1000 times: up to 256 MiB declared in a few hundred KB
            size = int(self.rng.choice([8, 64, 256])) << 20
            return _zip({**self.members, name: _deflated_zeros(size)}, declared={name: size}, deflated={name}), True
        # the pickle of policy.pth declares a storage of 2**28 elements; its record holds a few
        pth = self.members["policy.pth"]
        pkl = zipfile.ZipFile(io.BytesIO(pth)).read("archive/data.pkl")
        numel = pkl.index(b"cpu") + 3  # the storage's numel follows its location, and its memo
        numel += {b"q": 2, b"r": 5, b"\x94": 1}.get(pkl[numel : numel + 1], 0)
        assert pkl[numel : numel + 1] in (b"K", b"M", b"J")
        width = {b"K": 2, b"M": 3, b"J": 5}[pkl[numel : numel + 1]]
        bigger = pkl[:numel] + b"J" + struct.pack("<i", 2**28) + pkl[numel + width :]
        return _zip({**self.members, "policy.pth": _with_inner(pth, "data.pkl", bigger)}), True

    def malicious(self) -> tuple[bytes, bool]:
        """Code in the tensors: a pickle as policy.pth, or as the pickle inside it."""
        payload = pickle.dumps(_Payload(self.marker), protocol=2)
        pth = payload if self.rng.random() < 0.5 else _with_inner(self.members["policy.pth"], "data.pkl", payload)
        return _zip({**self.members, "policy.pth": pth}), True

    CATEGORIES = ("truncated", "flipped", "renamed", "extra", "removed", "reshaped", "huge", "malicious")


@pytest.mark.parametrize("category", _Mutations.CATEGORIES)
def test_malformed_zips_are_refused_in_one_line_before_reading_tensors(
    run, members, observations, marker, tmp_path, category
):
    mutations = _Mutations(members, marker, seed=_Mutations.CATEGORIES.index(category))
    model = build_model(_run_config(n_timesteps=ROLLOUT), seed=0)
    set_parameters_safely(model, run / "model.zip")
    original = [t.clone() for t in _state(model)]
    path = tmp_path / "model.zip"
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    outcomes = {"refused": 0, "loaded": 0}
    n_cases = 40 if category == "reshaped" else 150
    for _ in range(n_cases):
        data, must_refuse = getattr(mutations, category)()
        path.write_bytes(data)
        safe = _outcome(lambda: set_parameters_safely(model, path) or model, path, observations)
        # nothing changes on a refusal; what loads is the original (every member matched its CRC)
        assert all(th.equal(a, b) for a, b in zip(_state(model), original, strict=True))
        plain = _outcome(lambda: load_trusted_zip(path, HEPNPPO, device="cpu"), path, observations)
        if must_refuse is not None:
            assert safe == ("refused" if must_refuse else "loaded"), category
        if must_refuse:  # SB3's own load casts other dtypes and does not check optimizer states
            assert plain == "refused" or category == "reshaped", category
        outcomes[safe] += 1
    assert outcomes["refused"] > 0
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss < 300 * 1024  # KiB: no huge reads


def test_a_2_gib_tensor_declared_in_a_2_mb_zip_is_refused_at_once(run, members, observations, tmp_path):
    size = 2 << 30
    bomb = _deflated_zeros(size)
    data = _zip({**members, "policy.pth": bomb}, declared={"policy.pth": size}, deflated={"policy.pth"})
    assert len(data) < 3 << 20
    path = tmp_path / "run" / "model.zip"
    path.parent.mkdir()
    path.write_bytes(data)
    shutil.copy(run / "config.yml", path.parent)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    for safe in (True, False):
        assert _outcome(lambda s=safe: load_model(path, safe=s), path, observations) == "refused"
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss < 100 * 1024


def test_safe_load_never_unpickles_data(run, members, observations, marker, tmp_path):
    data = json.loads(members["data"])
    data["policy_class"] = {
        ":type:": "<class 'type'>",
        ":serialized:": base64.b64encode(pickle.dumps(_Payload(marker))).decode(),
    }
    path = tmp_path / "run" / "model.zip"
    shutil.copytree(run, path.parent)
    path.write_bytes(_zip({**members, "data": json.dumps(data).encode()}))
    assert _outcome(lambda: load_model(path, safe=True), path, observations) == "loaded"
    assert main(["export", "--model", str(path), "--onnx", str(tmp_path / "a.onnx")]) == 0


# ---------------------------------------------------------------------- config.yml
TAGS = [
    "!!python/object/apply:builtins.open ['{marker}', 'w']",
    "!!python/name:os.system",
    "!!python/object/new:builtins.open ['{marker}', 'w']",
    "!!python/module:os",
    "!!binary aGVsbG8=",
    "!!set {{a: null}}",
    "!!timestamp 2001-12-14",
    "!!omap [a: 1]",
    "!!float nan",
    "!!float -.inf",
    "!!int 99999999999999999999",
    "!!str 7",
    "!custom 1",
    "*undefined",
    "&a [*a]",
    "!!null ''",
]
VALUES = [None, True, False, -1, 0, 10**30, -1e308, float("nan"), "x", "", [], {}, [1, 2], {"a": 1}, 0.5, "lin_x"]


def _leaves(tree: Any, path: tuple = ()) -> list[tuple]:
    if isinstance(tree, dict) and tree:
        return [leaf for key, value in tree.items() for leaf in _leaves(value, (*path, key))]
    return [path]


def _set(tree: dict, path: tuple, value: Any) -> None:
    for key in path[:-1]:
        tree = tree[key]
    tree[path[-1]] = value


def _malformed_config(text: str, rng: np.random.Generator, marker: Path) -> str:
    kind = rng.integers(5)
    tree = yaml.safe_load(text)
    leaf = _leaves(tree)[rng.integers(len(_leaves(tree)))]
    if kind == 0:  # a yaml tag at a random value
        _set(tree, leaf, "SENTINEL")
        tag = str(rng.choice(TAGS)).format(marker=marker)
        return yaml.safe_dump(tree).replace("SENTINEL", tag)
    if kind == 1:  # binary content
        data = bytearray(text.encode())
        at = int(rng.integers(len(data) + 1))
        data[at:at] = rng.bytes(int(rng.integers(1, 64)))
        return data.decode("latin-1") if rng.random() < 0.5 else rng.bytes(200).decode("latin-1")
    if kind == 2:  # a missing key
        _set(tree, leaf[:-1] or leaf, None) if rng.random() < 0.2 else None
        parent = tree
        for key in leaf[:-1][: rng.integers(len(leaf))]:
            parent = parent[key]
        if isinstance(parent, dict) and parent:
            del parent[list(parent)[rng.integers(len(parent))]]
        return yaml.safe_dump(tree)
    if kind == 3:  # a value of another type or range
        _set(tree, leaf, VALUES[rng.integers(len(VALUES))])
        return yaml.safe_dump(tree)
    return text[: rng.integers(len(text))]  # truncated


def test_malformed_run_configs_are_one_line_config_errors(run, observations, marker, tmp_path):
    rng = np.random.default_rng(10)
    case = tmp_path / "run"
    shutil.copytree(run, case)
    text = (run / "config.yml").read_text()
    seen = {"refused": 0, "loaded": 0}
    for _ in range(160):
        (case / "config.yml").write_bytes(_malformed_config(text, rng, marker).encode("latin-1", "replace"))
        for safe in (True, False):
            start = time.perf_counter()
            try:
                model, _ = load_model(case / "model.zip", safe=safe)
            except ConfigError as exc:
                assert "\n" not in str(exc) and str(case) in str(exc), str(exc)
                seen["refused"] += 1
            else:
                with th.no_grad():
                    assert th.isfinite(model.policy.actor(observations)).all()
                seen["loaded"] += 1
            assert time.perf_counter() - start < QUICK
    assert seen["refused"] > 100 and seen["loaded"] > 10, seen


def test_a_section_that_would_build_another_env_is_refused_by_the_safe_loader(run, tmp_path):
    """The zip's identity names the run's ``env_kwargs``; a section whose own ``env_kwargs`` differ
    (removed, another team size or range, one more key) would rebuild the model for another env:
    the safe loader refuses it in one line, whatever the difference, and loads the run unchanged."""
    rng = np.random.default_rng(4)
    case = tmp_path / "run"
    shutil.copytree(run, case)
    tree = yaml.safe_load((run / "config.yml").read_text())
    for _ in range(12):
        changed = yaml.safe_load(yaml.safe_dump(tree))
        section = changed["config"]["rendezvous_v0"]["hepn"]
        kind = rng.integers(3)
        if kind == 0:
            del section["env_kwargs"]
        elif kind == 1:
            section["env_kwargs"]["n_agents"] = int(rng.integers(4, 9))
        else:
            section["env_kwargs"]["visual_range"] = float(rng.uniform(0.5, 3.0))
        (case / "config.yml").write_text(yaml.safe_dump(changed))
        with pytest.raises(ConfigError, match="section's env_kwargs .* are not the run's env_kwargs") as info:
            load_model(case / "model.zip", safe=True)
        assert "\n" not in str(info.value) and str(case) in str(info.value)
    (case / "config.yml").write_text(yaml.safe_dump(tree))
    model, _ = load_model(case / "model.zip", safe=True)
    assert model.observation_space.shape == load_model(run / "model.zip", safe=True)[0].observation_space.shape


# ---------------------------------------------------------------------- the CLI
def test_the_cli_refuses_malformed_files_with_exit_2_and_one_line(run, members, marker, tmp_path, capsys):
    mutations = _Mutations(members, marker, seed=99)
    case = tmp_path / "run"
    shutil.copytree(run, case)
    model = case / "model.zip"
    for i in range(24):
        category = _Mutations.CATEGORIES[i % len(_Mutations.CATEGORIES)]
        data, must_refuse = getattr(mutations, category)()
        if not must_refuse:
            continue
        model.write_bytes(data)
        command = [
            ["eval", "--model", str(model), "--episodes", "1", "--safe"],
            ["export", "--model", str(model), "--onnx", str(tmp_path / "a.onnx")],
        ][i % 2]
        assert main(command) == 2, category
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1 and str(model) in err, err
    model.write_bytes(members["data"])  # not a zip
    result = _cli("eval", "--model", str(model), "--episodes", "1")
    assert result.returncode == 2 and "Traceback" not in result.stderr and "not a readable zip" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


# ---------------------------------------------------------------------- checkpoints of this run only
def _foreign(run: Path, members: dict[str, bytes], marker: Path, rng: np.random.Generator) -> str:
    """Tamper with the newest checkpoint or the manifest; say how."""
    ckpt = run / "checkpoints" / f"ckpt_{ROLLOUT}.zip"
    manifest = run / "checkpoints" / MANIFEST
    kind = ["payload", "other model", "unlisted", "other digest", "no manifest"][rng.integers(5)]
    if kind == "payload":  # a valid zip whose data would run code when unpickled
        data = json.loads(members["data"])
        data["n_steps"] = {
            ":type:": "<class 'int'>",
            ":serialized:": base64.b64encode(pickle.dumps(_Payload(marker))).decode(),
        }
        ckpt.write_bytes(_zip({**members, "data": json.dumps(data).encode()}))
    elif kind == "other model":
        ckpt.write_bytes(_zip(members))
    elif kind == "unlisted":
        manifest.write_text(json.dumps({}))
    elif kind == "other digest":
        manifest.write_text(json.dumps({ckpt.name: f"{int(rng.integers(2**62)):064x}"}))
    else:
        manifest.unlink()
    return kind


def test_resume_unpickles_only_checkpoints_this_run_wrote(run, members, marker, tmp_path, capsys):
    rng = np.random.default_rng(20)
    config = _run_config(n_timesteps=2 * ROLLOUT)
    for case in range(30):
        copy = _copy(run, tmp_path / str(case))
        kind = _foreign(copy, members, marker, rng)
        with pytest.raises(ConfigError, match="not a checkpoint this run wrote") as info:
            resume_model(copy / "checkpoints", config, seed=0)
        _check_error(info.value, copy / "checkpoints")
        assert "sha256" in str(info.value), kind
    args = [
        "train",
        "--task",
        "rendezvous",
        "--config",
        str(_config(tmp_path, n_timesteps=2 * ROLLOUT)),
        "--runs",
        str(tmp_path / "0" / "runs"),
        "--resume",
    ]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "refusing to unpickle" in err, err


def test_a_malformed_manifest_is_one_line(run, tmp_path):
    copy = _copy(run, tmp_path)
    for text in ("{", "[1, 2]", '{"ckpt_192.zip": 3}', "\x00\xff"):
        (copy / "checkpoints" / MANIFEST).write_text(text, encoding="latin-1")
        with pytest.raises(ConfigError, match="not a checkpoint manifest") as info:
            read_manifest(copy / "checkpoints")
        _check_error(info.value, copy / "checkpoints" / MANIFEST)


def test_from_model_safe_and_plain_refuse_the_same_malformed_zip(run, members, tmp_path):
    from sb3_hepn.deploy.controller import Controller

    path = tmp_path / "run" / "model.zip"
    shutil.copytree(run, path.parent)
    path.write_bytes(_zip({n: d for n, d in members.items() if n != "policy.pth"}))
    for safe in (True, False):
        with pytest.raises(ConfigError, match="missing member 'policy.pth'"):
            Controller.from_model(path, safe=safe)

"""ONNX export of the actor (sb3_hepn.deploy.onnx_export): onnxruntime reproduces torch."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_hepn.deploy.onnx_export import check_onnx, env_observations, export_actor_onnx
from sb3_hepn.ppo import HEPNPPO
from tests.deploy_helpers import ENV_KWARGS, POLICY_KWARGS, _model, _perturb, _save, _session, _torch_mean


@pytest.mark.parametrize("task", sorted(ENV_KWARGS))
@pytest.mark.parametrize("policy", sorted(POLICY_KWARGS))
def test_onnx_actor_matches_torch_on_real_rows_with_dynamic_batch(policy, task, tmp_path):
    model = _model(policy, task)
    layout = model.policy.layout.actor
    path = export_actor_onnx(model, tmp_path / "actor.onnx")
    assert path.is_file()
    rows = env_observations(task, ENV_KWARGS[task], n=74, seed=3)
    present = rows[:, 4:].reshape(len(rows), layout.n_slots, layout.slot_dim)[..., 0]
    assert (present == 0).any() and (present == 1).any()  # absent and present neighbours
    assert (present == 0).all(axis=1).any() or task == "resource_collection"  # some agents see nobody

    err = check_onnx(path, model, observations=rows, atol=1e-5)
    assert err <= 1e-5

    session = _session(path)
    assert [i.name for i in session.get_inputs()] == ["observation"]
    assert [o.name for o in session.get_outputs()] == ["action"]
    assert session.get_inputs()[0].shape[1] == layout.size
    for batch in (1, 37):
        got = session.run(["action"], {"observation": rows[:batch]})[0]
        want = _torch_mean(model, rows[:batch])
        assert got.shape == (batch, 2) and got.dtype == np.float32
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)
    assert np.std(want) > 1e-2  # the comparison is not between near-zero outputs


def test_check_onnx_detects_a_different_actor_and_uses_synthetic_rows(tmp_path):
    model = _model("HEPNPolicy", "rendezvous")
    path = export_actor_onnx(model.policy, tmp_path / "actor.onnx")
    assert check_onnx(path, model.policy) <= 1e-5  # synthetic rows of the layout
    assert check_onnx(path, model.policy, task="rendezvous", env_kwargs=ENV_KWARGS["rendezvous"]) <= 1e-5
    other = HEPNPPO.load(_save(model, tmp_path / "m.zip"), device="cpu")
    _perturb(other.policy.actor, 0.05, seed=7)
    with pytest.raises(AssertionError, match="differs from torch"):
        check_onnx(path, other, n=16)


def test_export_clip_flag_clamps_to_the_action_box(tmp_path):
    model = _model("MlpPolicy", "rendezvous")
    rows = env_observations("rendezvous", ENV_KWARGS["rendezvous"], n=40, seed=5)
    with th.no_grad():
        model.policy.actor[-1].weight.mul_(30.0)  # push means outside the box
    try:
        raw = _session(export_actor_onnx(model, tmp_path / "raw.onnx")).run(None, {"observation": rows})[0]
        clipped_path = export_actor_onnx(model, tmp_path / "clip.onnx", clip=True)
        clipped = _session(clipped_path).run(None, {"observation": rows})[0]
        assert np.abs(raw).max() > 1.0  # the raw mean leaves the box [-1, 1]^2 ...
        np.testing.assert_allclose(raw, _torch_mean(model, rows), atol=1e-4)
        np.testing.assert_allclose(clipped, np.clip(raw, -1.0, 1.0), atol=1e-6)  # ... the clipped one does not
        assert check_onnx(clipped_path, model, observations=rows, atol=1e-4) <= 1e-4
    finally:
        with th.no_grad():
            model.policy.actor[-1].weight.div_(30.0)


@pytest.mark.parametrize("missing", ["onnx", "onnxruntime"])
def test_export_without_the_export_extra_says_what_to_install(missing, tmp_path, monkeypatch, capsys):
    from pathlib import Path

    from sb3_hepn.deploy.onnx_export import onnx_session, optional_import
    from sb3_hepn.run.cli import main

    zip_path = tmp_path / "model.zip"
    zip_path.write_bytes((Path(__file__).parent / "data" / "v0.1.0" / "MlpPolicy.zip").read_bytes())
    monkeypatch.setitem(__import__("sys").modules, missing, None)  # as if not installed
    assert main(["export", "--model", str(zip_path), "--onnx", str(tmp_path / "actor.onnx")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and missing in err and "pip install '.[export]'" in err, err
    assert not (tmp_path / "actor.onnx").exists()
    # the library says the same, naming the extra of its use (the robot side: deploy)
    with pytest.raises(ModuleNotFoundError, match=r"sb3-hepn\[export\]"):
        optional_import(missing, "export")
    if missing == "onnxruntime":
        with pytest.raises(ModuleNotFoundError, match=r"'\.\[deploy\]'"):
            onnx_session(tmp_path / "actor.onnx")
    # a module missing *inside* an installed package is not disguised as a missing extra
    with pytest.raises(ModuleNotFoundError, match="no_such_module"):
        optional_import("no_such_module.inner", "export")

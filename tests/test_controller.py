"""The robot Controller (sb3_hepn.deploy.controller): commands from states, ONNX or torch, headings, configs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch as th
import yaml

from envs import make_parallel_env
from sb3_hepn import make_vec_env
from sb3_hepn.deploy.controller import Controller
from sb3_hepn.deploy.onnx_export import export_actor_onnx
from sb3_hepn.ppo import HEPNPPO
from tests.deploy_helpers import ENV_KWARGS, _model, _predict_on_env, _save, _state, _torch_mean


@pytest.mark.parametrize("task", sorted(ENV_KWARGS))
def test_controller_act_equals_predict_on_the_env_of_the_same_state(task):
    model = _model("HEPNPolicy", task)
    ctrl = Controller(model, make_parallel_env(task, **ENV_KWARGS[task]))
    for seed in (0, 1):
        state = _state(task, seed)
        cmd = ctrl.act(**state)
        assert cmd.shape == (ENV_KWARGS[task]["n_agents"], 2) and cmd.dtype == np.float32
        np.testing.assert_allclose(cmd, _predict_on_env(model, task, state), rtol=0, atol=1e-6)
        assert np.abs(cmd).max() > 1e-2


def test_controller_clips_to_the_action_box():
    env_kwargs = dict(ENV_KWARGS["rendezvous"], v_max=(0.5, 0.2))
    venv = make_vec_env("rendezvous", 1, env_kwargs)
    mlp = HEPNPPO("MlpPolicy", venv, policy_kwargs=dict(layout=venv.layout, net_arch=[16]), n_steps=8, seed=0)
    with th.no_grad():
        mlp.policy.actor[-1].weight.normal_(0.0, 3.0)
    ctrl = Controller(mlp.policy, make_parallel_env("rendezvous", **env_kwargs))
    state = _state("rendezvous", 2)
    cmd = ctrl.act(**state)
    raw = _torch_mean(mlp, ctrl.observations(**state))
    assert np.abs(raw[:, 0]).max() > 0.5 and np.abs(raw[:, 1]).max() > 0.2
    np.testing.assert_allclose(cmd, np.clip(raw, [-0.5, -0.2], [0.5, 0.2]), atol=1e-6)


def test_controller_rejects_bad_states_and_mismatched_envs():
    ctrl = Controller(_model("HEPNPolicy", "rendezvous"), make_parallel_env("rendezvous", **ENV_KWARGS["rendezvous"]))
    state = _state("rendezvous", 0)
    with pytest.raises(ValueError, match="agent_positions"):
        ctrl.act(state["agent_positions"][:3], state["agent_velocities"])
    with pytest.raises(ValueError, match="agent_velocities"):
        ctrl.act(state["agent_positions"], state["agent_velocities"].ravel())
    with pytest.raises(ValueError, match="prey_position"):
        ctrl.act(**state, prey_position=np.zeros(2))
    rc = Controller(
        _model("HEPNPolicy", "resource_collection"),
        make_parallel_env("resource_collection", **ENV_KWARGS["resource_collection"]),
    )
    rc_state = _state("resource_collection", 0)
    rc_state.pop("pool_positions")
    with pytest.raises(ValueError, match="pool_positions"):
        rc.act(**rc_state)
    with pytest.raises(ValueError, match="layout"):
        Controller(_model("HEPNPolicy", "rendezvous"), make_parallel_env("rendezvous", n_agents=4))


def test_controller_remembers_headings_of_robots_that_stop():
    task = "rendezvous"
    model = _model("HEPNPolicy", task)
    ctrl = Controller(model, make_parallel_env(task, **ENV_KWARGS[task]))
    state = _state(task, 4)
    pos, vel = state["agent_positions"], state["agent_velocities"]
    vel[:2] = [[0.3, -0.4], [-1.0, 0.2]]  # everyone moves in the first call
    ctrl.act(pos, vel)
    first = vel / np.linalg.norm(vel, axis=-1, keepdims=True)
    np.testing.assert_allclose(ctrl.headings, first, atol=1e-12)

    stopped = np.zeros_like(vel)
    cmd = ctrl.act(pos, stopped)  # no headings given: the remembered ones
    np.testing.assert_allclose(ctrl.headings, first, atol=1e-12)
    expected = _predict_on_env(model, task, dict(agent_positions=pos, agent_velocities=stopped, agent_headings=first))
    np.testing.assert_allclose(cmd, expected, atol=1e-6)

    fresh = Controller(model, make_parallel_env(task, **ENV_KWARGS[task]))
    assert not np.allclose(fresh.act(pos, stopped), cmd, atol=1e-4)  # the memory matters
    np.testing.assert_allclose(fresh.headings, np.tile([1.0, 0.0], (len(pos), 1)))
    ctrl.reset_headings()
    np.testing.assert_allclose(ctrl.act(pos, stopped), fresh.act(pos, stopped), atol=1e-6)


@pytest.mark.parametrize("task", sorted(ENV_KWARGS))
def test_from_onnx_gives_the_commands_of_the_torch_controller(task, tmp_path):
    model = _model("HEPNPolicy", task)
    path = export_actor_onnx(model, tmp_path / "actor.onnx")
    torch_ctrl = Controller(model, make_parallel_env(task, **ENV_KWARGS[task]))
    onnx_ctrl = Controller.from_onnx(path, task, ENV_KWARGS[task])
    for seed in (0, 1):
        state = _state(task, seed)
        np.testing.assert_allclose(onnx_ctrl.act(**state), torch_ctrl.act(**state), rtol=0, atol=1e-5)
    np.testing.assert_allclose(onnx_ctrl.log_std, model.policy.log_std.detach().numpy())
    noisy = onnx_ctrl.act(**_state(task, 0), deterministic=False)
    assert noisy.shape == (ENV_KWARGS[task]["n_agents"], 2) and not np.allclose(noisy, onnx_ctrl.act(**_state(task, 0)))
    with pytest.raises(ValueError, match="env_kwargs"):
        Controller.from_onnx(path, task, dict(ENV_KWARGS[task], n_agents=2))


def test_from_onnx_runs_without_importing_torch(tmp_path):
    path = export_actor_onnx(_model("HEPNPolicy", "rendezvous"), tmp_path / "actor.onnx")
    code = (
        "import sys, numpy as np\n"
        "from sb3_hepn.deploy.controller import Controller\n"
        f"c = Controller.from_onnx({str(path)!r}, 'rendezvous', {ENV_KWARGS['rendezvous']!r})\n"
        "a = c.act(np.random.default_rng(0).uniform(-1, 1, (5, 2)), np.zeros((5, 2)))\n"
        "assert a.shape == (5, 2), a.shape\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert out.returncode == 0, out.stderr


def test_from_model_reads_config_yml_next_to_the_zip(tmp_path):
    task = "resource_collection"
    model = _model("HEPNPolicy", task)
    zip_path = _save(model, tmp_path / "run" / "model.zip")
    state = _state(task, 0)
    want = Controller(model, make_parallel_env(task, **ENV_KWARGS[task])).act(**state)
    with pytest.raises(ValueError, match="config.yml"):
        Controller.from_model(zip_path)
    np.testing.assert_allclose(Controller.from_model(zip_path, task, ENV_KWARGS[task]).act(**state), want, atol=1e-6)

    (zip_path.parent / "config.yml").write_text(yaml.safe_dump({"task": task, "env_kwargs": ENV_KWARGS[task]}))
    ctrl = Controller.from_model(zip_path)
    assert ctrl.env.n_agents == 3 and ctrl.env.n_obstacles == 1
    np.testing.assert_allclose(ctrl.act(**state), want, atol=1e-6)
    np.testing.assert_allclose(Controller.from_model(tmp_path / "run" / "model").act(**state), want, atol=1e-6)

    # the RL-Zoo form of RunConfig.to_yaml_dict is read as well
    zoo = {f"{task}_v0": {"hepn": {"n_timesteps": 8, "env_kwargs": ENV_KWARGS[task]}}}
    (zip_path.parent / "config.yml").write_text(yaml.safe_dump(zoo))
    np.testing.assert_allclose(Controller.from_model(zip_path).act(**state), want, atol=1e-6)

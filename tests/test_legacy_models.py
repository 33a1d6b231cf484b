"""Models saved by sb3-hepn 0.1.0 still load, act and train, and their experts label the same
(see tests/data/v0.1.0/README.md)."""

from pathlib import Path

import numpy as np
import pytest
import torch as th

from sb3_hepn import HEPNPPO, make_vec_env

DATA = Path(__file__).parent / "data" / "v0.1.0"
POLICIES = ("MlpPolicy", "ESPPolicy", "HEPNPolicy", "EGNNPolicy", "GNNPolicy")
ENV_KWARGS = dict(n_agents=3, n_pools=2, n_obstacles=1, max_cycles=16)


@pytest.mark.parametrize("name", POLICIES)
def test_old_zip_loads_acts_the_same_and_trains(name: str) -> None:
    expected = np.load(DATA / "expected.npz")
    venv = make_vec_env("resource_collection", 2, ENV_KWARGS, seed=1)
    model = HEPNPPO.load(DATA / f"{name}.zip", env=venv, device="cpu")
    obs = th.as_tensor(expected["observations"])
    with th.no_grad():
        actions = model.policy.get_distribution(obs).mode().numpy()
        values = model.policy.predict_values(obs).numpy()
    np.testing.assert_allclose(actions, expected[f"{name}_actions"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(values, expected[f"{name}_values"], rtol=0, atol=1e-5)
    assert model.policy.critic_optimizer.state, "the critic optimizer's state was not restored"
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    model.learn(8 * venv.num_envs, reset_num_timesteps=False)
    changed = [k for k, v in model.policy.state_dict().items() if not th.equal(v, before[k])]
    assert changed, "training after loading changed no parameter"


def test_old_zip_with_an_expert_loads_it_from_its_new_path_and_labels_the_same() -> None:
    """A model saved with an expert before the scripted policies moved to envs.scripted pickled
    ``sb3_hepn.experts.ObservationExpert``, ``sb3_hepn.experts.TaskConstants`` and
    ``envs.references.ReactiveAssignAndGo``: they load as the classes of envs.scripted and label
    the saved observations with the saved commands."""
    from envs.scripted import ObservationExpert, ReactiveAssignAndGo, TaskConstants

    expected = np.load(DATA / "expert" / "expected.npz")
    venv = make_vec_env("resource_collection", 2, ENV_KWARGS, seed=1)
    model = HEPNPPO.load(DATA / "expert" / "HEPNPolicy_expert.zip", env=venv, device="cpu")
    expert = model.expert
    assert type(expert) is ObservationExpert and expert.name == "smooth_assign_and_go"
    assert type(expert.constants) is TaskConstants and type(expert.policy) is ReactiveAssignAndGo
    assert expert.policy.gain == 3.0 and model.imitation_coef(1.0) > 0
    np.testing.assert_array_equal(expert(expected["observations"]), expected["commands"])

"""HEPNSAC: the policy's distribution and Q critics under O(2), the whole-team replay buffer and
its time-limit handling against SB3's, a short learn on Rendezvous and Pursuit, save/load."""

from __future__ import annotations

import json
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

from envs import make_parallel_env
from sb3_hepn import CentralisedCriticWrapper, make_vec_env
from sb3_hepn.common.symmetry import transform_observation
from sb3_hepn.sac import HEPNSAC, HEPNSACPolicy, TeamReplayBuffer
from sb3_hepn.sac.critics import ActionGraphQ, NormQ
from tests.helpers import scramble_coord_weights

SMALL = dict(hidden_dim=16, message_dim=8, n_clusters=2)
N_AGENTS = 4


def _rows(task: str, copies: int = 2, steps: int = 3, seed: int = 0, **env_kwargs):
    """A VecEnv and its observation rows after a few random steps (whole teams, in agent order)."""
    venv = make_vec_env(task, copies, dict(n_agents=N_AGENTS, **env_kwargs), seed=seed)
    rng = np.random.default_rng(seed)
    obs = venv.reset()
    for _ in range(steps):
        obs, *_ = venv.step(rng.uniform(-1, 1, (venv.num_envs, 2)).astype(np.float32))
    return venv, torch.as_tensor(obs)


def _model(venv, policy: str = "HEPNPolicy", **policy_kwargs) -> HEPNSAC:
    kwargs = {} if policy == "MlpPolicy" else SMALL
    return HEPNSAC(
        policy, venv, learning_starts=80, batch_size=16, seed=0, policy_kwargs=dict(**kwargs, **policy_kwargs)
    )


def _policy64(venv, policy: str = "HEPNPolicy", **policy_kwargs) -> HEPNSACPolicy:
    """A float64 policy with large coordinate updates (so that the EGN's vectors really move)."""
    policy_ = _model(venv, policy, **policy_kwargs).policy.double()
    scramble_coord_weights(policy_)
    return policy_


def _orthogonal(n: int, seed: int) -> torch.Tensor:
    """``(n, 2, 2)`` float64 random rotations; every second one composed with a reflection."""
    phi = torch.rand(n, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) * 2 * math.pi
    c, s = torch.cos(phi), torch.sin(phi)
    q = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)
    q[1::2, :, 1] = -q[1::2, :, 1]
    return q


def _disc(n: int, seed: int, radius: float = 0.95) -> torch.Tensor:
    """``(n, 2)`` float64 points uniform in the disc of ``radius``."""
    g = torch.Generator().manual_seed(seed)
    r = radius * torch.rand(n, 1, generator=g, dtype=torch.float64).sqrt()
    phi = torch.rand(n, 1, generator=g, dtype=torch.float64) * 2 * math.pi
    return torch.cat([r * torch.cos(phi), r * torch.sin(phi)], 1)


def _act(q: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    return torch.einsum("bij,bj->bi", q, a)


# ---------------------------------------------------------------------- the actor's distribution
@pytest.mark.parametrize("policy", ["HEPNPolicy", "EGNNPolicy"])
def test_log_prob_equivariant_on_random_rows(policy):
    """``log pi(Q a | Q s) = log pi(a | s)`` for a random orthogonal Q per row (rotations and
    reflections), float64; the deterministic action is equivariant too."""
    venv, obs = _rows("pursuit", visual_range=0.8)
    actor = _policy64(venv, policy).actor
    obs = obs.double()
    q, t = _orthogonal(len(obs), 1), torch.randn(len(obs), 2, dtype=torch.float64) * 3
    actions = _disc(len(obs), 2)
    obs2 = transform_observation(obs, venv.layout, q, t)
    with torch.no_grad():
        log_prob, log_prob2 = actor.log_prob(obs, actions), actor.log_prob(obs2, _act(q, actions))
        mode, mode2 = actor(obs, deterministic=True), actor(obs2, deterministic=True)
    assert log_prob.shape == (len(obs),) and torch.isfinite(log_prob).all()
    assert log_prob.std() > 0.1  # rows and actions differ: the check is not trivial
    torch.testing.assert_close(log_prob2, log_prob, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(mode2, _act(q, mode), rtol=1e-9, atol=1e-10)
    assert (mode.norm(dim=1) < 1).all() and mode.norm(dim=1).max() > 1e-3


def test_the_mlp_actor_is_not_equivariant():
    """The same check fails for the MLP baseline: it can fail."""
    venv, obs = _rows("pursuit", visual_range=0.8)
    actor = _policy64(venv, "MlpPolicy").actor
    obs, q = obs.double(), _orthogonal(len(obs), 1)
    actions = _disc(len(obs), 2)
    with torch.no_grad():
        gap = actor.log_prob(transform_observation(obs, venv.layout, q), _act(q, actions)) - actor.log_prob(
            obs, actions
        )
    assert gap.abs().max() > 1e-3


def test_log_prob_is_a_density_that_matches_the_samples():
    """For one real row: the policy's density integrates to 1 over the unit disc (change of
    variables), a histogram of its samples matches the density's mass per bin, and the
    log-probability of a fresh sample (from its pre-squash ``u``) equals that of the action alone."""
    venv, obs = _rows("rendezvous")
    actor = _policy64(venv).actor
    with torch.no_grad():
        actor.log_std.fill_(math.log(0.6))
        mean = actor.mean_actions_and_losses(obs.double()[:1])[0]
        mean = 0.7 * mean / mean.norm()  # an off-centre mean in the network's direction
        # the density on a polar midpoint grid of the unit disc
        n_r, n_phi = 400, 256
        r = (torch.arange(n_r, dtype=torch.float64) + 0.5) / n_r
        phi = (torch.arange(n_phi, dtype=torch.float64) + 0.5) / n_phi * 2 * math.pi
        rr, pp = torch.meshgrid(r, phi, indexing="ij")
        grid = torch.stack([rr * torch.cos(pp), rr * torch.sin(pp)], -1).reshape(-1, 2)
        mass = actor.distribution(mean).log_prob(grid).exp() * (rr.reshape(-1) / n_r) * (2 * math.pi / n_phi)
        assert abs(mass.sum().item() - 1.0) < 2e-3
        # a histogram of samples: 3 rings x 4 sectors
        torch.manual_seed(0)
        samples = actor.distribution(mean.expand(40_000, 2)).sample()
        assert (samples.norm(dim=1) < 1).all()

        def bins(points: torch.Tensor) -> torch.Tensor:
            ring = (points.norm(dim=1) * 3).floor().clamp(max=2)
            sector = ((torch.atan2(points[:, 1], points[:, 0]) + math.pi) / (math.pi / 2)).floor().clamp(max=3)
            return (ring * 4 + sector).long()

        expected = torch.zeros(12, dtype=torch.float64).index_add_(0, bins(grid), mass)
        observed = torch.bincount(bins(samples), minlength=12).double() / len(samples)
        assert expected.min() > 0.005 and expected.max() < 0.5
        torch.testing.assert_close(observed, expected, rtol=0, atol=0.012)
        # fresh samples: log-prob from u and from the action agree
        actions, log_prob = actor.action_log_prob(obs.double())
        torch.testing.assert_close(actor.log_prob(obs.double(), actions), log_prob, rtol=1e-7, atol=1e-7)


# ---------------------------------------------------------------------- the Q critics
@pytest.mark.parametrize(
    ("task", "policy", "q_form"),
    [
        ("pursuit", "HEPNPolicy", "graph"),
        ("rendezvous", "EGNNPolicy", "graph"),
        ("pursuit", "HEPNPolicy", "norm"),
    ],
)
def test_q_invariant_under_o2_on_state_and_actions(task, policy, q_form):
    """``Q(g s, g a) = Q(s, a)`` for every agent's Q, with one orthogonal g (and translation) per
    team acting on the team's rows and on all its actions, float64; both twins."""
    venv, obs = _rows(task, copies=3, visual_range=0.8)
    critic = _policy64(venv, policy, q_form=q_form).critic
    assert isinstance(critic.q_networks[0], ActionGraphQ if q_form == "graph" else NormQ)
    obs, teams = obs.double(), len(obs) // N_AGENTS
    q = _orthogonal(teams, 3).repeat_interleave(N_AGENTS, 0)
    t = (torch.randn(teams, 2, dtype=torch.float64) * 3).repeat_interleave(N_AGENTS, 0)
    actions = _disc(len(obs), 4)
    with torch.no_grad():
        values = critic(obs, actions)
        values2 = critic(transform_observation(obs, venv.layout, q, t), _act(q, actions))
    assert len(values) == 2
    for v, v2 in zip(values, values2):
        assert v.shape == (len(obs), 1) and v.std() > 1e-4
        torch.testing.assert_close(v2, v, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("task", ["rendezvous", "pursuit"])
def test_norm_q_is_blind_to_the_action_direction_graph_q_is_not(task):
    """Turn agent 1's action alone (90 degrees, every team): the norm Q does not change, the graph Q does."""
    venv, obs = _rows(task, visual_range=0.8)
    obs, actions = obs.double(), _disc(len(obs), 5)
    turned = actions.clone()
    turned[1::N_AGENTS] = torch.stack([-actions[1::N_AGENTS, 1], actions[1::N_AGENTS, 0]], 1)
    scaled = actions.clone()
    scaled[1::N_AGENTS] *= 0.5
    norm_q = _policy64(venv, q_form="norm").critic.q1_forward
    graph_q = _policy64(venv, q_form="graph").critic.q1_forward
    with torch.no_grad():
        torch.testing.assert_close(norm_q(obs, turned), norm_q(obs, actions), rtol=1e-12, atol=1e-12)
        assert (norm_q(obs, scaled) - norm_q(obs, actions))[1::N_AGENTS].abs().min() > 1e-6  # it sees the norm
        change = (graph_q(obs, turned) - graph_q(obs, actions)).abs()
    assert change[1::N_AGENTS].min() > 1e-6  # agent 1's own Q
    assert change.max() > 1e-4


def test_graph_q_sees_one_change_of_every_agents_action():
    """In Rendezvous every node is an agent, and the EGN sees a vector channel through differences
    between nodes only: the action norms among the node scalars make Q see the same change of every
    agent's action."""
    venv, obs = _rows("rendezvous")
    obs, actions = obs.double(), 0.5 * _disc(len(obs), 6)
    graph_q = _policy64(venv, q_form="graph").critic.q1_forward
    with torch.no_grad():
        change = graph_q(obs, actions + torch.tensor([0.3, -0.2], dtype=torch.float64)) - graph_q(obs, actions)
    assert change.abs().min() > 1e-6


def test_graph_q_needs_whole_teams():
    venv, obs = _rows("rendezvous")
    critic = _model(venv).policy.critic
    with pytest.raises(ValueError, match="whole teams|grouped by team"):
        critic(obs[1:], torch.zeros(len(obs) - 1, 2))
    with pytest.raises(ValueError, match="grouped by team"):
        critic(obs[torch.randperm(len(obs), generator=torch.Generator().manual_seed(0))], torch.zeros(len(obs), 2))


# ---------------------------------------------------------------------- the replay buffer
def test_replay_buffer_samples_whole_teams():
    """Every sampled team is one env step of one env copy, its agents in order, and every field
    of a row comes from the same (step, row); also after the buffer wrapped around."""
    copies, team, steps = 3, 4, 10
    n_envs = copies * team
    space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
    buffer = TeamReplayBuffer(steps * n_envs, space, space, device="cpu", n_envs=n_envs, team_size=team)
    rows = np.arange(n_envs, dtype=np.float32)
    for step in range(steps + 4):  # wraps around: steps 10..13 overwrite 0..3
        obs = np.stack([np.full(n_envs, step, np.float32), rows], 1)
        buffer.add(obs, obs + 0.5, obs[:, ::-1] / 100, step * 100 + rows, np.zeros(n_envs), [{}] * n_envs)
    np.random.seed(0)
    samples = buffer.sample(64)
    o = samples.observations.numpy().reshape(64, team, 2)
    assert samples.observations.shape == (64 * team, 2)
    assert (o[:, :, 0] == o[:, :1, 0]).all()  # one env step per team
    assert (o[:, 0, 1] % team == 0).all() and (np.diff(o[:, :, 1], axis=1) == 1).all()  # one copy, agents in order
    assert set(o[:, 0, 0].astype(int)) == set(range(4, 14))  # the overwritten steps are gone
    assert len(set(o[:, 0, 1].astype(int))) == copies
    np.testing.assert_array_equal(samples.next_observations.numpy(), samples.observations.numpy() + 0.5)
    np.testing.assert_array_equal(samples.actions.numpy(), samples.observations.numpy()[:, ::-1] / 100)
    flat = samples.observations.numpy()
    np.testing.assert_array_equal(samples.rewards.numpy()[:, 0], flat[:, 0] * 100 + flat[:, 1])
    view = buffer.team_view(buffer.observations)
    assert view.shape == (steps, copies, team, 2) and np.shares_memory(view, buffer.observations)


def test_replay_buffer_refuses_memory_optimisation_and_odd_teams():
    space = gym.spaces.Box(-1, 1, (2,), np.float32)
    with pytest.raises(ValueError, match="optimize_memory_usage"):
        TeamReplayBuffer(100, space, space, n_envs=4, optimize_memory_usage=True, handle_timeout_termination=False)
    with pytest.raises(ValueError, match="whole teams"):
        TeamReplayBuffer(100, space, space, n_envs=6, team_size=4)
    venv = make_vec_env("rendezvous", 1, dict(n_agents=N_AGENTS))
    with pytest.raises(ValueError, match="optimize_memory_usage"):
        HEPNSAC("MlpPolicy", venv, optimize_memory_usage=True)


def test_replay_buffer_matches_sb3_on_a_single_agent_env_with_a_time_limit():
    """SB3's SAC collecting Pendulum (TimeLimit of 7 steps, 2 envs) into SB3's ReplayBuffer and into
    a TeamReplayBuffer (team_size=1) stores the same arrays (next observations from the terminal
    observation, timeouts at truncation) and samples the same transitions, dones = done * (1 - timeout)."""
    buffers = []
    for buffer_class in (ReplayBuffer, TeamReplayBuffer):
        env = sb3_make_vec_env("Pendulum-v1", n_envs=2, seed=0, env_kwargs=dict(max_episode_steps=7))
        model = SAC("MlpPolicy", env, learning_starts=10_000, replay_buffer_class=buffer_class, seed=0)
        model.learn(40)
        buffers.append(model.replay_buffer)
    sb3, team = buffers
    assert isinstance(team, TeamReplayBuffer) and team.pos == sb3.pos == 20
    for name in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
        np.testing.assert_array_equal(getattr(team, name), getattr(sb3, name), err_msg=name)
    assert team.timeouts[6].all() and team.dones[6].all() and team.timeouts.sum() == 2 * 2
    assert not np.allclose(team.next_observations[6], team.observations[7])  # the terminal, not the reset, observation
    np.testing.assert_array_equal(team.next_observations[5], team.observations[6])
    for seed in range(3):
        np.random.seed(seed)
        expected = sb3.sample(32)
        np.random.seed(seed)
        got = team.sample(32)
        for a, b in zip(got[:5], expected[:5]):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert (got.dones == 0).all()  # every done here is a truncation: bootstrapped


class _Transitions(BaseCallback):
    """Records what each env step returned (before SB3 stores it)."""

    def __init__(self) -> None:
        super().__init__()
        self.steps: list[tuple[np.ndarray, np.ndarray, list[dict]]] = []

    def _on_step(self) -> bool:
        self.steps.append((self.locals["new_obs"].copy(), self.locals["dones"].copy(), self.locals["infos"]))
        return True


def test_swarm_time_limits_reach_the_buffer():
    """On our SwarmVecEnv: at a time limit every row of the team stores its terminal observation
    (with its global part) as the next observation, the timeout, and a sampled done of 0."""
    venv = make_vec_env("rendezvous", 2, dict(n_agents=N_AGENTS, max_cycles=3), seed=0)
    model = _model(venv, "MlpPolicy")
    model.learning_starts = 10_000
    recorder = _Transitions()
    model.learn(5 * venv.num_envs, callback=recorder)
    buffer = model.replay_buffer
    assert buffer.team_size == N_AGENTS and buffer.n_copies == 2
    _, dones, infos = recorder.steps[2]
    assert dones.all() and all(info["TimeLimit.truncated"] for info in infos)
    terminal = np.stack([info["terminal_observation"] for info in infos])
    assert terminal.shape == (venv.num_envs, venv.layout.size)
    np.testing.assert_array_equal(buffer.next_observations[2], terminal)
    assert not np.allclose(buffer.next_observations[2], buffer.observations[3])
    np.testing.assert_array_equal(buffer.next_observations[1], buffer.observations[2])
    assert buffer.timeouts[2].all() and buffer.dones[2].all() and not buffer.dones[[0, 1, 3]].any()
    samples = buffer.samples_at(np.full(venv.num_envs, 2), np.arange(venv.num_envs))
    assert (samples.dones == 0).all()
    # the warm-up commands lie in the disc of radius v_max, not in the box's corners
    assert np.linalg.norm(buffer.actions[:5].reshape(-1, 2), axis=1).max() <= 1.0


# ---------------------------------------------------------------------- learning and saving
@pytest.mark.parametrize(
    ("task", "policy", "policy_kwargs"),
    [
        ("rendezvous", "HEPNPolicy", {}),
        ("pursuit", "EGNNPolicy", {}),
        ("pursuit", "MlpPolicy", dict(net_arch=[32, 32])),
    ],
)
def test_learn_then_save_and_load_exactly(tmp_path, task, policy, policy_kwargs):
    """A short learn (50 env steps of 8 rows, 20 gradient steps) updates every network; the
    loaded model has the same parameters, temperature and deterministic actions."""
    venv = make_vec_env(task, 2, dict(n_agents=N_AGENTS, max_cycles=20), seed=0)
    model = _model(venv, policy, **policy_kwargs)
    model.learning_starts = 240
    assert model.target_entropy == -2.0 and model.replay_buffer.team_size == N_AGENTS
    start = {k: v.clone() for k, v in model.policy.state_dict().items()}
    model.learn(400)
    assert model._n_updates == 20
    logs = model.logger.name_to_value
    for name in ("train/actor_loss", "train/critic_loss", "train/ent_coef"):
        assert np.isfinite(logs[name]), name
    if policy == "HEPNPolicy":
        assert logs["train/actor_partition_loss"] > 0 and logs["train/critic_partition_loss"] > 0
    state = model.policy.state_dict()
    for prefix in ("actor.", "critic.", "critic_target."):
        assert any(not torch.equal(state[k], start[k]) for k in state if k.startswith(prefix)), prefix
    assert model.log_ent_coef.item() < 0

    model.save(tmp_path / "model.zip")
    loaded = HEPNSAC.load(tmp_path / "model.zip", device="cpu")
    assert type(loaded.policy) is type(model.policy) and loaded.replay_buffer.team_size == N_AGENTS
    loaded_state = loaded.policy.state_dict()
    assert loaded_state.keys() == state.keys()
    for key, value in state.items():
        assert torch.equal(loaded_state[key], value), key
    assert torch.equal(loaded.log_ent_coef, model.log_ent_coef)
    obs = venv.reset()
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    loaded.set_env(venv)
    loaded.learn(16, reset_num_timesteps=False)  # it trains on after loading


def test_trained_policy_symmetry_on_real_rows():
    """After a short learn: on real Pursuit rows (one orthogonal map and translation per team),
    the executed commands of ``predict`` are equivariant, lie in the disc of radius v_max, and
    the twin Qs and the log-probabilities are invariant (float32)."""
    venv = make_vec_env("pursuit", 2, dict(n_agents=N_AGENTS, max_cycles=20, visual_range=0.8, v_max=2.0), seed=0)
    model = _model(venv)
    model.learning_starts = 320
    model.learn(400)
    policy = model.policy
    assert policy.action_radius == 2.0
    obs = torch.as_tensor(venv.step(np.zeros((venv.num_envs, 2), np.float32))[0])
    q = _orthogonal(len(obs) // N_AGENTS, 7).float().repeat_interleave(N_AGENTS, 0)
    t = torch.randn(len(obs) // N_AGENTS, 2).repeat_interleave(N_AGENTS, 0)
    obs2 = transform_observation(obs, venv.layout, q, t)
    command = model.predict(obs.numpy(), deterministic=True)[0]
    command2 = model.predict(obs2.numpy(), deterministic=True)[0]
    assert np.linalg.norm(command, axis=1).max() < 2.0 and np.abs(command).max() > 1e-3
    np.testing.assert_allclose(command2, _act(q, torch.as_tensor(command)).numpy(), rtol=1e-4, atol=1e-5)
    actions = _disc(len(obs), 8).float()
    with torch.no_grad():
        for v, v2 in zip(policy.critic(obs, actions), policy.critic(obs2, _act(q, actions))):
            torch.testing.assert_close(v2, v, rtol=1e-4, atol=1e-4)
        log_prob, log_prob2 = policy.actor.log_prob(obs, actions), policy.actor.log_prob(obs2, _act(q, actions))
        torch.testing.assert_close(log_prob2, log_prob, rtol=1e-4, atol=1e-4)


def test_predict_local_and_vec_normalize():
    """Local rows alone give the same commands as the full rows; VecNormalize's observation
    scaling is refused for the graph policies (it breaks their symmetry), its reward scaling is not."""
    venv = make_vec_env("rendezvous", 1, dict(n_agents=N_AGENTS))
    model = _model(venv)
    env = CentralisedCriticWrapper(make_parallel_env("rendezvous", n_agents=N_AGENTS))
    obs, _ = env.reset(seed=3)
    rows = np.stack(list(obs.values()))
    local = model.policy.predict_local({agent: row[venv.layout.actor_slice] for agent, row in obs.items()})
    assert list(local) == list(obs)
    np.testing.assert_allclose(np.stack(list(local.values())), model.predict(rows, deterministic=True)[0], atol=1e-6)
    with pytest.raises(ValueError, match="VecNormalize"):
        _model(VecNormalize(make_vec_env("rendezvous", 1, dict(n_agents=N_AGENTS))))
    _model(VecNormalize(make_vec_env("rendezvous", 1, dict(n_agents=N_AGENTS)), norm_obs=False))


def test_constructor_checks():
    venv = make_vec_env("rendezvous", 1, dict(n_agents=N_AGENTS))
    with pytest.raises(ValueError, match="network='hepn'"):
        HEPNSAC("EGNNPolicy", venv, policy_kwargs=dict(q_form="norm"))
    with pytest.raises(ValueError, match="q_form"):
        HEPNSAC("HEPNPolicy", venv, policy_kwargs=dict(q_form="joint"))
    local = make_vec_env("rendezvous", 1, dict(n_agents=N_AGENTS), centralised_critic=False)
    with pytest.raises(ValueError, match="centralised_critic"):
        HEPNSAC("HEPNPolicy", local)
    box = make_vec_env("rendezvous", 1, dict(n_agents=N_AGENTS, v_max=(1.0, 0.5)))
    with pytest.raises(ValueError, match=r"\[-v, v\]\^n"):
        HEPNSAC("MlpPolicy", box)


# ---------------------------------------------------------------------- ONNX export and the Controller
@pytest.mark.parametrize("policy", ["HEPNPolicy", "MlpPolicy"])
def test_onnx_actor_gives_predict_s_commands_and_the_controller_samples_the_policy(policy, tmp_path):
    """The exported actor's command is ``radial_tanh(v * mean, v)``, the policy's deterministic
    ``predict``, on real rows of an env with ``v = 2``; the file records the squash and the log-std in
    the env's units (``log sigma + log v``), so that the Controller's stochastic command, from the file
    or from the torch policy, is the actor's own sample ``v f(mean + sigma z)`` for the same noise ``z``."""
    from sb3_hepn import Controller
    from sb3_hepn.deploy.onnx_export import SACActorView, as_policy, export_actor_onnx, onnx_session
    from sb3_hepn.policies.distributions import radial_tanh
    from tests.deploy_helpers import _perturb

    fast = dict(v_max=2.0, visual_range=1.0)
    env_kwargs = dict(n_agents=N_AGENTS, **fast)
    venv, _ = _rows("rendezvous", copies=1, **fast)
    model = _model(venv, policy)
    _perturb(
        model.actor.mean_net, {"HEPNPolicy": 0.2, "MlpPolicy": 0.05}[policy], seed=3
    )  # |commands| up to ~1.2 = 0.6 v
    with torch.no_grad():
        model.actor.log_std.fill_(-0.7)
    method = {"HEPNPolicy": "hepn-sac", "MlpPolicy": "mlp-sac"}[policy]
    path = export_actor_onnx(model, tmp_path / "actor.onnx", task="rendezvous", env_kwargs=env_kwargs, method=method)
    session = onnx_session(path)
    meta = session.get_modelmeta().custom_metadata_map
    assert meta["sb3_hepn.action_squash"] == "radial_tanh" and meta["sb3_hepn.method"] == method
    assert meta["sb3_hepn.policy"] == type(model.policy).__name__
    assert json.loads(meta["sb3_hepn.log_std"]) == pytest.approx([-0.7 + math.log(2.0)], abs=1e-6)  # float32

    _, rows = _rows("rendezvous", copies=3, steps=4, seed=5, **fast)
    rows = rows.numpy()
    size = model.policy.layout.actor.size
    commands = session.run(["action"], {"observation": rows[:, :size]})[0]
    expected, _ = model.predict(rows, deterministic=True)
    np.testing.assert_allclose(commands, expected, rtol=0, atol=1e-5)
    np.testing.assert_allclose(commands, model.policy.predict_local(rows[:, :size]), rtol=0, atol=1e-5)
    norms = np.linalg.norm(commands, axis=1)
    assert norms.max() <= 2.0 + 1e-5 and norms.max() > 1.0 and np.std(commands) > 0.1  # beyond the unit disc

    view = as_policy(model)
    assert isinstance(view, SACActorView) and as_policy(view) is view and view.wrapped is model.policy
    state = dict(
        agent_positions=np.random.default_rng(1).uniform(-0.5, 0.5, (N_AGENTS, 2)),
        agent_velocities=np.random.default_rng(2).uniform(-1.0, 1.0, (N_AGENTS, 2)),
    )
    from_file = Controller.from_onnx(path, seed=11)
    from_torch = Controller(model, make_parallel_env("rendezvous", **env_kwargs), seed=11)
    np.testing.assert_allclose(from_file.log_std, from_torch.log_std, atol=1e-6)
    local = Controller.from_onnx(path).observations(**state)[:, :size]  # the rows the controllers act on
    z = np.random.default_rng(11).standard_normal((N_AGENTS, 2))  # the noise of a controller seeded 11
    with torch.no_grad():
        mean = model.actor.mean_net(torch.as_tensor(local))
        sigma = torch.exp(model.actor.clamped_log_std())
        sample = model.policy.unscale_action(radial_tanh(mean + sigma * torch.as_tensor(z), 1.0).numpy())
        deterministic = model.policy.predict_local(local)
    assert np.abs(sample - deterministic).max() > 0.1  # the noise matters
    for controller in (from_file, from_torch):
        np.testing.assert_allclose(controller.act(**state), deterministic, rtol=0, atol=1e-5)
        np.testing.assert_allclose(controller.act(**state, deterministic=False), sample, rtol=0, atol=1e-4)

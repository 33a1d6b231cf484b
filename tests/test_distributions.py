"""The radially squashed Gaussian: its density (O(2)-invariant, normalised, the density of its
samples, the change of variables of an autograd Jacobian), its numerics at 0 and at the bound,
and the policy option ``action_squash="radial_tanh"`` through training, save/load, closed-loop
equivariance, the ONNX export and the Controller."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.distributions import DiagGaussianDistribution
from torch.autograd.functional import jacobian

from envs import make_parallel_env
from sb3_hepn import HEPNPPO, make_vec_env
from sb3_hepn.common.symmetry import transform_observation
from sb3_hepn.deploy.controller import Controller
from sb3_hepn.deploy.onnx_export import check_onnx, export_actor_onnx
from sb3_hepn.policies import GCSPolicy
from sb3_hepn.policies.distributions import (
    SERIES_BELOW,
    RadialSquashedGaussian,
    radial_atanh,
    radial_tanh,
    radial_tanh_log_det,
)
from tests.deploy_helpers import ENV_KWARGS, _perturb, _predict_on_env, _state
from tests.mappo_helpers import collect, make_model

SQUASH = {"action_squash": "radial_tanh"}


def _dist(mean: th.Tensor, log_std: float, radius: float) -> RadialSquashedGaussian:
    log_std_t = th.full((1,), log_std, dtype=mean.dtype)
    return RadialSquashedGaussian(mean.shape[-1], radius).proba_distribution(mean, log_std_t)


def _gaussian_log_prob(u: th.Tensor, mean: th.Tensor, log_std: float) -> th.Tensor:
    n = u.shape[-1]
    return -((u - mean) ** 2).sum(-1) / (2 * math.exp(2 * log_std)) - n * log_std - n / 2 * math.log(2 * math.pi)


# ---------------------------------------------------------------------- the density
def _orthogonal(n: int, gen: th.Generator) -> th.Tensor:
    """``(n, 2, 2)`` rotations from float64 angles, half of them composed with a reflection."""
    phi = th.rand(n, generator=gen, dtype=th.float64) * 2 * math.pi
    c, s = th.cos(phi), th.sin(phi)
    q = th.stack([th.stack([c, -s], -1), th.stack([s, c], -1)], -2)
    q[::2, :, 1] = -q[::2, :, 1]
    return q


@pytest.mark.parametrize("dtype, tol", [(th.float64, 1e-9), (th.float32, 1e-4)])
def test_density_is_invariant_under_rotations_and_reflections(dtype, tol):
    gen = th.Generator().manual_seed(0)
    radius, log_std = 0.8, -0.7
    q = _orthogonal(512, gen)
    assert (th.linalg.det(q) < 0).sum() == 256 and (th.linalg.det(q) > 0).sum() == 256
    rotate = lambda x: th.einsum("bij,bj->bi", q.to(x.dtype), x)  # noqa: E731
    # the density as a function of the pre-squash u: exact everywhere, saturated means included
    mean = 5 * radius * th.randn(512, 2, generator=gen, dtype=th.float64)
    dist = _dist(mean, log_std, radius)
    actions, u = dist.sample(), dist.gaussian_actions
    th.testing.assert_close(
        _dist(rotate(mean), log_std, radius).log_prob(rotate(actions), rotate(u)),
        dist.log_prob(actions, u),
        atol=1e-10,
        rtol=0,
    )
    # the density of the actions (through the inverse map): to float precision, which the inverse
    # loses for saturated actions (|u| >> v), so the means here lie within 2 v
    mean = (radius * th.randn(512, 2, generator=gen, dtype=th.float64)).to(dtype)
    dist = _dist(mean, log_std, radius)
    actions = dist.sample()
    log_p = dist.log_prob(actions)
    log_p_q = _dist(rotate(mean), log_std, radius).log_prob(rotate(actions))
    assert th.isfinite(log_p).all()
    th.testing.assert_close(log_p_q, log_p, atol=tol, rtol=tol)
    # the deterministic action is equivariant too
    th.testing.assert_close(_dist(rotate(mean), log_std, radius).mode(), rotate(dist.mode()), atol=tol, rtol=0)


def _polar_grid(radius: float, n_r: int = 3000, n_phi: int = 256) -> tuple[th.Tensor, th.Tensor]:
    """Midpoints of a polar grid of the disc and their areas ``rho d rho d phi``."""
    r = (th.arange(n_r, dtype=th.float64) + 0.5) * (radius / n_r)
    phi = (th.arange(n_phi, dtype=th.float64) + 0.5) * (2 * math.pi / n_phi)
    rr, pp = th.meshgrid(r, phi, indexing="ij")
    points = th.stack([rr * th.cos(pp), rr * th.sin(pp)], -1).reshape(-1, 2)
    return points, (rr * (radius / n_r) * (2 * math.pi / n_phi)).reshape(-1)


@pytest.mark.parametrize(
    "mean, log_std, radius", [((0.0, 0.0), -0.5, 1.0), ((0.9, -0.6), -1.0, 1.0), ((2.0, 1.0), 0.3, 2.5)]
)
def test_density_integrates_to_one_and_is_the_density_of_the_samples(mean, log_std, radius):
    points, area = _polar_grid(radius)
    mean_t = th.tensor([mean], dtype=th.float64)
    density = _dist(mean_t.expand(len(points), 2), log_std, radius).log_prob(points).exp()
    assert abs(float((density * area).sum()) - 1.0) < 2e-3
    # Monte Carlo: the probability of annuli x half-planes from samples, against the integrals of the density
    th.manual_seed(1)
    n = 200_000
    samples = _dist(mean_t.expand(n, 2), log_std, radius).sample()
    edges = th.tensor([0.0, 0.3, 0.6, 0.85, 0.95, 1.0], dtype=th.float64) * radius

    def bins(x: th.Tensor) -> th.Tensor:
        ring = (th.bucketize(x.norm(dim=-1), edges[1:-1], right=True)).clamp(max=len(edges) - 2)
        return ring * 2 + (x[:, 1] >= 0).long()

    expected = th.zeros(2 * (len(edges) - 1), dtype=th.float64).index_add_(0, bins(points), density * area)
    observed = th.bincount(bins(samples), minlength=len(expected)).double() / n
    se = (expected.clamp(min=1e-12) * (1 - expected) / n).sqrt()
    assert ((observed - expected).abs() <= 5 * se + 2e-3).all(), (observed, expected)


def test_importance_sampling_of_a_uniform_proposal_recovers_the_normalisation():
    """``E_{a ~ U(disc)}[pi(a) / q(a)] = 1``, with ``q = 1 / (pi v^2)``."""
    gen = th.Generator().manual_seed(2)
    radius, n = 1.5, 400_000
    a = th.randn(n, 2, generator=gen, dtype=th.float64)
    a = a / a.norm(dim=-1, keepdim=True) * radius * th.rand(n, 1, generator=gen, dtype=th.float64).sqrt()
    weights = _dist(th.tensor([[0.7, 0.2]], dtype=th.float64).expand(n, 2), -0.4, radius).log_prob(a).exp()
    weights = weights * math.pi * radius**2
    assert abs(float(weights.mean()) - 1.0) < 5 * float(weights.std()) / math.sqrt(n)


def test_log_prob_is_the_change_of_variables_of_the_autograd_jacobian():
    gen = th.Generator().manual_seed(3)
    radius, log_std = 0.9, -0.3
    mean = th.randn(6, 2, generator=gen, dtype=th.float64) * 1.5
    dist = _dist(mean, log_std, radius)
    actions = dist.sample()
    u = dist.gaussian_actions
    # and points at the series' threshold, near 0 and far out
    extra = th.tensor(
        [[1e-6, 0.0], [SERIES_BELOW * radius * 0.999, 0.0], [0.0, SERIES_BELOW * radius * 1.001], [2.0, -1.5]],
        dtype=th.float64,
    )
    u = th.cat([u, extra])
    mean = th.cat([mean, th.zeros_like(extra)])
    actions = radial_tanh(u, radius)
    dist = _dist(mean, log_std, radius)
    for i in range(len(u)):
        jac = jacobian(lambda x: radial_tanh(x[None], radius)[0], u[i])
        sign, log_det = th.linalg.slogdet(jac)
        assert sign > 0
        want = _gaussian_log_prob(u[i], mean[i], log_std) - log_det
        th.testing.assert_close(radial_tanh_log_det(u[i : i + 1], radius)[0], log_det, atol=1e-12, rtol=1e-9)
        th.testing.assert_close(dist.log_prob(actions, u)[i], want, atol=1e-10, rtol=0)  # from the exact u
        th.testing.assert_close(dist.log_prob(actions)[i], want, atol=1e-8, rtol=0)  # from the inverse
    th.testing.assert_close(radial_atanh(actions, radius), u, atol=1e-9, rtol=1e-9)


@pytest.mark.parametrize("dtype", [th.float32, th.float64])
def test_finite_values_and_gradients_at_zero_and_at_the_bound(dtype):
    radius = 1.3
    scales = [0.0, 1e-12, 1e-6, SERIES_BELOW * 0.999, SERIES_BELOW * 1.001, 0.5, 5.0, 20.0, 1e3, 1e8]
    u = th.tensor([[s * radius, 0.0] for s in scales] + [[0.6 * s * radius, -0.8 * s * radius] for s in scales])
    u = u.to(dtype).requires_grad_(True)
    mean = th.zeros_like(u, requires_grad=True)
    log_std = th.full((1,), -0.5, dtype=dtype, requires_grad=True)
    dist = RadialSquashedGaussian(2, radius).proba_distribution(mean, log_std)
    a = radial_tanh(u, radius)
    a.sum().backward(retain_graph=True)
    assert th.isfinite(a).all() and th.isfinite(u.grad).all()
    for log_p in (dist.log_prob(a), dist.log_prob(a, u), dist.log_prob(a.detach())):
        mean.grad = log_std.grad = None
        assert th.isfinite(log_p).all()
        log_p.sum().backward(retain_graph=True)
        assert th.isfinite(mean.grad).all() and th.isfinite(log_std.grad).all()
    # actions on and beyond the bound, and exactly 0: finite log-probabilities and gradients
    edge = th.tensor([[radius, 0.0], [0.0, -radius], [radius, radius], [0.0, 0.0]], dtype=dtype, requires_grad=True)
    log_p = _dist(th.zeros(4, 2, dtype=dtype), -0.5, radius).log_prob(edge)
    log_p.sum().backward()
    assert th.isfinite(log_p).all() and th.isfinite(edge.grad).all()
    # the series and the closed forms agree at the threshold
    x = th.tensor([[SERIES_BELOW * radius * (1 - 1e-6), 0.0], [SERIES_BELOW * radius * (1 + 1e-6), 0.0]], dtype=dtype)
    for f in (radial_tanh, radial_atanh):
        y = f(x, radius)[:, 0] / x[:, 0]
        assert abs(float(y[0] - y[1])) < 1e-6
    log_det = radial_tanh_log_det(x, radius)
    assert abs(float(log_det[0] - log_det[1])) < 1e-7 * (1 if dtype == th.float64 else 10)


@pytest.mark.parametrize("radius", [0.1, 1.0, 2.7])
def test_samples_lie_in_the_closed_disc_so_box_clipping_never_changes_them(radius):
    th.manual_seed(4)
    mean = th.randn(100_000, 2) * radius * th.logspace(-3, 2, 100_000)[:, None]  # up to 100 v: saturated
    mean[:100] = th.tensor([[50 * radius, 0.0]]) * th.tensor([[1.0], [-1.0]]).repeat(50, 1)  # along the axes
    dist = _dist(mean, -0.5, radius)
    box = np.float32(radius)
    for a in (dist.sample(), dist.mode()):
        a = a.numpy()
        assert np.all(np.linalg.norm(a.astype(np.float64), axis=-1) <= radius * (1 + 1e-6))
        np.testing.assert_array_equal(np.clip(a, -box, box), a)
    assert dist.entropy() is None


# ---------------------------------------------------------------------- the policy option
def _hepn_model(task: str = "rendezvous", **policy_kwargs) -> HEPNPPO:
    venv = make_vec_env(task, 2, ENV_KWARGS[task], seed=0)
    kwargs = dict(layout=venv.layout, hidden_dim=16, message_dim=8, n_clusters=2, **policy_kwargs)
    return HEPNPPO("HEPNPolicy", venv, n_steps=8, seed=0, device="cpu", policy_kwargs=kwargs)


def _mlp_model(**policy_kwargs) -> HEPNPPO:
    return make_model(policy_kwargs=policy_kwargs, device="cpu")


@pytest.mark.parametrize("build", [_mlp_model, _hepn_model], ids=["mlp", "hepn"])
def test_squashed_policies_train_and_round_trip(build, tmp_path):
    model = build(**SQUASH)
    policy = model.policy
    assert isinstance(policy.action_dist, RadialSquashedGaussian) and policy.action_dist.radius == 1.0
    _perturb(policy.actor, 0.3, seed=1)  # means of O(1): some actions near the bound
    collect(model)
    buffer = model.rollout_buffer
    actions = buffer.actions.reshape(-1, 2)
    np.testing.assert_array_equal(np.clip(actions, model.action_space.low, model.action_space.high), actions)
    # the stored actions, at their stored Gaussian samples, get the log-probabilities of the rollout
    # (PPO's ratio starts at 1)
    obs = th.as_tensor(buffer.observations.reshape(len(actions), -1))
    u = th.as_tensor(buffer.gaussian_actions.reshape(-1, 2))
    th.testing.assert_close(th.as_tensor(actions), radial_tanh(u, 1.0), atol=1e-6, rtol=0)
    with th.no_grad():
        evaluation = policy.evaluate_actions_normalized(obs, th.as_tensor(actions), gaussian_actions=u)
    assert evaluation.entropy is None
    th.testing.assert_close(evaluation.log_prob, th.as_tensor(buffer.log_probs.reshape(-1)), atol=1e-4, rtol=1e-5)
    th.testing.assert_close(evaluation.mean_actions, policy.get_distribution(obs).mode(), atol=1e-6, rtol=0)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    model.learn(2 * model.n_steps * model.n_envs)  # two updates
    assert any(not th.equal(before[k], v) for k, v in policy.state_dict().items())
    assert all(th.isfinite(v).all() for v in policy.state_dict().values())
    model.save(tmp_path / "model.zip")
    loaded = HEPNPPO.load(tmp_path / "model.zip", device="cpu")
    assert loaded.policy.action_squash == "radial_tanh"
    assert isinstance(loaded.policy.action_dist, RadialSquashedGaussian)
    rows = obs.numpy()
    want, _ = model.predict(rows, deterministic=True)
    got, _ = loaded.predict(rows, deterministic=True)
    np.testing.assert_array_equal(got, want)
    with th.no_grad():
        squashed = policy.squash_actions(policy.actor(obs[:, policy.layout.actor_slice])).numpy()
    np.testing.assert_allclose(want, squashed, atol=1e-6)  # predict's clipping changes nothing
    local = loaded.policy.predict_local(rows[:, policy.layout.actor_slice])
    np.testing.assert_allclose(local, want, atol=1e-6)


@pytest.mark.parametrize("build, scale", [(_mlp_model, 30.0), (_hepn_model, 0.6)], ids=["mlp", "hepn"])
def test_a_saturated_mean_is_evaluated_at_the_sample_the_rollout_drew(build, scale):
    """Means far beyond the bound (about 70 v_max): ``tanh`` saturates in float32, so ``f^{-1}(a)``
    cannot recover ``u``. The buffer keeps the drawn ``u``, training evaluates it exactly (PPO's
    ratio starts at 1, every log-probability and gradient finite), and the inverse alone would not."""
    model = build(**SQUASH)
    policy = model.policy
    _perturb(policy.actor, scale, seed=2)  # means of tens to hundreds of v_max
    collect(model)
    buffer = model.rollout_buffer
    actions, u = buffer.actions.reshape(-1, 2), buffer.gaussian_actions.reshape(-1, 2)
    saturated = np.linalg.norm(u, axis=1) > 10.0  # far past the bound of 1
    assert saturated.sum() >= 10
    np.testing.assert_allclose(np.linalg.norm(actions[saturated], axis=1), 1.0, atol=1e-6)
    obs = th.as_tensor(buffer.observations.reshape(len(actions), -1))
    exact = policy.evaluate_actions_normalized(obs, th.as_tensor(actions), gaussian_actions=th.as_tensor(u))
    th.testing.assert_close(exact.log_prob.detach(), th.as_tensor(buffer.log_probs.reshape(-1)), atol=1e-3, rtol=1e-5)
    exact.log_prob.sum().backward()
    grads = [p.grad for p in policy.actor.parameters() if p.grad is not None]
    assert grads and all(th.isfinite(g).all() for g in grads)
    with th.no_grad():  # from the actions alone: a different (clamped) u, and log-probabilities far off
        inverted = policy.evaluate_actions_normalized(obs, th.as_tensor(actions)).log_prob
    assert (inverted - exact.log_prob.detach()).abs().max() > 1.0
    model.learn(2 * model.n_steps * model.n_envs)
    assert all(th.isfinite(v).all() for v in policy.state_dict().values())


def test_default_is_the_plain_gaussian():
    policy = _mlp_model().policy
    assert type(policy.action_dist) is DiagGaussianDistribution and policy.action_squash is None
    assert policy._get_constructor_parameters()["action_squash"] is None


def _executed(policy, obs: th.Tensor, scale: th.Tensor, space) -> np.ndarray:
    """The deterministic action of the policy's distribution on the actor's means times ``scale``,
    clipped to the box as the env does."""
    mean = policy.actor(obs[:, policy.layout.actor_slice]) * scale
    return np.clip(policy._distribution(mean).get_actions(deterministic=True).numpy(), space.low, space.high)


@pytest.mark.parametrize("task", ["rendezvous", "resource_collection"])
def test_executed_command_is_equivariant_on_real_rows(task):
    """Rotating and reflecting the observation rows rotates the executed (clipped) command
    exactly with the squash; per-axis clipping of the plain Gaussian's mean does not."""
    gaps = {}
    for squash in (None, "radial_tanh"):
        model = _hepn_model(task, action_squash=squash)
        _perturb(model.policy.actor, 0.3, seed=1)
        venv = model.env
        rng = np.random.default_rng(0)
        obs = venv.reset()
        rows = []
        for _ in range(4):
            obs, *_ = venv.step(rng.uniform(-1, 1, (venv.num_envs, 2)).astype(np.float32))
            rows.append(obs)
        obs64 = th.as_tensor(np.concatenate(rows), dtype=th.float64)
        policy = model.policy.double()
        q = _orthogonal(len(obs64), th.Generator().manual_seed(5))
        t = th.randn(len(obs64), 2, generator=th.Generator().manual_seed(6), dtype=th.float64)
        obs_q = transform_observation(obs64, policy.layout, q, t)
        with th.no_grad():
            mean = policy.actor(obs64[:, policy.layout.actor_slice])
            scale = 3.0 / mean.norm(dim=-1).median()  # means far beyond the box on half the rows
            a, a_q = (_executed(policy, x, scale, model.action_space) for x in (obs64, obs_q))
        gaps[squash] = np.abs(a_q - np.einsum("bij,bj->bi", q.numpy(), a)).max()
    assert gaps["radial_tanh"] < 1e-9, gaps
    assert gaps[None] > 1e-2, gaps  # the per-axis clip is not equivariant


def test_squashed_export_and_controller_match_predict(tmp_path):
    task = "rendezvous"
    model = _hepn_model(task, **SQUASH)
    _perturb(model.policy.actor, 0.3, seed=1)
    with th.no_grad():
        model.policy.log_std.fill_(-1.0)
    path = export_actor_onnx(model, tmp_path / "actor.onnx", task=task, env_kwargs=ENV_KWARGS[task])
    assert check_onnx(path, model, task=task, env_kwargs=ENV_KWARGS[task]) < 1e-5
    onnx_ctrl = Controller.from_onnx(path)
    torch_ctrl = Controller(model, make_parallel_env(task, **ENV_KWARGS[task]))
    assert onnx_ctrl.action_squash == torch_ctrl.action_squash == "radial_tanh"
    for seed in range(3):
        state = _state(task, seed)
        want = _predict_on_env(model, task, state)
        np.testing.assert_allclose(torch_ctrl.act(**state), want, atol=1e-6)
        np.testing.assert_allclose(onnx_ctrl.act(**state), want, atol=1e-5)
    # stochastic commands: in the disc, and the mean of many draws near the mean of the policy's samples
    state = _state(task, 0)
    draws = np.stack([onnx_ctrl.act(**state, deterministic=False) for _ in range(2000)])
    assert np.all(np.linalg.norm(draws, axis=-1) <= 1.0 + 1e-6)
    rows = Controller(model, make_parallel_env(task, **ENV_KWARGS[task])).observations(
        state["agent_positions"], state["agent_velocities"], agent_headings=state["agent_headings"]
    )
    with th.no_grad():
        mean = model.policy.actor(th.as_tensor(rows))
        samples = _dist(mean.repeat(2000, 1), -1.0, 1.0).sample().reshape(2000, -1, 2).numpy()
    np.testing.assert_allclose(draws.mean(0), samples.mean(0), atol=0.03)


def test_squash_is_refused_where_it_cannot_apply():
    with pytest.raises(ValueError, match="action_squash must be None or one of"):
        _mlp_model(action_squash="tanh")
    venv = make_vec_env("rendezvous", 1, dict(n_agents=3, v_max=(1.0, 0.5)), seed=0)
    with pytest.raises(ValueError, match=r"needs an action box \[-v, v\]\^n"):
        HEPNPPO("MlpPolicy", venv, n_steps=8, policy_kwargs=dict(layout=venv.layout, **SQUASH))
    venv = make_vec_env("rendezvous", 1, dict(n_agents=3), seed=0)
    with pytest.raises(ValueError, match="GCSPolicy draws its actions itself"):
        HEPNPPO(GCSPolicy, venv, n_steps=8, policy_kwargs=dict(layout=venv.layout, **SQUASH))

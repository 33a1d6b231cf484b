"""ValueNorm: MAPPO's running normaliser of value targets."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_hepn.policies.value_norm import ValueNorm


def _reference_ema(batches: list[np.ndarray], beta: float, eps: float, min_var: float) -> tuple[float, float]:
    """The MAPPO reference update, in numpy float64."""
    m = m2 = d = 0.0
    for b in batches:
        m = beta * m + (1 - beta) * b.mean()
        m2 = beta * m2 + (1 - beta) * (b**2).mean()
        d = beta * d + (1 - beta)
    mean = m / max(d, eps)
    var = max(m2 / max(d, eps) - mean**2, min_var)
    return mean, float(np.sqrt(var))


def test_matches_stream_statistics(rng: np.random.Generator) -> None:
    vn = ValueNorm()
    batches = [rng.normal(-300.0 + 10 * k, 40.0, size=(64, 1)) for k in range(20)]
    for b in batches:
        vn.update(th.as_tensor(b, dtype=th.float32))
    mean, std = vn.mean_std()
    # the exact recursion (float32 inputs, float64 statistics)
    ref_mean, ref_std = _reference_ema([b.astype(np.float32).astype(np.float64) for b in batches], 0.99999, 1e-5, 1e-2)
    assert mean == pytest.approx(ref_mean, rel=1e-9)
    assert std == pytest.approx(ref_std, rel=1e-9)
    # with K << 1 / (1 - beta) updates of equal size this is the plain mean / std of the stream
    stream = np.concatenate(batches)
    assert mean == pytest.approx(stream.mean(), rel=1e-3)
    assert std == pytest.approx(stream.std(), rel=1e-3)


def test_initial_state_and_variance_floor() -> None:
    vn = ValueNorm()
    assert vn.mean_std() == (0.0, pytest.approx(0.1))
    vn.update(th.full((10,), 7.0))
    mean, std = vn.mean_std()
    assert mean == pytest.approx(7.0, rel=1e-9)
    assert std == pytest.approx(0.1)  # variance floored at min_var = 1e-2


def test_normalize_denormalize_inverse_and_gradients(rng: np.random.Generator) -> None:
    vn = ValueNorm()
    vn.update(th.as_tensor(rng.normal(-5e3, 800.0, size=256)))
    mean, std = vn.mean_std()
    x = th.tensor(rng.normal(size=(32, 1)), dtype=th.float32, requires_grad=True)
    y = vn.denormalize(x)
    assert y.dtype == th.float32
    np.testing.assert_allclose(y.detach().numpy(), x.detach().numpy() * std + mean, rtol=1e-6)
    np.testing.assert_allclose(vn.normalize(y).detach().numpy(), x.detach().numpy(), atol=1e-5)
    y.sum().backward()
    np.testing.assert_allclose(x.grad.numpy(), np.full((32, 1), std), rtol=1e-6)
    z = th.tensor(rng.normal(-5e3, 800.0, size=(16,)), dtype=th.float64)
    np.testing.assert_allclose(vn.denormalize(vn.normalize(z)).numpy(), z.numpy(), rtol=1e-12)


def test_state_dict_round_trip(rng: np.random.Generator) -> None:
    vn = ValueNorm()
    for _ in range(3):
        vn.update(th.as_tensor(rng.normal(3.0, 2.0, size=50)))
    state = vn.state_dict()
    assert set(state) == {"running_mean", "running_mean_sq", "debiasing_term"}
    assert all(t.dtype == th.float64 for t in state.values())
    other = ValueNorm()
    assert other.mean_std() != vn.mean_std()
    other.load_state_dict(state)
    assert other.mean_std() == vn.mean_std()
    x = th.linspace(-3, 3, 7)
    assert th.equal(other.normalize(x), vn.normalize(x))


def test_rejects_bad_input() -> None:
    with pytest.raises(ValueError):
        ValueNorm(beta=1.0)
    with pytest.raises(ValueError):
        ValueNorm(epsilon=0.0)
    vn = ValueNorm()
    with pytest.raises(ValueError):
        vn.update(th.tensor([1.0, float("nan")]))
    vn.update(th.zeros(0))  # an empty batch changes nothing
    assert float(vn.debiasing_term) == 0.0

"""TeamRolloutBuffer: SB3's minibatches without teams, whole teams with them, deferred values."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import RolloutBuffer

from sb3_hepn.ppo.buffers import TeamRolloutBuffer

N_STEPS, N_ENVS, OBS = 6, 8, 3


def _filled(cls: type[RolloutBuffer], seed: int = 0) -> RolloutBuffer:
    rng = np.random.default_rng(seed)
    buffer = cls(N_STEPS, spaces.Box(-1, 1, (OBS,)), spaces.Box(-1, 1, (2,)), device="cpu", n_envs=N_ENVS)
    for _ in range(N_STEPS):
        values, log_probs = th.as_tensor(rng.normal(size=N_ENVS)), th.as_tensor(rng.normal(size=N_ENVS))
        buffer.add(
            rng.normal(size=(N_ENVS, OBS)),
            rng.normal(size=(N_ENVS, 2)),
            rng.normal(size=N_ENVS),
            rng.random(N_ENVS) < 0.2,
            values,
            log_probs,
        )
    buffer.compute_returns_and_advantage(th.as_tensor(rng.normal(size=N_ENVS)), np.zeros(N_ENVS, dtype=bool))
    return buffer


@pytest.mark.parametrize("batch_size", [None, 7, 48])
def test_minibatches_without_teams_are_sb3s(batch_size) -> None:
    ours, sb3 = _filled(TeamRolloutBuffer), _filled(RolloutBuffer)
    np.random.seed(11)
    got = list(ours.get(batch_size))
    np.random.seed(11)
    want = list(sb3.get(batch_size))
    assert len(got) == len(want)
    for a, b in zip(got, want):
        for x, y in zip(a, b):
            assert th.equal(x, y)
    assert ours.observations.shape == (N_STEPS, N_ENVS, OBS)  # not flattened in place


def test_team_minibatches_hold_each_row_once_in_agent_order() -> None:
    buffer = _filled(TeamRolloutBuffer)
    buffer.observations[..., 0] = np.arange(N_STEPS)[:, None]  # step
    buffer.observations[..., 1] = np.arange(N_ENVS)[None, :]  # row
    batches = list(buffer.get(8, team_size=4))
    assert [len(b.observations) for b in batches] == [8] * (N_STEPS * N_ENVS // 8)
    rows = th.cat([b.observations for b in batches])[:, :2].reshape(-1, 4, 2)  # (teams, agents, (step, row))
    assert th.all(rows[:, :, 0] == rows[:, :1, 0])  # one step per team
    assert th.all(rows[:, :, 1] == rows[:, :1, 1] + th.arange(4))  # the team's rows in agent order
    assert th.all(rows[:, 0, 1] % 4 == 0)
    assert len({tuple(r) for r in rows[:, 0].tolist()}) == N_STEPS * N_ENVS // 4  # every team once


def test_deferred_values_and_truncation_bootstrap() -> None:
    buffer = _filled(TeamRolloutBuffer)
    rewards = buffer.rewards.copy()
    buffer.reset()
    buffer.observations[:] = 0
    final = np.full(OBS, 5.0)
    buffer.pos = 2
    buffer.add_truncation(3, final)
    buffer.pos, buffer.full = N_STEPS, True
    buffer.rewards[:] = rewards

    def values_of(obs: np.ndarray, team_size: int | None) -> np.ndarray:
        return obs.sum(-1) + (0.5 if team_size is None else 0.0)

    last = buffer.compute_values(values_of, np.ones((N_ENVS, OBS)), team_size=4)
    np.testing.assert_array_equal(buffer.values, np.zeros((N_STEPS, N_ENVS)))
    np.testing.assert_allclose(last.numpy(), np.full(N_ENVS, 3.0))
    expected = rewards.copy()
    expected[2, 3] += buffer.gamma * (15.0 + 0.5)  # V(final observation), evaluated row by row
    np.testing.assert_allclose(buffer.rewards, expected, rtol=1e-6)  # float32 rewards

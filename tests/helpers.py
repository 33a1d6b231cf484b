"""Helpers shared by the tests: random group elements and larger coordinate updates."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from sb3_hepn import HEPNPPO, make_vec_env
from sb3_hepn.nn.egn import EGNLayer
from sb3_hepn.nn.hepn import HEPN


def random_orthogonal_np(rng: np.random.Generator, reflect: bool) -> np.ndarray:
    """A random 2-D rotation, times a reflection if ``reflect`` (numpy)."""
    phi = rng.uniform(-np.pi, np.pi)
    q = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
    return q @ np.diag([1.0, -1.0]) if reflect else q


def random_orthogonal(
    n: int, reflection: bool, dtype: torch.dtype = torch.float64, generator: torch.Generator | None = None
) -> Tensor:
    """A random element of O(n) with det = -1 (reflection) or +1 (rotation)."""
    Q, _ = torch.linalg.qr(torch.randn(n, n, dtype=torch.float64, generator=generator))
    if (torch.linalg.det(Q) < 0) != reflection:
        Q[:, 0] = -Q[:, 0]
    return Q.to(dtype)


def rotate(X: Tensor, Q: Tensor) -> Tensor:
    """``x -> Q x`` for every vector on the last axis."""
    return X @ Q.T


def scramble_coord_weights(module: torch.nn.Module, std: float = 0.5) -> None:
    """Large phi_x last layers in every EGN layer, so that coordinate updates are far from their
    ~1e-3 initial size and really tested, and open gates of a residual hierarchy (0 at
    initialisation: the clusters would not enter the outputs at all)."""
    with torch.no_grad():
        for mod in module.modules():
            if isinstance(mod, EGNLayer):
                mod.phi_x[-1].weight.normal_(0.0, std)
            if isinstance(mod, HEPN) and mod.hierarchy_gate is not None:
                mod.hierarchy_gate.normal_(0.0, 1.0)


def team_return(venv, act, episodes_per_copy: int = 1) -> float:
    """Mean team return of ``episodes_per_copy`` episodes per copy with ``act(obs) -> actions``."""
    obs = venv.reset()
    returns: list[float] = []
    while len(returns) < episodes_per_copy * venv.n_copies:
        obs, _, _, infos = venv.step(act(obs))
        returns += [info["episode"]["r"] for info in infos if "episode" in info]
    return float(np.mean(returns))


def learn_rendezvous(policy: str) -> tuple[HEPNPPO, float, float, float]:
    """The learning tests' run: ``policy`` on Rendezvous (4 agents, 50 steps, visual range 1.5),
    24 updates of 50 steps on 4 copies, learning rates 1e-3.

    :return: the model, and the team returns of random commands, of the untrained and of the
        trained deterministic policy (2 episodes per copy of a separately seeded VecEnv)
    """
    env_kwargs = dict(n_agents=4, max_cycles=50, visual_range=1.5)
    venv = make_vec_env("rendezvous", 4, env_kwargs, seed=0)
    eval_env = make_vec_env("rendezvous", 4, env_kwargs, seed=1000)
    model = HEPNPPO(policy, venv, n_steps=50, seed=0, learning_rate=1e-3, critic_learning_rate=1e-3)
    rng = np.random.default_rng(0)
    random = team_return(eval_env, lambda o: rng.uniform(-1, 1, (len(o), 2)).astype(np.float32), 2)
    untrained = team_return(eval_env, lambda o: model.predict(o, deterministic=True)[0], 2)
    model.learn(24 * 50 * venv.num_envs)
    trained = team_return(eval_env, lambda o: model.predict(o, deterministic=True)[0], 2)
    print(f"{policy} team return: random {random:.1f}, untrained {untrained:.1f}, trained {trained:.1f}")
    return model, random, untrained, trained

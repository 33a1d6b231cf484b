"""Small trained-looking models and swarm states for the ONNX export and Controller tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch as th

from envs import make_parallel_env
from sb3_hepn import CentralisedCriticWrapper, make_vec_env
from sb3_hepn.ppo import HEPNPPO

ENV_KWARGS = {
    # small visual ranges: many rows have absent neighbours
    "rendezvous": dict(n_agents=5, visual_range=0.6),
    "resource_collection": dict(n_agents=3, n_pools=2, n_obstacles=1, visual_range=0.6),
}
POLICY_KWARGS = {
    "HEPNPolicy": dict(hidden_dim=16, message_dim=8),
    "MlpPolicy": dict(net_arch=[16, 16]),
}


def _perturb(module: th.nn.Module, scale: float, seed: int) -> None:
    """Add noise to every weight, so that the actor's output is O(1) and depends on every feature."""
    gen = th.Generator().manual_seed(seed)
    with th.no_grad():
        for p in module.parameters():
            p.add_(scale * th.randn(p.shape, generator=gen))


_MODELS: dict[tuple[str, str], HEPNPPO] = {}


def _model(policy: str, task: str) -> HEPNPPO:
    """A freshly built (untrained) model with perturbed actor weights, cached per (policy, task)."""
    if (policy, task) not in _MODELS:
        venv = make_vec_env(task, 1, ENV_KWARGS[task], seed=0)
        model = HEPNPPO(
            policy,
            venv,
            policy_kwargs=dict(layout=venv.layout, **POLICY_KWARGS[policy]),
            n_steps=8,
            seed=0,
            device="cpu",
        )
        _perturb(model.policy.actor, 0.3, seed=1)
        _MODELS[policy, task] = model
    return _MODELS[policy, task]


def _session(path: Path):
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def _torch_mean(model: HEPNPPO, rows: np.ndarray) -> np.ndarray:
    with th.no_grad():
        return model.policy.actor(th.as_tensor(rows[:, : model.policy.layout.actor.size])).numpy()


def _state(task: str, seed: int) -> dict[str, np.ndarray]:
    """A random state; agent 0 and 1 at rest, headings given."""
    rng = np.random.default_rng(seed)
    kw = ENV_KWARGS[task]
    n = kw["n_agents"]
    state = dict(
        agent_positions=rng.uniform(-0.8, 0.8, (n, 2)),
        agent_velocities=rng.uniform(-1.0, 1.0, (n, 2)),
        agent_headings=rng.normal(size=(n, 2)),
    )
    state["agent_velocities"][:2] = 0.0
    if task == "resource_collection":
        state["pool_positions"] = rng.uniform(-1, 1, (kw["n_pools"], 2))
        state["obstacle_positions"] = rng.uniform(-1, 1, (kw["n_obstacles"], 2))
    return state


def _predict_on_env(model: HEPNPPO, task: str, state: dict[str, np.ndarray]) -> np.ndarray:
    """model.predict on the full rows of an independent env reset with the same state."""
    env = CentralisedCriticWrapper(make_parallel_env(task, **ENV_KWARGS[task]))
    obs, _ = env.reset(seed=123, options=state)
    rows = np.stack([obs[a] for a in env.possible_agents])
    action, _ = model.predict(rows, deterministic=True)
    return action


def _save(model: HEPNPPO, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save(path)
    return path

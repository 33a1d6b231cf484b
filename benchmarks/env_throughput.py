"""Environment throughput: agent-steps/s with random actions, measured side by side.

For each task and N it times, in one run:
- ``pettingzoo``: one env through the PettingZoo parallel API (dict in, dicts out);
- ``vecenv x8``: ``make_vec_env`` with 8 copies (SuperSuit + our adapter + centralised critic);
- ``raw numpy``: the same Rendezvous arithmetic (clip, integrate, headings, every agent's
  observation slots, reward) written as batched numpy over 1 or 8 copies at once, with no
  PettingZoo or SuperSuit layer: the floor that the API layers are compared with.

Run: ``python -m benchmarks.env_throughput [--seconds 1.0]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from envs import TASKS, make_parallel_env
from sb3_hepn import make_vec_env


def _rate(step, agent_steps_per_call: int, seconds: float) -> float:
    step()  # warm-up (numba compile, caches)
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(50):
            step()
        calls += 50
    return calls * agent_steps_per_call / (time.perf_counter() - start)


def _action_pool(rows: int, size: int = 1024) -> np.ndarray:
    """Pre-drawn uniform random actions, so that the timing excludes the random generator."""
    return np.random.default_rng(0).uniform(-1, 1, (size, rows, 2)).astype(np.float32)


def pettingzoo_step(task: str, n: int):
    env = make_parallel_env(task, n_agents=n)
    env.reset(seed=0)
    actions = _action_pool(n)
    counter = iter(range(10**12))

    def step():
        env.step(dict(zip(env.agents, actions[next(counter) % len(actions)])))
        if not env.agents:
            env.reset()

    return step


def vecenv_step(task: str, n: int, copies: int = 8, neighbours: int | None = None):
    venv = make_vec_env(task, n_envs=copies, env_kwargs=dict(n_agents=n, max_neighbours=neighbours), seed=0)
    venv.reset()
    actions = _action_pool(venv.num_envs)
    counter = iter(range(10**12))
    return lambda: venv.step(actions[next(counter) % len(actions)])


def raw_numpy_step(n: int, copies: int, dt: float = 0.1, v_max: float = 1.0, visual_range: float = 1.0):
    """Rendezvous dynamics, observations and reward for ``copies`` envs as batched numpy."""
    rng = np.random.default_rng(0)
    pos = rng.uniform(-1, 1, (copies, n, 2))
    head = np.tile([1.0, 0.0], (copies, n, 1))
    others = np.array([[j for j in range(n) if j != i] for i in range(n)]).reshape(n, n - 1)
    iu, ju = np.triu_indices(n, 1)
    state = {"pos": pos, "head": head}

    actions = _action_pool(copies * n).reshape(-1, copies, n, 2).astype(np.float64)
    counter = iter(range(10**12))

    def step():
        a = np.clip(actions[next(counter) % len(actions)], -v_max, v_max)
        state["pos"] = p = state["pos"] + a * dt
        speed = np.linalg.norm(a, axis=-1, keepdims=True)
        state["head"] = h = np.where(speed > 1e-9, a / np.maximum(speed, 1e-12), state["head"])
        rel = p[:, others] - p[:, :, None]
        d = np.linalg.norm(rel, axis=-1)
        inv = 1.0 / np.maximum(d, 1e-12)
        cos = (h[:, :, None, 0] * rel[..., 0] + h[:, :, None, 1] * rel[..., 1]) * inv
        sin = (h[:, :, None, 0] * rel[..., 1] - h[:, :, None, 1] * rel[..., 0]) * inv
        present = (d <= visual_range)[..., None]
        slots = np.concatenate([present, rel, a[:, others], d[..., None], cos[..., None], sin[..., None]], -1) * present
        obs = np.concatenate([p, a, slots.reshape(copies, n, -1)], -1).astype(np.float32)
        reward = -np.linalg.norm(p[:, iu] - p[:, ju], axis=-1).sum(-1) - 0.1 * speed.sum((1, 2))
        return obs, reward

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=1.0, help="time per measurement")
    args = parser.parse_args()
    print(
        f"{'task':<20} {'N':>3} {'pettingzoo':>12} {'raw x1':>12} {'pz/raw':>7} "
        f"{'vecenv x8':>12} {'raw x8':>12} {'vec/raw':>7}"
    )
    for task in TASKS:
        for n in (4, 16):
            pz = _rate(pettingzoo_step(task, n), n, args.seconds)
            raw1 = _rate(raw_numpy_step(n, 1), n, args.seconds)
            vec = _rate(vecenv_step(task, n), 8 * n, args.seconds)
            raw8 = _rate(raw_numpy_step(n, 8), 8 * n, args.seconds)
            print(
                f"{task:<20} {n:>3} {pz:>12,.0f} {raw1:>12,.0f} {pz / raw1:>7.2f} "
                f"{vec:>12,.0f} {raw8:>12,.0f} {vec / raw8:>7.2f}"
            )
    print("agent-steps/s; raw = batched-numpy Rendezvous step without the PettingZoo/SuperSuit layers")


if __name__ == "__main__":
    main()

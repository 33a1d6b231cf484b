"""HEPN on your own PettingZoo env: declare what the observation columns are, then train as usual.

The env below is written here and knows nothing of this project: N robots share N beacons, each
robot observes ``[own position, own velocity, every beacon relative to it, every other robot
relative to it (position, then velocity)]`` and commands a planar velocity. A
:class:`~envs.layout.DeclaredLayout` names those columns; ``make_vec_env(..., layout=...)`` wraps the
env so that every policy of sb3-hepn (HEPN, EGNN, the MLP) reads it, with the centralised critic.

python examples/your_own_env.py                  # about three minutes on 2 CPU cores
python examples/your_own_env.py --steps 2000     # a quick smoke run
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from envs.layout import DeclaredLayout, Slot
from sb3_hepn import HEPNPPO, evaluate_policy, make_vec_env


class Beacons(ParallelEnv):
    """N robots cover N beacons: the team reward is ``-sum_b min_i ||x_i - x_b||`` per step, minus
    1 per pair of robots closer than ``2 * radius``. Commands are velocities in the unit disc's box.

    :param n_agents: N
    :param max_cycles: steps per episode
    :param dt: seconds per step
    """

    metadata = {"name": "beacons_v0", "render_modes": []}

    def __init__(self, n_agents: int = 3, max_cycles: int = 50, dt: float = 0.1, radius: float = 0.1) -> None:
        self.n, self.max_cycles, self.dt, self.radius = n_agents, max_cycles, dt, radius
        self.render_mode = None
        self.possible_agents = [f"robot_{i}" for i in range(n_agents)]
        self.agents: list[str] = []
        size = 4 + 2 * n_agents + 4 * (n_agents - 1)
        self._obs_space = spaces.Box(-np.inf, np.inf, (size,), dtype=np.float32)
        self._act_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.rng = np.random.default_rng()

    def observation_space(self, agent: str) -> spaces.Box:
        return self._obs_space  # one object for every agent

    def action_space(self, agent: str) -> spaces.Box:
        return self._act_space

    def _observations(self) -> dict[str, np.ndarray]:
        rows = {}
        for i, agent in enumerate(self.possible_agents):
            others = [j for j in range(self.n) if j != i]
            rows[agent] = np.concatenate(
                [
                    self.pos[i],
                    self.vel[i],
                    (self.beacons - self.pos[i]).ravel(),
                    (self.pos[others] - self.pos[i]).ravel(),
                    (self.vel[others] - self.vel[i]).ravel(),
                ]
            ).astype(np.float32)
        return rows

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.pos = self.rng.uniform(-1, 1, (self.n, 2))
        self.vel = np.zeros((self.n, 2))
        self.beacons = self.rng.uniform(-1, 1, (self.n, 2))
        self.steps = 0
        self.agents = list(self.possible_agents)
        return self._observations(), {a: {} for a in self.agents}

    def step(self, actions: dict[str, np.ndarray]):
        self.vel = np.clip(np.stack([actions[a] for a in self.agents]), -1.0, 1.0)
        self.pos = self.pos + self.vel * self.dt
        self.steps += 1
        cover = np.linalg.norm(self.beacons[:, None] - self.pos[None], axis=-1).min(1).sum()
        gaps = np.linalg.norm(self.pos[:, None] - self.pos[None], axis=-1)
        collisions = np.triu(gaps < 2 * self.radius, k=1).sum()
        reward = float(-cover - collisions)
        done = self.steps >= self.max_cycles
        obs = self._observations()
        rewards = {a: reward for a in self.agents}
        terminations = {a: False for a in self.agents}
        truncations = {a: done for a in self.agents}
        infos = {a: {} for a in self.agents}
        if done:
            self.agents = []
        return obs, rewards, terminations, truncations, infos


def beacons_layout(n_agents: int) -> DeclaredLayout:
    """What the columns of a :class:`Beacons` row are (column indices of one row)."""
    beacons = tuple(Slot("pool", (4 + 2 * k, 5 + 2 * k)) for k in range(n_agents))
    first = 4 + 2 * n_agents  # the other robots' positions, then their velocities
    vel = first + 2 * (n_agents - 1)
    robots = tuple(
        Slot("agent", (first + 2 * k, first + 2 * k + 1), rel_vel=(vel + 2 * k, vel + 2 * k + 1))
        for k in range(n_agents - 1)
    )
    return DeclaredLayout(obs_dim=4 + 2 * n_agents + 4 * (n_agents - 1), slots=robots + beacons,
                          position=(0, 1), velocity=(2, 3))  # fmt: skip


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=150_000, help="training budget in agent-steps")
    parser.add_argument("--n-agents", type=int, default=3)
    parser.add_argument("--out", default="runs/your_own_env", help="folder for the model")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    out = Path(args.out)

    def make(n_envs: int = 4, seed: int = 0):
        layout = beacons_layout(args.n_agents)
        return make_vec_env(Beacons, n_envs, dict(n_agents=args.n_agents), seed=seed, layout=layout)

    venv = make()
    model = HEPNPPO("HEPNPolicy", venv, n_steps=50, seed=0)  # the graph layout comes from the VecEnv
    model.learn(args.steps)
    model.save(out / "model.zip")  # the declared layout is saved with the policy

    loaded = HEPNPPO.load(out / "model.zip", env=make(n_envs=2, seed=100))
    assert loaded.policy.layout.declared == beacons_layout(args.n_agents)
    trained, _ = evaluate_policy(loaded, make(n_envs=2, seed=100), n_eval_episodes=10)
    random, _ = evaluate_policy(RandomCommands(), make(n_envs=2, seed=100), n_eval_episodes=10)
    print(f"team return over 10 episodes: trained {trained:.1f}, random commands {random:.1f}")
    return {"trained": trained, "random": random}


class RandomCommands:
    """Uniformly random commands, with SB3's ``predict`` (the baseline of the evaluation)."""

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)

    def predict(self, obs: np.ndarray, state=None, episode_start=None, deterministic: bool = True):
        return self.rng.uniform(-1, 1, (len(obs), 2)).astype(np.float32), None


if __name__ == "__main__":
    main()

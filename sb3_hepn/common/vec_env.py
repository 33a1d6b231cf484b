"""SB3 ``VecEnv`` of parameter-sharing agents: SuperSuit flattening behind our own adapter.

SuperSuit's ``pettingzoo_env_to_vec_env_v1`` turns one ``ParallelEnv`` into a vector of its
agents and ``concat_vec_envs_v1`` stacks copies of it. :class:`SwarmVecEnv` puts the SB3
``VecEnv`` API on top and fixes what breaks when SB3 meets SuperSuit: working seeds (copy ``k`` gets
``seed + k``), ``TimeLimit.truncated`` for bootstrapping at the time limit, per-row info
dicts, ``get_attr`` / ``env_method`` / ``render_mode``, bool dones, and one team episode
record per episode instead of one per agent.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import supersuit as ss
from pettingzoo import ParallelEnv
from pettingzoo.utils.wrappers import BaseParallelWrapper
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvObs, VecEnvStepReturn

from envs import REGISTRY, make_parallel_env
from envs.declared import DeclaredEnv
from envs.layout import DeclaredLayout, ObservationLayout
from sb3_hepn.common.wrappers import REWARD_CREDITS, CentralisedCriticWrapper, DifferenceRewardWrapper


def _holder_of(env: ParallelEnv, name: str) -> ParallelEnv:
    """The layer of a wrapped ``ParallelEnv`` that holds attribute ``name`` itself (outermost
    first), else the base env: a wrapper's ``__getattr__`` reads through to the env it wraps,
    so setting on the wrapper would only shadow the env's value."""
    layer = env
    while isinstance(layer, BaseParallelWrapper) and name not in vars(layer) and not hasattr(type(layer), name):
        layer = layer.env
    return layer


class SwarmVecEnv(VecEnv):
    """SB3 ``VecEnv`` over ``n_copies`` copies of a ``ParallelEnv`` with ``n_agents`` agents.

    Row ``k * n_agents + i`` is agent ``i`` of copy ``k``. Every agent of a copy finishes at
    the same step (our tasks never remove agents), and the copy then resets itself.

    Team statistics: when a copy's episode ends, the info of its first row (agent 0) gets
    ``info["episode"] = {"r": team return, "l": length, "t": seconds}``, where the team return
    is the sum over steps of the mean reward of the copy's agents (for our shared team rewards,
    the sum of ``R``), or of their infos' ``team_reward`` where the env gives each agent another
    reward (:class:`~sb3_hepn.common.wrappers.DifferenceRewardWrapper`). SB3 logs this as
    ``rollout/ep_rew_mean``. Don't wrap this env in ``VecMonitor``: that would count each agent
    as an episode.

    :param par_env: the ``ParallelEnv`` to copy (copies are made with cloudpickle)
    :param n_copies: number of copies
    :param num_cpus: worker processes for SuperSuit (0 = all copies in this process; then
        ``get_attr``, ``set_attr`` and ``env_method`` reach each copy)
    """

    def __init__(self, par_env: ParallelEnv, n_copies: int, num_cpus: int = 0) -> None:
        if not isinstance(n_copies, (int, np.integer)) or n_copies < 1:
            raise ValueError(f"n_envs must be an integer >= 1, got {n_copies!r}")
        self.n_agents = len(par_env.possible_agents)
        self.n_copies = int(n_copies)
        self.num_cpus = int(num_cpus)
        markov = ss.pettingzoo_env_to_vec_env_v1(par_env)
        self.venv = ss.concat_vec_envs_v1(markov, self.n_copies, num_cpus=self.num_cpus, base_class="gymnasium")
        first = par_env.possible_agents[0]
        self.render_mode = par_env.unwrapped.render_mode
        super().__init__(self.n_copies * self.n_agents, par_env.observation_space(first), par_env.action_space(first))
        self.render_mode = par_env.unwrapped.render_mode
        self.layout: ObservationLayout = getattr(par_env, "layout", None) or ObservationLayout(
            actor=par_env.observation_layout, declared=getattr(par_env, "declared", None)
        )
        self._base_seed: int | None = None
        self._actions: np.ndarray | None = None
        self._team_return = np.zeros(self.n_copies)
        self._team_length = np.zeros(self.n_copies, dtype=np.int64)
        self._start = time.time()

    # ------------------------------------------------------------------ seeding and reset
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Seed the next :meth:`reset`: copy ``k`` is reset with ``seed + k``."""
        if seed is None:
            seed = int(np.random.SeedSequence().generate_state(1)[0] >> 1)
        self._base_seed = int(seed)
        return [self._base_seed + row // self.n_agents for row in range(self.num_envs)]

    def reset(self) -> VecEnvObs:
        if self._base_seed is None:
            self.seed(None)  # copies are clones: without distinct seeds they would start identical
        obs, _ = self.venv.reset(seed=self._base_seed)
        self._base_seed = None
        self._reset_seeds()
        self._team_return[:] = 0.0
        self._team_length[:] = 0
        return obs

    # ------------------------------------------------------------------ stepping
    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, terminations, truncations, raw_infos = self.venv.step(self._actions)
        terminations = np.asarray(terminations, dtype=bool)
        truncations = np.asarray(truncations, dtype=bool)
        dones = terminations | truncations
        infos = [dict(info) for info in raw_infos]
        # the team's reward: the agents' mean reward, or the team reward beside each agent's own
        shared = [info.get("team_reward", reward) for info, reward in zip(infos, rewards)]
        team_reward = np.asarray(shared, dtype=np.float64).reshape(self.n_copies, self.n_agents).mean(axis=1)
        self._team_return += team_reward
        self._team_length += 1
        for row in np.flatnonzero(dones):
            infos[row]["TimeLimit.truncated"] = bool(truncations[row] and not terminations[row])
            if "terminal_observation" not in infos[row]:
                raise RuntimeError("SuperSuit did not provide the terminal observation of a finished episode")
        for copy in np.flatnonzero(dones.reshape(self.n_copies, self.n_agents).any(axis=1)):
            infos[copy * self.n_agents]["episode"] = {
                "r": float(self._team_return[copy]),
                "l": int(self._team_length[copy]),
                "t": round(time.time() - self._start, 6),
            }
            self._team_return[copy] = 0.0
            self._team_length[copy] = 0
        return obs, np.asarray(rewards, dtype=np.float32), dones, infos

    # ------------------------------------------------------------------ attributes
    def _copies(self, indices: VecEnvIndices) -> list[ParallelEnv]:
        if self.num_cpus >= 2:
            raise NotImplementedError("get_attr/set_attr/env_method need num_cpus=0 (copies in this process)")
        rows = self._get_indices(indices)
        return [self.venv.vec_envs[row // self.n_agents].par_env for row in rows]

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        if attr_name == "render_mode":
            return [self.render_mode] * len(list(self._get_indices(indices)))
        return [getattr(env, attr_name) for env in self._copies(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set ``attr_name`` where each copy holds it: the outermost wrapper that has it as its
        own, else the base env (gymnasium's ``set_wrapper_attr``, as SB3's ``DummyVecEnv`` does)."""
        for env in self._copies(indices):
            setattr(_holder_of(env, attr_name), attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        return [getattr(env, method_name)(*method_args, **method_kwargs) for env in self._copies(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        from stable_baselines3.common.monitor import Monitor

        if wrapper_class is Monitor:  # what SB3's evaluate_policy, EvalCallback and VecMonitor ask
            warnings.warn(
                "this VecEnv has one row per agent, so SB3's episode statistics (evaluate_policy, EvalCallback, "
                "VecMonitor) count every agent as an episode; it reports team episodes itself (info['episode'] on "
                "each team's first row): use sb3_hepn.evaluate_policy and sb3_hepn.EvalCallback",
                UserWarning,
                stacklevel=2,
            )
        return [False] * len(list(self._get_indices(indices)))

    def get_images(self) -> Sequence[np.ndarray | None]:
        """One frame per row: the frame of the row's copy."""
        frames = [env.render() for env in self._copies(range(0, self.num_envs, self.n_agents))]
        return [frames[row // self.n_agents] for row in range(self.num_envs)]

    def render(self, mode: str | None = None) -> np.ndarray | None:
        """The first copy's frame (``rgb_array``), or draw it (``human``)."""
        return self.venv.render()

    def close(self) -> None:
        self.venv.close()


def make_vec_env(
    task: str | Callable[..., ParallelEnv],
    n_envs: int = 1,
    env_kwargs: dict[str, Any] | None = None,
    seed: int | None = None,
    centralised_critic: bool = True,
    num_cpus: int = 0,
    layout: DeclaredLayout | None = None,
    action: Any = "velocity",
    reward_credit: str = "team",
) -> SwarmVecEnv:
    """Build the SB3 ``VecEnv`` of ``n_envs`` copies of a swarm task.

    :param task: a task name (a key of ``envs.REGISTRY``) or a function returning a ``ParallelEnv``:
        a swarm env, or any ``ParallelEnv`` when ``layout`` declares its observations
    :param n_envs: number of env copies; the VecEnv has ``n_envs * n_agents`` rows
    :param env_kwargs: constructor arguments of the task
    :param seed: if given, copy ``k`` is reset with ``seed + k`` at the first reset
    :param centralised_critic: append the agent-specific global state to each row
        (:class:`sb3_hepn.CentralisedCriticWrapper`)
    :param num_cpus: SuperSuit worker processes (0: in this process)
    :param layout: the :class:`~envs.layout.DeclaredLayout` of an outside env's observations: the env
        is wrapped in :class:`~envs.declared.DeclaredEnv` (``None``: the env is a swarm env already)
    :param action: with ``layout``, the action adapter (``"velocity"``, ``"mpe"`` or an instance)
    :param reward_credit: what each agent's row is rewarded with (:data:`~sb3_hepn.common.wrappers.REWARD_CREDITS`):
        ``"team"``, the task's team reward, or ``"difference"``, its difference reward
        (:class:`~sb3_hepn.common.wrappers.DifferenceRewardWrapper`; the team return is still recorded)
    """
    if reward_credit not in REWARD_CREDITS:
        raise ValueError(f"reward_credit must be one of {REWARD_CREDITS}, got {reward_credit!r}")
    env_kwargs = dict(env_kwargs or {})
    if isinstance(task, str):
        if task not in REGISTRY:
            raise ValueError(f"task must be one of {tuple(REGISTRY)}, got {task!r}")
        par_env = make_parallel_env(task, **env_kwargs)
    elif callable(task):
        par_env = task(**env_kwargs)
    else:
        raise ValueError(f"task must be a task name or a callable, got {task!r}")
    if not hasattr(par_env.unwrapped, "render_mode"):
        raise ValueError(
            f"env: {type(par_env.unwrapped).__name__} has no render_mode (PettingZoo's API): set it, e.g. None"
        )
    if layout is not None:
        par_env = DeclaredEnv(par_env, layout, action)
    if reward_credit == "difference":
        par_env = DifferenceRewardWrapper(par_env)
    if centralised_critic:
        par_env = CentralisedCriticWrapper(par_env)
    venv = SwarmVecEnv(par_env, n_envs, num_cpus=num_cpus)
    if seed is not None:
        venv.seed(seed)
    return venv

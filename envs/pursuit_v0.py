"""Pursuit: the agents chase one evading prey (supplement 4.3, 4.4).

Team reward ``R = - min_i d_ie`` (distance from the prey to its nearest pursuer, after the
move). The episode terminates when that distance falls below ``capture_radius`` (if
``terminate_on_capture``), so a faster capture also means a higher return.

Prey behaviour (defaults chosen so that capture is possible and comes sooner with
coordination): with ``prey_policy="flee"`` the prey runs at ``prey_speed`` away from the
pursuers that are within ``prey_sense_range``, along ``sum_j (p - x_j) / ||p - x_j||^2``
(closer pursuers push harder), and stands still when none is near. Its default speed is
0.9 times the pursuers' ``min(v_max)``: a single pursuer closes the gap slowly (a tenth of
its speed), while pursuers that come from several sides cancel its escape direction and
catch it much sooner. A prey at least as fast as every pursuer in a world without walls
could flee forever, and a prototype with a 1.3x faster prey was not learnable. ``"random"``
moves at ``prey_speed`` in a random direction each step; ``"static"`` never moves.

The prey is observed at any distance by default (``prey_visual_range=inf``), as the
supplement's observation always holds the prey terms ``(d_ie, cos, sin)``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pettingzoo.utils.conversions import parallel_to_aec

from envs.engine import SwarmEnv, sample_spawn
from envs.kernels import distances_to, flee_velocity
from envs.validation import MAGNITUDE_LIMIT, NON_NEGATIVE, check_bool, check_choice, check_limit, check_real

PREY_POLICIES = ("flee", "random", "static")


class PursuitEnv(SwarmEnv):
    """Pursuit task.

    :param prey_speed: prey speed, ``None`` (``0.9 * min(v_max)``) or a real in ``[0, 1e6]``;
        the prey's position bound ``R + max_cycles * dt * prey_speed`` (``R`` the engine's
        :attr:`~envs.engine.SwarmEnv.start_bound`) must not exceed 1e6. Its velocity is observed
        within ``prey_speed`` per axis. The reward is then bounded by the sum of the agents' and
        the prey's position bounds (at most 2e6)
    :param prey_policy: ``"flee"``, ``"random"`` or ``"static"``
    :param prey_sense_range: the prey reacts to pursuers closer than this; positive or ``inf``
    :param capture_radius: capture distance, positive
    :param terminate_on_capture: end the episode at capture (a ``bool``)
    :param prey_visual_range: range at which agents observe the prey; positive or ``inf``
    :param kwargs: the engine's arguments (see :class:`envs.engine.SwarmEnv`)
    """

    metadata = {**SwarmEnv.metadata, "name": "pursuit_v0"}
    entity_types = ("prey",)
    option_keys = ("prey_position", "prey_velocity")
    metric_summaries = {"captured": "capture_rate"}

    def __init__(
        self,
        prey_speed: float | None = None,
        prey_policy: str = "flee",
        prey_sense_range: float = 1.0,
        capture_radius: float = 0.1,
        terminate_on_capture: bool = True,
        prey_visual_range: float = np.inf,
        **kwargs,
    ) -> None:
        self.prey_speed = None if prey_speed is None else check_real("prey_speed", prey_speed, NON_NEGATIVE)
        self.prey_policy = check_choice("prey_policy", prey_policy, PREY_POLICIES)
        self.prey_sense_range = check_real("prey_sense_range", prey_sense_range, allow_inf=True)
        self.capture_radius = check_real("capture_radius", capture_radius)
        self.terminate_on_capture = check_bool("terminate_on_capture", terminate_on_capture)
        self.prey_visual_range = check_real("prey_visual_range", prey_visual_range, allow_inf=True)
        super().__init__(**kwargs)

    def _resolve_task_defaults(self) -> None:
        if self.prey_speed is None:
            self.prey_speed = 0.9 * float(self.v_max.min())

    def _check_limits(self) -> None:
        super()._check_limits()
        check_limit(
            "prey_speed, spawn_radius, max_cycles, dt, v_max",
            "the prey's position bound R + max_cycles * dt * prey_speed",
            self.position_bound("prey"),
            MAGNITUDE_LIMIT,
        )

    def _velocity_bound(self, node_type: str) -> tuple[np.ndarray, float]:
        if node_type == "prey":
            return np.full(2, self.prey_speed), self.prey_speed
        return super()._velocity_bound(node_type)

    def reward_bound(self) -> float:
        """The agents' plus the prey's position bound: the largest pursuer-prey distance."""
        return self.position_bound("agent") + self.position_bound("prey")

    @property
    def prey_position(self) -> np.ndarray:
        """``(2,)`` prey position."""
        return self.entity_positions[0]

    @property
    def prey_velocity(self) -> np.ndarray:
        """``(2,)`` prey velocity."""
        return self.entity_velocities[0]

    @property
    def required_state(self) -> tuple[str, ...]:
        """The prey's position (see :attr:`envs.engine.SwarmEnv.required_state`)."""
        return ("prey_position",)

    def nearest_distance(self) -> float:
        """``min_i d_ie``, the distance from the prey to its nearest pursuer."""
        return float(distances_to(self.agent_positions, self.entity_positions[0]).min())

    def _range_of(self, node_type: str) -> float:
        return self.prey_visual_range if node_type == "prey" else self.visual_range

    def _spawn_entities(self, options: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        default = sample_spawn(self._rng, 1, self.spawn_radius, self.spawn, self.spawn_angle)[0]
        pos = self._option_positions(options, "prey_position", (2,), default)
        vel = self._option_velocities(options, "prey_velocity", (2,), "prey")
        return pos[None].copy(), vel[None].copy()

    def _move_entities(self) -> None:
        if self.prey_policy == "flee":
            velocity = flee_velocity(
                self.entity_positions[0], self.agent_positions, self.prey_sense_range, self.prey_speed
            )
        elif self.prey_policy == "random":
            phi = self._rng.uniform(-np.pi, np.pi)
            velocity = self.prey_speed * np.array([np.cos(phi), np.sin(phi)])
        else:
            velocity = np.zeros(2)
        self.entity_velocities = velocity[None]
        self.entity_positions = self.entity_positions + velocity[None] * self.dt
        self._nearest_distance = self.nearest_distance()

    def _reward(self, action: np.ndarray) -> float:
        return -self._nearest_distance

    def _terminated(self) -> bool:
        return self.terminate_on_capture and bool(self._nearest_distance < self.capture_radius)

    def step_metrics(self) -> dict[str, float]:
        """``prey_distance``: the distance from the prey to its nearest pursuer.

        :return: the per-step value
        """
        return {"prey_distance": self.nearest_distance()}

    def episode_metrics(self, trace: dict[str, np.ndarray]) -> dict[str, float]:
        """``final_prey_distance``, ``min_prey_distance`` over the steps, and ``captured`` (1 if
        that minimum fell below ``capture_radius``, else 0; its mean is the ``capture_rate``).

        :param trace: the episode's ``prey_distance`` values
        :return: the three metrics
        """
        distances = trace["prey_distance"]
        return {
            "final_prey_distance": float(distances[-1]),
            "min_prey_distance": float(distances.min()),
            "captured": float(distances.min() < self.capture_radius),
        }


def parallel_env(**kwargs) -> PursuitEnv:
    """The Pursuit task as a PettingZoo ``ParallelEnv``."""
    return PursuitEnv(**kwargs)


def env(**kwargs):
    """The Pursuit task as a PettingZoo ``AECEnv``."""
    return parallel_to_aec(parallel_env(**kwargs))

"""GCS (Ruan et al., AAMAS 2022): a graph generator and a graph-based coordinated policy, in MAPPO.

GCS factorises the team's joint policy into a *graph generator*, which outputs a directed acyclic
graph (DAG) over the agents, and a *coordinated policy*: every agent acts after its parents in
the DAG and conditions on their actions. docs/method.md ("GCS") describes the method as built
here and every adaptation to our continuous velocity actions and to CTDE; in short:

- :class:`~sb3_hepn.nn.dag.DAGGenerator` reads the local observations of the team's N agents
  (each with its index) and outputs edge probabilities ``q`` and agent priorities ``r``;
- edges are drawn ``E_ij = [u_ij < q_ij]`` with uniforms ``u`` computed from the team state
  (:func:`~sb3_hepn.nn.dag.state_uniforms`, so that training draws the rollout's DAG again),
  or ``E_ij = [q_ij > 1/2]`` for deterministic actions, kept where ``r_i > r_j`` (a DAG) and
  cut to at most ``max_depth`` decision levels (:func:`~sb3_hepn.nn.dag.acyclic_structure`);
- agent j's Gaussian mean is ``head([MLP(o_j), (s_ij, s_ij * clip(a_i)) for each other agent i])``
  with ``s_ij`` = 1 for its parents, 0 otherwise: MAPPO's MLP actor, with the parents' executed
  commands at the action head as in the authors' code;
- rollouts act level by level (one pass of the head per level, all teams at once); training
  evaluates every row in one pass with the stored actions of its parents (teacher forcing), so
  a row's log-probability is its conditional and a team's sum is the joint log-probability;
- the generator learns from the PPO loss through a straight-through estimator on the drawn
  edges, and its order from the constraints on ``P~ = stopgrad(q) sigmoid((r_i - r_j) / 0.1)``:
  ``dag_coef * (tr(e^{P~ o P~}) - N)`` (NOTEARS) plus ``depth_coef * sum(P~^D) / N`` (chains
  longer than the depth bound), reported as ``dag_loss`` and ``depth_loss``.

The critic is MAPPO's MLP on the global part, row by row. Execution needs whole teams: the DAG
is a function of all N local observations, and an agent needs its parents' actions
(:func:`sb3_hepn.deploy.onnx_export.export_gcs_onnx` lists what a deployment needs).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import Tensor, nn

from envs.layout import GraphLayout, ObservationLayout
from sb3_hepn.nn.dag import (
    DAGGenerator,
    GeneratorOutput,
    acyclic_structure,
    dagness,
    depth_excess,
    priority_order,
    state_uniforms,
)
from sb3_hepn.policies.base import PolicyEvaluation, merge_losses
from sb3_hepn.policies.mlp import MAPPOMlpPolicy
from sb3_hepn.policies.team_critic import check_team_rows, team_size_of

__all__ = ["GCSActor", "GCSPolicy"]

#: what :func:`sb3_hepn.deploy.onnx_export.export_gcs_onnx` can write
ONNX_PARTS = ("team", "actor", "generator")


class GCSActor(nn.Module):
    """GCS's actor: the graph generator and the coordinated policy of whole teams of local rows.

    Rows come in whole teams, in agent order: row ``k * N + a`` is agent ``a`` of team ``k`` (the
    order of :func:`~sb3_hepn.make_vec_env`'s rows). :meth:`forward` is the deterministic team
    decision (the contract of :class:`~sb3_hepn.policies.base.MAPPOPolicy`'s actor: local rows in,
    means out); :meth:`decide` also samples; :meth:`conditional_means` is the training pass.

    :param body: MAPPO's MLP on a local row (``LayerNorm`` and the hidden layers)
    :param body_dim: the width of ``body``'s output
    :param layout: the local (actor) graph part; its first ``N - 1`` slots are the other agents
    :param action_space: the agents' action box (parents' actions enter clipped to it)
    :param hidden_dim: width of the generator's agent embeddings
    :param message_dim: width of the generator decoder's pairwise layer
    :param n_layers: attention blocks of the generator's encoder
    :param max_depth: D, the most decision levels (agents on one chain of decisions)
    :param dag_coef: the DAGness loss ``tr(e^{P~ o P~}) - N`` is computed when it is > 0
    :param depth_coef: the depth loss ``sum(P~^D) / N`` is computed when it is > 0
    :param ortho_init: orthogonal initialisation of the action head (gain 0.01, as MAPPO's)
    """

    def __init__(
        self,
        body: nn.Module,
        body_dim: int,
        layout: GraphLayout,
        action_space: spaces.Box,
        hidden_dim: int = 64,
        message_dim: int = 16,
        n_layers: int = 2,
        max_depth: int = 3,
        dag_coef: float = 1.0,
        depth_coef: float = 1.0,
        ortho_init: bool = True,
    ) -> None:
        super().__init__()
        n = team_size_of(layout)
        if set(layout.slot_types[: n - 1]) - {"agent"}:
            raise ValueError(f"the local layout must list the other agents first, got {layout.slot_types}")
        self.layout, self.n_agents, self.max_depth = layout, n, int(max_depth)
        self.dag_coef, self.depth_coef = float(dag_coef), float(depth_coef)
        self.action_dim = int(np.prod(action_space.shape))
        self.body = body
        self.head = nn.Linear(body_dim + (n - 1) * (1 + self.action_dim), self.action_dim)
        if ortho_init:
            nn.init.orthogonal_(self.head.weight, gain=0.01)
            nn.init.zeros_(self.head.bias)
        self.generator = DAGGenerator(layout.size, n, hidden_dim, message_dim, n_layers)
        self.register_buffer("low", th.as_tensor(action_space.low, dtype=th.float32), persistent=False)
        self.register_buffer("high", th.as_tensor(action_space.high, dtype=th.float32), persistent=False)
        # slot m of agent j's local view is agent others[j, m] (the other agents in index order)
        others = th.tensor([[m + (m >= j) for m in range(n - 1)] for j in range(n)], dtype=th.long).reshape(n, n - 1)
        self.register_buffer("select", nn.functional.one_hot(others, n).float(), persistent=False)  # (N, N-1, N)

    # ------------------------------------------------------------------ pieces
    def teams(self, local: Tensor) -> Tensor:
        """``(T * N, D)`` local rows -> ``(T, N, D)`` teams (``ValueError`` unless whole teams)."""
        if local.dim() != 2 or local.shape[-1] != self.layout.size:
            raise ValueError(f"expected local rows (B, {self.layout.size}), got {tuple(local.shape)}")
        if local.shape[0] % self.n_agents:
            raise ValueError(
                f"GCS decides for whole teams: {local.shape[0]} rows are not whole teams of {self.n_agents} "
                "agents (row k*N + a must be agent a of team k)"
            )
        return local.reshape(-1, self.n_agents, self.layout.size)

    def graph(self, teams: Tensor, sample: bool) -> tuple[GeneratorOutput, Tensor, Tensor]:
        """The generator's output and the decision structure of each team.

        Edges ``E_ij = [u_ij < q_ij]`` (``sample``, with the team state's uniforms
        :func:`~sb3_hepn.nn.dag.state_uniforms`) or ``[q_ij > 1/2]``, masked to the priority order
        (a DAG), then to at most ``max_depth`` levels (:func:`~sb3_hepn.nn.dag.acyclic_structure`).

        :param teams: ``(T, N, D)`` local rows
        :param sample: draw the edges (rollouts, training), else the deterministic structure
        :return: the :class:`~sb3_hepn.nn.dag.GeneratorOutput`; the structure ``S`` ``(T, N, N)``,
            exactly 0/1 in value (``S_ij = 1``: i is a parent of j), whose gradient is that of the
            soft adjacency ``P`` on the edges that the order and the levels allow (straight-through);
            the levels ``(T, N)``
        """
        out = self.generator(teams)
        with th.no_grad():
            order = priority_order(out.priority)
            if sample:
                noise = state_uniforms(teams[..., :4].flatten(-2), self.n_agents).to(out.edge.dtype)
                edges = (noise < out.edge).to(out.edge.dtype) * order
            else:
                edges = (out.edge > 0.5).to(out.edge.dtype) * order
            structure, level = acyclic_structure(edges, self.max_depth, out.adjacency)
            allowed = (level[..., :, None] < level[..., None, :]).to(edges.dtype) * order
        probs = out.adjacency
        return out, structure + allowed * (probs - probs.detach()), level

    def parent_features(self, structure: Tensor, actions: Tensor) -> Tensor:
        """``(T, N, (N - 1) (1 + A))``: for each agent, per other-agent slot of its local view, the
        parent indicator ``s`` and ``s`` times that agent's action clipped to the box (0 for a
        non-parent, whatever its action)."""
        executed = th.minimum(th.maximum(actions, self.low.to(actions.dtype)), self.high.to(actions.dtype))
        select = self.select.to(actions.dtype)
        weight = th.einsum("tij,jmi->tjm", structure, select)  # (T, N, N-1)
        commands = th.einsum("jmi,tia->tjma", select, executed)  # (T, N, N-1, A)
        return th.cat([weight[..., None], weight[..., None] * commands], -1).flatten(-2)

    def means(self, features: Tensor, structure: Tensor, actions: Tensor) -> Tensor:
        """``(T, N, A)`` Gaussian means given the body features ``(T, N, H)``, the structure and
        the (parents') actions ``(T, N, A)``."""
        return self.head(th.cat([features, self.parent_features(structure, actions)], -1))

    # ------------------------------------------------------------------ decisions
    def decide(self, local: Tensor, log_std: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The team decision, level by level: every agent acts after its parents.

        :param local: ``(T * N, D)`` local rows of whole teams
        :param log_std: sample the DAG and Gaussian actions with this log-std; ``None``: the
            deterministic decision (``E = [q > 1/2]``, mean actions)
        :return: actions and their means ``(T * N, A)``, the structure ``(T, N, N)`` and levels ``(T, N)``
        """
        teams = self.teams(local)
        features = self.body(teams)
        _, structure, level = self.graph(teams, sample=log_std is not None)
        actions = th.zeros(*teams.shape[:-1], self.action_dim, dtype=features.dtype, device=features.device)
        means = th.zeros_like(actions)
        for d in range(self.max_depth):  # a bounded loop over levels: the parents of level d are set
            mean = self.means(features, structure, actions)
            acting = (level == d)[..., None]
            action = mean if log_std is None else mean + th.exp(log_std) * th.randn_like(mean)
            actions = th.where(acting, action, actions)
            means = th.where(acting, mean, means)
        return actions.reshape(local.shape[0], -1), means.reshape(local.shape[0], -1), structure.detach(), level

    def forward(self, local: Tensor) -> Tensor:
        """``(T * N, D)`` local rows of whole teams -> ``(T * N, A)`` means of the deterministic decision."""
        return self.decide(local)[1]

    def conditional_means(self, local: Tensor, actions: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """Every row's mean given its parents' actions, in one pass (training), and the generator's losses.

        The structure is the sampled one of the rollouts. With gradients enabled, the losses are
        ``dag_loss = mean h(P~)`` (if ``dag_coef > 0``) and ``depth_loss = mean sum(P~^D) / N`` (if
        ``depth_coef > 0``), unweighted means over the teams (each team has N rows: the mean over
        rows), with ``P~`` the soft adjacency with ``q`` detached
        (:attr:`~sb3_hepn.nn.dag.GeneratorOutput.constrained`).

        :param local: ``(T * N, D)`` local rows of whole teams
        :param actions: ``(T * N, A)`` the actions taken (the parents' enter clipped)
        :return: ``(T * N, A)`` means, and the losses by name
        """
        teams = self.teams(local)
        out, structure, _ = self.graph(teams, sample=True)
        means = self.means(self.body(teams), structure, actions.reshape(*teams.shape[:-1], -1))
        losses: dict[str, Tensor] = {}
        if th.is_grad_enabled() and self.dag_coef > 0:
            losses["dag_loss"] = dagness(out.constrained).mean()
        if th.is_grad_enabled() and self.depth_coef > 0:
            losses["depth_loss"] = depth_excess(out.constrained, self.max_depth).mean()
        return means.reshape(local.shape[0], -1), losses


def _check_int(name: str, value: Any, low: int = 1) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")


class GCSPolicy(MAPPOMlpPolicy):
    """GCS (Ruan et al., AAMAS 2022) trained by :class:`~sb3_hepn.HEPNPPO`: a DAG generator and a
    coordinated MLP actor (:class:`GCSActor`), MAPPO's MLP critic on the global part.

    Rows must come in whole teams, in agent order (row ``k * N + a`` is agent ``a`` of team state
    ``k``, as :func:`~sb3_hepn.make_vec_env` delivers them; checked on the critic part whenever it
    is there): :attr:`team_size` makes ``HEPNPPO`` keep teams together in its minibatches.
    Rollouts sample the DAG and the actions level by level (:meth:`actions_and_log_prob`);
    each row's log-probability is its conditional given its parents' actions, and the team's
    sum is the joint one. ``predict(deterministic=True)`` is the deterministic decision.
    The generator's constraints enter the loss as ``dag_loss`` and ``depth_loss``, weighted by
    ``dag_coef`` and ``depth_coef``.

    :param observation_space: a 1-D ``Box`` of length ``layout.size``
    :param action_space: a 1-D ``Box``
    :param lr_schedule: learning-rate schedule of the actor (generator included)
    :param layout: the observation layout (required; ``venv.layout``)
    :param hidden_dim: width of the generator's agent embeddings
    :param message_dim: width of the generator decoder's pairwise layer (None: ``hidden_dim``)
    :param n_layers: attention blocks of the generator's encoder
    :param max_depth: D, the most decision levels: an agent waits for at most D - 1 others in
        turn (1: no edges, every agent acts alone)
    :param dag_coef: weight of the DAGness loss ``tr(e^{P~ o P~}) - N`` (NOTEARS; ``P~``: the soft
        adjacency with the edge probabilities detached, so that it trains the agents' order)
    :param depth_coef: weight of the depth loss ``sum(P~^D) / N``
    :param kwargs: the arguments of :class:`~sb3_hepn.policies.base.MAPPOMlpPolicy`
        (``net_arch=[128, 128]`` for the actor's body and the critic, ...)
    """

    needs_raw_observations = True  # the row-order check compares positions across rows

    actor: GCSActor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        layout: ObservationLayout | None = None,
        hidden_dim: int = 64,
        message_dim: int | None = 16,
        n_layers: int = 2,
        max_depth: int = 3,
        dag_coef: float = 1.0,
        depth_coef: float = 1.0,
        **kwargs: Any,
    ) -> None:
        _check_int("hidden_dim", hidden_dim)
        _check_int("n_layers", n_layers, 0)
        _check_int("max_depth", max_depth)
        if message_dim is not None:
            _check_int("message_dim", message_dim)
        for name, value in (("dag_coef", dag_coef), ("depth_coef", depth_coef)):
            if not value >= 0:
                raise ValueError(f"{name} must be >= 0, got {value!r}")
        self.hidden_dim, self.message_dim, self.n_layers, self.max_depth = hidden_dim, message_dim, n_layers, max_depth
        self.dag_coef, self.depth_coef = float(dag_coef), float(depth_coef)
        super().__init__(observation_space, action_space, lr_schedule, layout=layout, **kwargs)

    def _build_actor_critic(self) -> tuple[nn.Module, nn.Module]:
        if self.layout.critic is not None and team_size_of(self.layout.critic) != team_size_of(self.layout.actor):
            raise ValueError(
                "GCS conditions each agent on every other agent's command, in agent order, so its local view "
                "must hold one slot per other agent: train it on an env without max_neighbours"
            )
        mlp_actor, critic = super()._build_actor_critic()  # MAPPO's MLPs; the actor's output layer is replaced
        body_dim = self._pi_arch[-1] if self._pi_arch else self.layout.actor.size
        actor = GCSActor(
            mlp_actor[0],
            body_dim,
            self.layout.actor,
            self.action_space,
            self.hidden_dim,
            self.message_dim or self.hidden_dim,
            self.n_layers,
            self.max_depth,
            self.dag_coef,
            self.depth_coef,
            self.ortho_init,
        )
        return actor, critic

    # ------------------------------------------------------------------ teams
    @property
    def team_size(self) -> int:
        """N: the actor decides for whole teams, so the trainer keeps them together."""
        return self.actor.n_agents

    def _check_rows(self, features: th.Tensor, team_size: int | None = None) -> None:
        if team_size is not None and team_size != self.team_size:
            raise ValueError(f"team_size={team_size}, but GCSPolicy's teams have {self.team_size} agents")
        if self.layout.critic is not None:
            check_team_rows(features[:, self._critic_slice], self.layout.critic, self.team_size)

    def _normalized_values_and_losses(
        self, features: th.Tensor, team_size: int | None = None
    ) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        # the MLP critic reads each row alone: whole teams need nothing special
        return super()._normalized_values_and_losses(features, None)

    def auxiliary_loss_weights(self) -> dict[str, float]:
        return {"dag_loss": self.dag_coef, "depth_loss": self.depth_coef}

    # ------------------------------------------------------------------ SB3 entry points
    def actions_and_log_prob(self, obs: th.Tensor, deterministic: bool = False) -> tuple[th.Tensor, th.Tensor]:
        """Sample the teams' DAGs and actions level by level (the mean and ``E = [q > 1/2]`` if
        ``deterministic``); each row's log-probability is its conditional given its parents' actions.

        :param obs: observation rows of whole teams
        :param deterministic: the deterministic decision
        """
        features = self._features(obs)
        self._check_rows(features)
        actions, means, *_ = self.actor.decide(features[:, self._actor_slice], None if deterministic else self.log_std)
        return actions, self._distribution(means).log_prob(actions)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self.actions_and_log_prob(observation, deterministic)[0]  # type: ignore[arg-type]

    def evaluate_actions_normalized(
        self, obs: PyTorchObs, actions: th.Tensor, team_size: int | None = None
    ) -> PolicyEvaluation:
        """Normalised values, and each row's conditional log-likelihood and entropy given the taken
        actions of its parents (the rollout's DAG, drawn again from the team state), the
        conditional means and the generator's losses.

        :param obs: observation rows of whole teams, in agent order
        :param actions: the actions taken
        :param team_size: ``None`` or N (the rows must be whole teams either way)
        """
        features = self._features(obs)
        self._check_rows(features, team_size)
        means, actor_losses = self.actor.conditional_means(features[:, self._actor_slice], actions)
        values, critic_losses = self._normalized_values_and_losses(features)
        distribution = self._distribution(means)
        return PolicyEvaluation(
            values,
            distribution.log_prob(actions),
            distribution.entropy(),
            means,
            merge_losses(actor_losses, critic_losses),
        )

    def predict_local(
        self, observation: np.ndarray | dict[str, np.ndarray], deterministic: bool = True
    ) -> np.ndarray | dict[str, np.ndarray]:
        """Actions from the local observations of whole teams (``(T * N, D)`` rows or a PettingZoo
        dict of one team): the team decision, sampled level by level unless ``deterministic``.
        Clipped to the action space."""
        if isinstance(observation, dict):
            agents = list(observation)
            actions = self.predict_local(np.stack([observation[a] for a in agents]), deterministic)
            return dict(zip(agents, actions))
        rows = np.asarray(observation, dtype=np.float32)
        size = self.layout.actor.size
        if rows.ndim != 2 or rows.shape[-1] != size:
            raise ValueError(f"observation: expected local rows of shape (T * N, {size}), got {rows.shape}")
        self.set_training_mode(False)
        with th.no_grad():
            local = th.as_tensor(rows, device=self.device)
            actions = self.actor.decide(local, None if deterministic else self.log_std)[0].cpu().numpy()
        return np.clip(actions, self.action_space.low, self.action_space.high)

    def decision_graph(self, obs: PyTorchObs, deterministic: bool = False) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """The generator's edge probabilities ``(T, N, N)``, the decision structure ``(T, N, N)``
        (0/1; ``[t, i, j] = 1``: agent i is a parent of agent j) and the levels ``(T, N)`` of
        observation rows of whole teams: the rollouts' (sampled) DAG, or the deterministic one."""
        with th.no_grad():
            teams = self.actor.teams(self._features(obs)[:, self._actor_slice])
            out, structure, level = self.actor.graph(teams, sample=not deterministic)
        return out.adjacency, structure, level


# ---------------------------------------------------------------------- ONNX

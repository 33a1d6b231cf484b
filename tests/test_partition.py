"""The partition options of HEPN (sb3_hepn.nn.hierarchy): symmetries, the partitions they prefer,
padding, ``"none"``, the assignment temperature, the diagnostics, and HEPNPolicy with each option."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from torch import Tensor

from envs.layout import NODE_TYPES
from sb3_hepn import HEPNPPO
from sb3_hepn.common.symmetry import transform_observation
from sb3_hepn.nn import HEPN, soft_assignment
from sb3_hepn.nn import hepn as hepn_module
from sb3_hepn.nn.graph import node_type_indices
from sb3_hepn.nn.hierarchy import (
    PARTITIONS,
    assignment_entropy,
    clusters_used,
    hard_assignment,
    knn_adjacency,
    mincut_loss,
    partition_adjacency,
    partition_loss,
    partition_loss_terms,
    random_partition_like,
    spatial_coherence,
    squared_distances,
    task_adjacency,
)
from sb3_hepn.nn.readout import NeighbourReadout
from sb3_hepn.policies import HEPNPolicy
from sb3_hepn.ppo.ppo import DIAGNOSTIC_ROWS
from tests.helpers import random_orthogonal, rotate, scramble_coord_weights
from tests.test_hepn_policy import _model, _rows
from tests.test_nn import fill_absent_with_garbage, permute_nodes, random_graph

B, M, C, F, HID, K = 8, 7, 2, 5, 16, 3
LOSSES = tuple(p for p in PARTITIONS if p != "none")
AGENT, PREY, POOL, OBSTACLE = range(len(NODE_TYPES))


# ---------------------------------------------------------------- helpers
def random_types(b: int = B, m: int = M, generator: torch.Generator | None = None) -> Tensor:
    """(B, M) random node types; node 0 (the ego) an agent."""
    types = torch.randint(0, len(NODE_TYPES), (b, m), generator=generator)
    types[:, 0] = AGENT
    return types


def random_inputs(seed: int, p_absent: float = 0.3):
    """A random graph, a random soft assignment and random node types (float64)."""
    torch.manual_seed(seed)
    X, H, A, mask = random_graph(B, M, p_absent=p_absent)
    P = soft_assignment(torch.randn(B, M, K, dtype=torch.float64), mask)
    return X[:, :, 0], A, mask, P, random_types()


def loss_of(
    partition: str,
    P: Tensor,
    pos: Tensor,
    A: Tensor,
    mask: Tensor,
    types: Tensor | None,
    sigma: float = 2.0,
    k: int = 2,
) -> Tensor:
    return partition_loss(P, pos, A, mask, sigma, 1.0, "none", partition=partition, node_types=types, k=k)


def hard(labels: list[int] | tuple[int, ...], n_clusters: int) -> Tensor:
    return torch.nn.functional.one_hot(torch.tensor(labels), n_clusters).double()[None]


def hard_losses(
    partition: str, pos: list, types: list[int], true: list[int], n_clusters: int, **kw
) -> tuple[float, list[float]]:
    """The loss of the true hard partition of one graph, and of every other hard partition with
    the same cluster sizes (up to relabelling the clusters: those are the same partition)."""
    pos_t = torch.tensor(pos, dtype=torch.float64)[None]
    m = pos_t.shape[1]
    A = (1 - torch.eye(m, dtype=torch.float64))[None]
    mask = torch.ones(1, m, dtype=torch.bool)
    K = n_clusters
    sizes = sorted(true.count(c) for c in range(K))

    def blocks(labels) -> frozenset:
        return frozenset(frozenset(i for i in range(m) if labels[i] == c) for c in range(K))

    seen, others = {blocks(true)}, []
    for labels in itertools.product(range(K), repeat=m):
        if sorted(labels.count(c) for c in range(K)) != sizes or blocks(labels) in seen:
            continue
        seen.add(blocks(labels))
        others.append(float(loss_of(partition, hard(labels, K), pos_t, A, mask, torch.tensor(types), **kw)))
    assert others, "no other partition of these sizes"
    return float(loss_of(partition, hard(true, K), pos_t, A, mask, torch.tensor(types), **kw)), others


def two_groups(sep: float) -> list[list[float]]:
    """Two groups of 3 nodes, ``sep`` apart, each of radius ~0.1 sep."""
    group = [[0.0, 0.0], [0.1, 0.05], [0.02, 0.12]]
    return [[sep * x, sep * y] for x, y in group] + [[sep * (1 + x), sep * y] for x, y in group]


def make_hepn(partition: str, out: str = "action", seed: int = 0, **kw) -> HEPN:
    torch.manual_seed(seed)
    model = HEPN(F, HID, n_channels=C, n_layers=2, n_clusters=K, out=out, partition=partition, **kw)
    scramble_coord_weights(model)
    return model.double()


# ---------------------------------------------------------------- symmetries
@pytest.mark.parametrize("partition", LOSSES)
@pytest.mark.parametrize("reflection", [False, True])
def test_every_loss_is_invariant_under_o2_translation_and_permutation(partition: str, reflection: bool) -> None:
    pos, A, mask, P, types = random_inputs(1)
    L = loss_of(partition, P, pos, A, mask, types)
    g = torch.Generator().manual_seed(2)
    for _ in range(3):
        Q = random_orthogonal(2, reflection, generator=g)
        t = 5 * torch.randn(1, 1, 2, generator=g, dtype=torch.float64)
        torch.testing.assert_close(loss_of(partition, P, rotate(pos, Q) + t, A, mask, types), L, rtol=1e-12, atol=1e-12)
        perm = torch.cat([torch.zeros(1, dtype=torch.long), 1 + torch.randperm(M - 1, generator=g)])  # absent ones too
        Lp = loss_of(partition, P[:, perm], pos[:, perm], A[:, perm][:, :, perm], mask[:, perm], types[:, perm])
        torch.testing.assert_close(Lp, L, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("partition", PARTITIONS)
@pytest.mark.parametrize("reflection", [False, True])
def test_hepn_with_each_option_is_equivariant_and_its_loss_invariant(partition: str, reflection: bool) -> None:
    torch.manual_seed(3)
    X, H, A, mask = random_graph(B, M)
    types = random_types()
    Q = random_orthogonal(2, reflection)
    t = torch.tensor([3.0, -4.0], dtype=torch.float64)
    actor = make_hepn(partition)
    o = actor(X, H, A, mask, readout_nodes=None, node_types=types)
    Xt = rotate(X, Q)
    Xt[:, :, 0] += t
    o2 = actor(Xt, H, A, mask, readout_nodes=None, node_types=types)
    torch.testing.assert_close(o2.node_action, rotate(o.node_action, Q), rtol=1e-9, atol=1e-9)
    perm = torch.cat([torch.zeros(1, dtype=torch.long), 1 + torch.randperm(M - 1)])
    o3 = actor(*permute_nodes(perm, X, H, A, mask), node_types=types[:, perm])
    torch.testing.assert_close(o3.action, o.action, rtol=1e-9, atol=1e-9)
    if partition == "none":
        assert o.partition_loss is None and o2.partition_loss_per_graph is None
        return
    torch.testing.assert_close(o2.partition_loss_per_graph, o.partition_loss_per_graph, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(o3.partition_loss, o.partition_loss, rtol=1e-9, atol=1e-9)


# ---------------------------------------------------------------- the adjacencies
def test_knn_adjacency_is_the_symmetrised_k_nearest_graph() -> None:
    pos, _, mask, _, _ = random_inputs(4)
    for k in (1, 2, 3, 10):
        A = knn_adjacency(squared_distances(pos, mask), mask, k)
        assert torch.equal(A, A.transpose(1, 2)) and not torch.diagonal(A, dim1=1, dim2=2).any()
        expected = torch.zeros_like(A)
        for b in range(B):  # reference, node by node
            present = torch.nonzero(mask[b]).flatten().tolist()
            for i in present:
                others = sorted((float((pos[b, i] - pos[b, j]).norm()), j) for j in present if j != i)
                for _, j in others[:k]:
                    expected[b, i, j] = expected[b, j, i] = True
        assert torch.equal(A, expected)


def test_knn_adjacency_links_every_node_tied_at_the_kth_distance() -> None:
    # the ego at the centre of a square: its 4 corners tie, so k = 2 links all of them
    pos = torch.tensor([[[0, 0], [1, 1], [-1, 1], [-1, -1], [1, -1]]], dtype=torch.float64)
    mask = torch.ones(1, 5, dtype=torch.bool)
    A = knn_adjacency(squared_distances(pos, mask), mask, 2)
    assert A[0, 0, 1:].all() and A[0, 1:, 0].all()
    perm = torch.tensor([0, 3, 1, 4, 2])
    assert torch.equal(knn_adjacency(squared_distances(pos[:, perm], mask), mask, 2), A[:, perm][:, :, perm])


def test_task_adjacency_links_agents_pools_and_prey() -> None:
    # ego agent 0 and agent 1 near pool 2; agent 3 near pool 4; prey 5; obstacle 6; absent agent 7
    pos = torch.tensor([[[0, 0], [0.2, 0], [0.1, 0.3], [2, 0], [2.2, 0.1], [1, 1], [0.05, 0.05], [0.1, 0]]]).double()
    types = torch.tensor([AGENT, AGENT, POOL, AGENT, POOL, PREY, OBSTACLE, AGENT])
    mask = torch.tensor([[True] * 7 + [False]])
    A = task_adjacency(squared_distances(pos, mask), mask, types)
    edges = {(i, j) for i, j in torch.nonzero(A[0]).tolist() if i < j}
    pool_links = {(0, 2), (1, 2), (0, 1), (3, 4)}
    hunt = {(0, 5), (1, 5), (3, 5)}
    assert edges == pool_links | hunt
    assert torch.equal(A, A.transpose(1, 2))


def test_task_falls_back_to_knn_without_pool_or_prey() -> None:
    pos, A, mask, P, _ = random_inputs(5)
    types = torch.where(torch.rand(B, M) < 0.5, AGENT, OBSTACLE)
    types[:, 0] = AGENT
    for node_types in (types, None):  # Rendezvous-like rows; no types at all
        torch.testing.assert_close(
            loss_of("task", P, pos, A, mask, node_types), loss_of("knn_mincut", P, pos, A, mask, None), rtol=0, atol=0
        )


def test_mincut_of_a_graph_without_edges_is_zero_and_of_an_uncut_partition_minus_one() -> None:
    P = hard([0, 0, 0, 1, 1, 1], 2)
    assert mincut_loss(P, torch.zeros(1, 6, 6, dtype=torch.float64)).item() == 0.0
    pos, mask = torch.tensor(two_groups(5.0), dtype=torch.float64)[None], torch.ones(1, 6, dtype=torch.bool)
    A = partition_adjacency("knn_mincut", pos, mask, k=2)
    torch.testing.assert_close(mincut_loss(P, A), torch.tensor([-1.0], dtype=torch.float64))


# ---------------------------------------------------------------- the partitions each option prefers
@pytest.mark.parametrize("sep", [0.1, 0.5, 1.0, 3.0, 10.0])
def test_two_spatial_groups_are_the_best_partition(sep: float) -> None:
    """Two groups of 3 (K = 2; each group an agent pair and its pool for ``"task"``), ``sep``
    apart with the default sigma = 1: knn_mincut and task prefer them to every other 3 + 3
    partition by a margin that does not depend on the scale (-1 against -1/3 or more)."""
    types = [AGENT, AGENT, POOL] * 2
    true = [0, 0, 0, 1, 1, 1]
    for partition in ("knn_mincut", "task"):
        L_true, others = hard_losses(partition, two_groups(sep), types, true, 2)
        assert L_true < min(others) - 0.5, (partition, L_true, min(others))
    # The gaussian prefers them too, but by a margin that vanishes once the groups are within
    # sigma: W is near uniform, so every partition cuts about as much (0.005 at 0.1 sigma); in
    # training, with soft assignments, the balance term L_orth then decides.
    L_true, others = hard_losses("gaussian", two_groups(sep), types, true, 2, sigma=1.0)
    assert L_true < min(others)
    if sep <= 0.2:
        assert min(others) - L_true < 0.01


def test_three_pairs_with_k1_are_the_best_partition() -> None:
    pos = [[0, 0], [0.2, 0], [0.6, 0.5], [0.7, 0.6], [1.2, 0], [1.3, 0.1]]
    L_true, others = hard_losses("knn_mincut", pos, [AGENT] * 6, [0, 0, 1, 1, 2, 2], 3, k=1)
    assert L_true < min(others) - 0.5


def test_the_task_partition_wins_where_the_gaussian_does_not() -> None:
    """Two pools far apart and four agents between them, interleaved: agents 0 and 2 are nearest
    pool 1, agents 3 and 5 pool 4, although agent 0 is nearer agent 3 than agent 2. The task's
    partition {agents with their pool} is the best for ``"task"``; the gaussian prefers a
    partition by proximity (the failure of a purely spatial affinity, expected)."""
    pos = [[1.4, 0.0], [0.0, 0.0], [1.45, 0.5], [1.6, 0.0], [3.0, 0.0], [1.55, 0.5]]
    types = [AGENT, POOL, AGENT, AGENT, POOL, AGENT]
    true = [0, 0, 0, 1, 1, 1]
    L_true, others = hard_losses("task", pos, types, true, 2)
    assert L_true < min(others) - 0.5
    L_true, others = hard_losses("gaussian", pos, types, true, 2, sigma=1.0)
    assert min(others) < L_true  # the gaussian fails here (at sigma = 1, about the visual range)


# ---------------------------------------------------------------- padding, "none", temperature
@pytest.mark.parametrize("partition", LOSSES)
def test_absent_nodes_change_nothing(partition: str) -> None:
    pos, A, mask, P, types = random_inputs(6)
    L = loss_of(partition, P, pos, A, mask, types)
    # garbage in the absent nodes' positions and types: bit for bit
    garbage = torch.where(mask[..., None], pos, 1e3 * torch.randn_like(pos))
    garbage_types = torch.where(mask, types, random_types())
    assert torch.equal(loss_of(partition, P, garbage, A, mask, garbage_types), L)
    # two more (absent) slots
    pad = 2
    P2 = torch.cat([P, torch.zeros(B, pad, K, dtype=P.dtype)], 1)
    pos2 = torch.cat([pos, torch.randn(B, pad, 2, dtype=pos.dtype)], 1)
    A2 = torch.nn.functional.pad(A, (0, pad, 0, pad))
    mask2 = torch.cat([mask, torch.zeros(B, pad, dtype=torch.bool)], 1)
    types2 = torch.cat([types, random_types(B, pad)], 1)
    torch.testing.assert_close(loss_of(partition, P2, pos2, A2, mask2, types2), L, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("partition", PARTITIONS)
def test_hepn_absent_slots_have_no_influence_with_each_option(partition: str) -> None:
    torch.manual_seed(7)
    X, H, A, mask = random_graph(B, M, dtype=torch.float32)
    types = random_types()
    model = make_hepn(partition).float()
    Xg, Hg = fill_absent_with_garbage(X, H, mask)
    o1 = model(X, H, A, mask, readout_nodes=None, node_types=types)
    o2 = model(Xg, Hg, A, mask, readout_nodes=None, node_types=torch.where(mask, types, random_types()))
    for a, b in zip(o1, o2):
        assert (a is None and b is None) or torch.equal(a, b)


def test_none_computes_no_loss_and_changes_nothing_else(monkeypatch: pytest.MonkeyPatch) -> None:
    torch.manual_seed(8)
    X, H, A, mask = random_graph(B, M)
    gaussian, none = make_hepn("gaussian"), make_hepn("none")  # the same seed: the same parameters
    o_gauss = gaussian(X, H, A, mask, readout_nodes=None)

    def no_partition_loss(*args, **kwargs):
        raise AssertionError("the partition loss was computed")

    monkeypatch.setattr(hepn_module, "partition_loss_terms", no_partition_loss)
    o_none = none(X, H, A, mask, readout_nodes=None, with_partition_loss=True)
    assert o_none.partition_loss is None and o_none.partition_loss_per_graph is None
    for name in ("action", "node_action", "P", "h_out"):
        assert torch.equal(getattr(o_none, name), getattr(o_gauss, name))
    with pytest.raises(AssertionError, match="was computed"):
        gaussian(X, H, A, mask)  # the loss goes through that one function only


def test_temperature_one_is_the_plain_softmax_bit_for_bit() -> None:
    torch.manual_seed(9)
    logits = 3 * torch.randn(B, M, K)
    mask = torch.rand(B, M) > 0.3
    plain = torch.where(mask[..., None], torch.softmax(logits, dim=-1), torch.zeros(()))  # today's formula
    assert torch.equal(soft_assignment(logits, mask), plain)
    assert torch.equal(soft_assignment(logits, mask, 1.0), plain)
    torch.testing.assert_close(soft_assignment(logits, mask, 0.5), soft_assignment(2 * logits, mask))
    sharp, soft = (assignment_entropy(soft_assignment(logits, mask, T), mask) for T in (0.3, 3.0))
    assert torch.all(sharp < assignment_entropy(plain, mask)) and torch.all(assignment_entropy(plain, mask) < soft)
    # a HEPN with T = 1.0 is the default one, output for output
    X, H, A, mask = random_graph(B, M)
    o, o1 = make_hepn("gaussian")(X, H, A, mask), make_hepn("gaussian", assignment_temperature=1.0)(X, H, A, mask)
    for a, b in zip(o, o1):
        assert (a is None and b is None) or torch.equal(a, b)
    net = make_hepn("gaussian")
    _, _, m, _, HL = net.low_level(X, H, A, mask)
    assert torch.equal(o.P, torch.where(m[..., None], torch.softmax(net.ecm.phi_p(HL), -1), torch.zeros(())))
    o2 = make_hepn("gaussian", assignment_temperature=2.0)(X, H, A, mask)
    assert not torch.equal(o2.P, o.P)


# ---------------------------------------------------------------- the residual hierarchy
def _hierarchy_parameters(net: HEPN) -> list[torch.nn.Parameter]:
    """The parameters after the low-level EGN: the cluster module and the high-level EGN."""
    return [*net.ecm.parameters(), *net.egn_high.parameters()]


def _neighbour_hepn(residual: bool, out: str = "action", cluster_scalars: bool = True) -> HEPN:
    """A float64 HEPN with the kNN cut and the neighbour readout, the same parameters up to the
    readout for either ``residual`` (seeded; the residual readout's first layer is initialised
    with another fan-in, and the gates are extra parameters created last)."""
    torch.manual_seed(0)
    return HEPN(
        F,
        HID,
        n_channels=C,
        n_clusters=K,
        out=out,
        partition="knn_mincut",
        readout="neighbours",
        residual_hierarchy=residual,
        cluster_scalars=cluster_scalars,
    ).double()


@pytest.mark.parametrize("cluster_scalars", [True, False])
@pytest.mark.parametrize("out", ["action", "value"])
def test_residual_hierarchy_starts_as_the_flat_readout_and_opens_by_its_gates(out: str, cluster_scalars: bool) -> None:
    """Gates at 0: the outputs do not depend on the cluster module or the high-level EGN at all
    (bit for bit, whatever their weights); opened, they do, and the gates get gradients at 0
    (two gates, or ``g_x`` alone without the cluster scalars)."""
    torch.manual_seed(10)
    X, H, A, mask = random_graph(B, M)
    net = _neighbour_hepn(residual=True, out=out, cluster_scalars=cluster_scalars)
    assert torch.equal(net.hierarchy_gate, torch.zeros(2 if cluster_scalars else 1, dtype=torch.float64))
    field = "node_action" if out == "action" else "node_value"
    before = getattr(net(X, H, A, mask, readout_nodes=None), field)
    with torch.no_grad():
        for param in _hierarchy_parameters(net):
            param.normal_(0.0, 2.0)
    after = getattr(net(X, H, A, mask, readout_nodes=None), field)
    assert torch.equal(after, before)
    after.square().sum().backward()
    assert net.hierarchy_gate.grad.abs().min() > 0  # both gates learn from the first update
    with torch.no_grad():
        net.hierarchy_gate.fill_(0.5)
    opened = getattr(net(X, H, A, mask, readout_nodes=None), field)
    assert (opened - before).abs().max() > 1e-3


@pytest.mark.parametrize("residual", [True, False])
@pytest.mark.parametrize("out", ["action", "value"])
def test_without_cluster_scalars_the_outputs_ignore_the_cluster_features(out: str, residual: bool) -> None:
    """``cluster_scalars=False``: the outputs do not depend on ``H_map`` (the high-level EGN's last
    feature update, which feeds nothing but ``H_map``, scrambled: the same outputs bit for bit),
    but still on the cluster vectors (its coordinate update); with the scalars they depend on both."""
    torch.manual_seed(12)
    X, H, A, mask = random_graph(B, M)
    field = "node_action" if out == "action" else "node_value"
    for cluster_scalars in (False, True):
        net = _neighbour_hepn(residual=residual, out=out, cluster_scalars=cluster_scalars)
        with torch.no_grad():
            if residual:
                net.hierarchy_gate.fill_(0.7)
            net.egn_high.layers[-1].phi_x[-1].weight.normal_(0.0, 0.5)  # cluster vectors that move
        before = getattr(net(X, H, A, mask, readout_nodes=None), field)
        with torch.no_grad():
            for param in net.egn_high.layers[-1].phi_h.parameters():
                param.normal_(0.0, 2.0)
        after = getattr(net(X, H, A, mask, readout_nodes=None), field)
        assert torch.equal(after, before) is not cluster_scalars, cluster_scalars
        with torch.no_grad():
            net.egn_high.layers[-1].phi_x[-1].weight.normal_(0.0, 0.5)
        moved = getattr(net(X, H, A, mask, readout_nodes=None), field)
        assert (moved - after).abs().max() > 1e-6  # the cluster vectors still enter
    flat = _neighbour_hepn(residual=residual, out=out, cluster_scalars=False).neighbour_readout.phi_o[0]
    full = _neighbour_hepn(residual=residual, out=out).neighbour_readout.phi_o[0]
    assert full.in_features - flat.in_features == HID  # H_map's inputs are gone


@pytest.mark.parametrize("cluster_scalars", [True, False])
@pytest.mark.parametrize("out", ["action", "value"])
def test_residual_readout_starts_with_the_flat_readouts_weight_distribution(out: str, cluster_scalars: bool) -> None:
    """The closed residual readout is the flat EGN's function, and its first layer is drawn as the
    flat EGN's is, with the fan-in of the live inputs ([Xhat, v] pairs, h, m), not of all inputs
    (the gated cluster pairs and H_map start at 0): a larger fan-in would shrink the live weights."""
    flat = NeighbourReadout(HID, HID, C, C + 1, out=out).phi_o[0]  # the flat EGN's readout (EGNNHead)
    gated = _neighbour_hepn(residual=True, out=out, cluster_scalars=cluster_scalars).neighbour_readout.phi_o[0]
    plain = _neighbour_hepn(residual=False, out=out, cluster_scalars=cluster_scalars).neighbour_readout.phi_o[0]
    assert gated.in_features == plain.in_features > flat.in_features  # the clusters' inputs are there
    flat_bound = 1 / math.sqrt(flat.in_features)
    for layer, bound in ((gated, flat_bound), (plain, 1 / math.sqrt(plain.in_features))):
        weights = layer.weight.detach().abs()  # uniform in (-bound, bound), over 600 draws: max > 0.97 bound
        assert weights.max() <= bound and weights.max() > 0.97 * bound and layer.bias.abs().max() <= bound
    assert 1 / math.sqrt(plain.in_features) < 0.97 * flat_bound


def test_residual_hierarchy_partition_loss_trains_the_assignment_head_alone() -> None:
    """With the residual hierarchy the partition loss has no gradient on the low-level EGN (nor on
    the embedding before it) and a gradient on phi_p; without it, it reaches the low-level EGN."""
    torch.manual_seed(11)
    X, H, A, mask = random_graph(B, M)
    for residual in (True, False):
        net = _neighbour_hepn(residual)
        net(X, H, A, mask).partition_loss.backward()
        low = [p.grad for p in [*net.embed.parameters(), *net.egn_low.parameters()]]
        low_norm = sum(0.0 if g is None else g.abs().sum().item() for g in low)
        assert net.ecm.phi_p[-1].weight.grad.abs().max() > 0
        assert (low_norm == 0.0) == residual, (residual, low_norm)
    # the loss's value is the same assignment's: detaching changes gradients, not the forward
    gated, plain = _neighbour_hepn(residual=True), _neighbour_hepn(residual=False)
    torch.testing.assert_close(gated(X, H, A, mask).partition_loss, plain(X, H, A, mask).partition_loss, rtol=0, atol=0)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(partition="spectral"), "partition must be one of"),
        (dict(partition_k=0), "partition_k must be an integer >= 1"),
        (dict(partition_k=True), "partition_k must be an integer >= 1"),
        (dict(partition_k=1.5), "partition_k must be an integer >= 1"),
        (dict(assignment_temperature=0.0), "assignment_temperature must be a positive number"),
        (dict(assignment_temperature=-1.0), "assignment_temperature must be a positive number"),
        (dict(assignment_temperature=math.inf), "assignment_temperature must be a positive number"),
        (dict(residual_hierarchy=True), "residual_hierarchy needs readout='neighbours'"),
        (dict(residual_hierarchy=True, readout="eq17"), "residual_hierarchy needs readout='neighbours'"),
        (dict(residual_hierarchy=1, readout="neighbours"), "residual_hierarchy must be true or false"),
        (dict(cluster_scalars=False), "cluster_scalars=False needs readout='neighbours'"),
        (dict(cluster_scalars=0, readout="neighbours"), "cluster_scalars must be true or false"),
        (dict(readout="eq16"), "readout must be one of"),
    ],
)
def test_bad_partition_arguments_are_one_line_errors(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message) as info:
        HEPN(F, HID, **kwargs)
    assert "\n" not in str(info.value)
    venv, _ = _rows("rendezvous", n_agents=3, steps=0)
    with pytest.raises(ValueError, match=message):
        _model(venv, **kwargs)


# ---------------------------------------------------------------- diagnostics
def test_random_partition_keeps_the_cluster_sizes_and_the_absent_nodes() -> None:
    g = torch.Generator().manual_seed(10)
    mask = torch.rand(64, M, generator=g) > 0.3
    mask[:, 0] = True
    labels = torch.randint(0, K, (64, M), generator=g).masked_fill(~mask, -1)
    shuffled = random_partition_like(labels, torch.Generator().manual_seed(0))
    assert torch.equal(shuffled < 0, ~mask)
    assert torch.equal(shuffled.sort(-1).values, labels.sort(-1).values)  # the same sizes in every row
    assert not torch.equal(shuffled, labels)
    assert torch.equal(random_partition_like(labels, torch.Generator().manual_seed(0)), shuffled)  # seeded


def test_a_spatial_partition_is_more_coherent_than_a_random_one() -> None:
    g = torch.Generator().manual_seed(11)
    n = 256
    centres = torch.tensor([[0.0, 0.0], [1.0, 0.0]], dtype=torch.float64)
    labels = torch.tensor([0, 0, 0, 1, 1, 1, -1]).expand(n, -1)
    pos = centres[labels.clamp_min(0)] + 0.2 * torch.randn(n, 7, 2, generator=g, dtype=torch.float64)
    coherent = spatial_coherence(pos, labels)
    random = spatial_coherence(pos, random_partition_like(labels, torch.Generator().manual_seed(0)))
    assert coherent < 0.5 < random and 0.5 < random < 1.5
    P = torch.nn.functional.one_hot(labels.clamp_min(0), 2).double() * (labels >= 0)[..., None]
    mask = labels >= 0
    assert torch.equal(hard_assignment(P, mask), labels)
    assert torch.equal(clusters_used(labels, 3), torch.full((n,), 2))
    assert torch.all(assignment_entropy(P, mask) == 0)
    uniform = torch.full_like(P, 0.5) * mask[..., None]
    torch.testing.assert_close(assignment_entropy(uniform, mask), torch.ones(n, dtype=torch.float64))


@pytest.mark.parametrize("partition", PARTITIONS)
def test_policy_diagnostics_are_in_range(partition: str) -> None:
    venv, obs = _rows("resource_collection", n_agents=4, visual_range=0.8)
    policy = _model(venv, partition=partition).policy
    stats = policy.partition_diagnostics(obs)
    expected = {"entropy", "clusters_used", "coherence", "coherence_random"}
    assert set(stats) == (expected if partition == "none" else expected | {"cut", "orth", "loss"})
    assert all(isinstance(v, float) for v in stats.values())
    # untrained, P is near uniform and its argmax the same cluster for every node: the
    # coherence (within / between distances) is then undefined
    assert stats["entropy"] > 0.9 and stats["clusters_used"] == 1.0
    assert math.isnan(stats["coherence"]) and math.isnan(stats["coherence_random"])
    with torch.no_grad():
        policy.actor.network.ecm.phi_p[-1].weight.normal_(0.0, 5.0)  # assignments that differ
    stats = policy.partition_diagnostics(obs)
    k = policy.n_clusters
    assert 0.0 <= stats["entropy"] < 0.9 and 1.0 < stats["clusters_used"] <= k
    assert stats["coherence"] > 0 and stats["coherence_random"] > 0
    if partition != "none":
        assert 0.0 <= stats["orth"] <= math.sqrt(2 - 2 / math.sqrt(k)) + 1e-6
        assert (-1.0 <= stats["cut"] <= 0.0) if partition != "gaussian" else stats["cut"] >= 0.0
        assert stats["loss"] == pytest.approx(stats["cut"] + policy.beta * stats["orth"], rel=1e-5, abs=1e-6)
    with torch.enable_grad():
        assert policy.partition_diagnostics(obs) == stats  # deterministic, and never with gradients


def test_policy_diagnostics_report_the_residual_hierarchy_gates() -> None:
    venv, obs = _rows("pursuit", n_agents=4, visual_range=0.8)
    policy = _model(venv, partition="knn_mincut", readout="neighbours", residual_hierarchy=True).policy
    stats = policy.partition_diagnostics(obs)
    assert stats["gate_x"] == 0.0 and stats["gate_h"] == 0.0 and "cut" in stats
    with torch.no_grad():
        policy.actor.network.hierarchy_gate.copy_(torch.tensor([0.25, -1.5]))
    stats = policy.partition_diagnostics(obs)
    assert (stats["gate_x"], stats["gate_h"]) == (0.25, -1.5)
    assert "gate_x" not in _model(venv, partition="knn_mincut", readout="neighbours").policy.partition_diagnostics(obs)
    vectors = _model(venv, partition="knn_mincut", readout="neighbours", residual_hierarchy=True, cluster_scalars=False)
    with torch.no_grad():
        vectors.policy.actor.network.hierarchy_gate.fill_(0.5)
    stats = vectors.policy.partition_diagnostics(obs)
    assert stats["gate_x"] == 0.5 and "gate_h" not in stats  # one gate, the cluster vectors'


# ---------------------------------------------------------------- HEPNPolicy with each option
def _outputs(policy, obs: Tensor):
    layout = policy.layout
    mean, actor_losses = policy.actor.forward_with_losses(obs[:, layout.actor_slice])
    value, critic_losses = policy.critic.forward_with_losses(obs[:, layout.critic_slice])
    return mean, value, actor_losses, critic_losses


@pytest.mark.parametrize("task", ["pursuit", "resource_collection", "rendezvous"])
@pytest.mark.parametrize("partition", PARTITIONS)
def test_policy_with_each_option_keeps_the_symmetries(task: str, partition: str) -> None:
    venv, obs = _rows(task, n_agents=5, visual_range=0.8)
    policy = _model(venv, partition=partition).policy.double()
    scramble_coord_weights(policy)
    obs = obs.double()
    g = torch.Generator().manual_seed(12)
    q = random_orthogonal(2, True, generator=g)  # a reflection times a rotation (rotations: above)
    t = 3 * torch.randn(2, generator=g, dtype=torch.float64)
    mean, value, la, lc = _outputs(policy, obs)
    mean2, value2, la2, lc2 = _outputs(policy, transform_observation(obs, policy.layout, q, t))
    torch.testing.assert_close(mean2, mean @ q.T, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(value2, value, rtol=1e-9, atol=1e-9)
    assert set(la) == set(lc) == (set() if partition == "none" else {"partition_loss"})
    for losses, losses2 in ((la, la2), (lc, lc2)):
        for name in losses:
            torch.testing.assert_close(losses2[name], losses[name], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("partition", PARTITIONS)
def test_a_model_with_each_option_trains_logs_and_round_trips(partition: str, tmp_path) -> None:
    venv, obs = _rows("pursuit")
    model = _model(venv, partition=partition, partition_k=3, assignment_temperature=0.5)
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    model.learn(8 * venv.num_envs)  # one update
    assert any(not torch.equal(v, before[k]) for k, v in model.policy.state_dict().items())
    logged = model.logger.name_to_value
    assert ("train/partition_loss" in logged) == (partition != "none")
    assert {"train/partition/entropy", "train/partition/coherence", "train/partition/coherence_random"} <= set(logged)
    assert ("train/partition/cut" in logged) == (partition != "none")
    evaluation = model.policy.evaluate_actions_normalized(obs, torch.zeros(len(obs), 2))
    assert ("partition_loss" in evaluation.auxiliary_losses) == (partition != "none")
    model.save(tmp_path / "model.zip")
    loaded = HEPNPPO.load(tmp_path / "model.zip", env=venv)
    assert isinstance(loaded.policy, HEPNPolicy)
    assert (loaded.policy.partition, loaded.policy.partition_k, loaded.policy.assignment_temperature) == (
        partition,
        3,
        0.5,
    )
    np.testing.assert_array_equal(
        model.predict(obs.numpy(), deterministic=True)[0], loaded.predict(obs.numpy(), deterministic=True)[0]
    )
    assert loaded.policy.partition_diagnostics(obs) == model.policy.partition_diagnostics(obs)
    loaded.learn(8 * venv.num_envs, reset_num_timesteps=False)


def test_the_update_log_reads_at_most_diagnostic_rows_spread_over_the_rollout() -> None:
    venv, _ = _rows("pursuit")
    model = _model(venv)
    model.learn(8 * venv.num_envs)
    buffer = model.rollout_buffer
    buffer.observations = np.repeat(buffer.observations, 40, axis=0)  # 320 steps x 8 rows
    seen = []
    diagnostics = model.policy.partition_diagnostics

    def spy(obs: Tensor) -> dict[str, float]:
        seen.append((obs.shape, torch.is_grad_enabled()))
        return diagnostics(obs)

    model.policy.partition_diagnostics = spy
    model._log_update({}, [0.0], 0.2, None)
    assert seen == [(torch.Size([DIAGNOSTIC_ROWS, buffer.observations.shape[-1]]), False)]
    rows = buffer.observations.reshape(-1, buffer.observations.shape[-1])
    model.policy.partition_diagnostics = lambda obs: seen.append(obs) or {}
    model._log_update({}, [0.0], 0.2, None)
    torch.testing.assert_close(seen[-1][[0, -1]], torch.as_tensor(rows[[0, -1]]))  # from first to last row


def test_node_types_follow_the_layout() -> None:
    venv, _ = _rows("resource_collection", n_agents=3, steps=0)
    types = node_type_indices(venv.layout.actor)
    assert types.tolist() == [AGENT] + [NODE_TYPES.index(t) for t in venv.layout.actor.slot_types]
    policy = _model(venv, partition="task").policy
    assert torch.equal(policy.actor.node_types, types)
    assert "node_types" not in policy.state_dict() and not any("node_types" in k for k in policy.state_dict())
    P = soft_assignment(torch.randn(1, len(types), 2, dtype=torch.float64), torch.ones(1, len(types), dtype=bool))
    pos = torch.randn(1, len(types), 2, dtype=torch.float64)
    A = torch.ones(1, len(types), len(types), dtype=torch.float64)
    cut, orth = partition_loss_terms(
        P, pos, A, torch.ones(1, len(types), dtype=bool), partition="task", node_types=types
    )
    assert torch.isfinite(cut).all() and torch.isfinite(orth).all()


# ---------------------------------------------------------------- the team's clusters (eval --gif-clusters)
@pytest.mark.parametrize("task", ["pursuit", "resource_collection"])
def test_team_clusters_are_one_label_per_agent_and_keep_the_symmetries(task: str) -> None:
    from sb3_hepn.common.symmetry import random_orthogonal as orthogonal
    from sb3_hepn.common.symmetry import transform_observation

    venv, obs = _rows(task, n_agents=4)
    policy = _model(venv).policy
    K = policy.n_clusters
    labels = policy.team_clusters(obs)
    assert labels.shape == (2, 4) and labels.dtype == torch.int64 and ((labels >= 0) & (labels < K)).all()
    generator = torch.Generator().manual_seed(3)
    for team in range(2):
        rows = obs[4 * team : 4 * team + 4]
        q = orthogonal(1, generator=generator).expand(4, 2, 2)
        t = torch.randn(1, 2, generator=generator).expand(4, 2)
        moved = transform_observation(rows, venv.layout, q, t)
        assert torch.equal(policy.team_clusters(moved)[0], labels[team])  # rotated, reflected, translated
    with pytest.raises(ValueError, match="not grouped by team"):
        policy.team_clusters(obs[[0, 2, 1, 3, 4, 5, 6, 7]])
    plain = _model(venv, team_critic=False).policy
    with pytest.raises(ValueError, match="team_critic=False"):
        plain.team_clusters(obs)

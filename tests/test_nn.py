"""Numerical tests of sb3_hepn.nn: symmetries, masking, pooling/remap, partition loss, gradients."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor

from sb3_hepn.nn import (
    EGN,
    HEPN,
    EGNLayer,
    EquivariantClusterModule,
    cluster_pool,
    coarsen_adjacency,
    partition_loss,
    remap,
    soft_assignment,
)
from tests.helpers import random_orthogonal, rotate, scramble_coord_weights

B, M, C, F, HID, K = 8, 6, 2, 5, 16, 3


# ---------------------------------------------------------------- helpers
def random_graph(b: int = B, m: int = M, n: int = 2, dtype=torch.float64, p_absent: float = 0.3):
    """Random (X, H, A, mask); node 0 (the ego) always present; A zero on absent nodes."""
    X = 2.0 * torch.randn(b, m, C, n, dtype=dtype)
    H = torch.randn(b, m, F, dtype=dtype)
    mask = torch.rand(b, m) > p_absent
    mask[:, 0] = True
    A = torch.rand(b, m, m, dtype=dtype) * (torch.rand(b, m, m) > 0.3)
    A = A * (1 - torch.eye(m, dtype=dtype)) * (mask[:, :, None] & mask[:, None, :])
    return X, H, A, mask


def layer_and_graph(n: int = 2) -> tuple[EGNLayer, tuple[Tensor, Tensor, Tensor, Tensor]]:
    """A float64 EGN layer with large coordinate updates, and a random graph with hidden-size H."""
    layer = EGNLayer(HID, C, coord_init_gain=1.0).double()
    X, _, A, mask = random_graph(n=n)
    return layer, (X, torch.randn(B, M, HID, dtype=torch.float64), A, mask)


def fill_absent_with_garbage(X: Tensor, H: Tensor, mask: Tensor, scale: float = 1e3):
    Xg = torch.where(mask[..., None, None], X, scale * torch.randn_like(X))
    Hg = torch.where(mask[..., None], H, scale * torch.randn_like(H))
    return Xg, Hg


def permute_nodes(perm: Tensor, X: Tensor, H: Tensor, A: Tensor, mask: Tensor):
    return X[:, perm], H[:, perm], A[:, perm][:, :, perm], mask[:, perm]


def make_hepn(out: str, dtype=torch.float64, seed: int = 0, **kw) -> HEPN:
    torch.manual_seed(seed)
    model = HEPN(F, HID, n_channels=C, n_layers=2, n_high_layers=1, n_clusters=K, out=out, **kw)
    scramble_coord_weights(model)
    return model.to(dtype)


# ---------------------------------------------------------------- EGN layer
@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("reflection", [False, True])
def test_egn_layer_orthogonal_equivariance(n: int, reflection: bool) -> None:
    torch.manual_seed(1)
    layer, (X, H, A, mask) = layer_and_graph(n)
    Q = random_orthogonal(n, reflection)
    X1, H1 = layer(X, H, A, mask)
    X2, H2 = layer(rotate(X, Q), H, A, mask)
    assert (X1 - X).abs().max() > 1e-2  # the coordinate update is not trivial
    torch.testing.assert_close(X2, rotate(X1, Q), rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(H2, H1, rtol=1e-10, atol=1e-10)


def test_egn_stack_orthogonal_equivariance_float32() -> None:
    torch.manual_seed(2)
    egn = EGN(HID, 3, C, coord_init_gain=1.0)
    X, _, A, mask = random_graph(dtype=torch.float32)
    H = torch.randn(B, M, HID)
    Q = random_orthogonal(2, True, torch.float32)
    X1, H1 = egn(X, H, A, mask)
    X2, H2 = egn(rotate(X, Q), H, A, mask)
    torch.testing.assert_close(X2, rotate(X1, Q), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(H2, H1, rtol=1e-4, atol=1e-4)


def test_egn_layer_translation_equivariance() -> None:
    torch.manual_seed(3)
    layer, (X, H, A, mask) = layer_and_graph()
    t = torch.zeros(1, 1, C, 2, dtype=torch.float64)
    t[..., 0, :] = torch.randn(2, dtype=torch.float64) * 5  # positions only; velocities stay
    X1, H1 = layer(X, H, A, mask)
    X2, H2 = layer(X + t, H, A, mask)
    torch.testing.assert_close(X2, X1 + t, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(H2, H1, rtol=1e-10, atol=1e-10)


def test_egn_layer_permutation_equivariance() -> None:
    torch.manual_seed(4)
    layer, (X, H, A, mask) = layer_and_graph()
    perm = torch.randperm(M)
    X1, H1 = layer(X, H, A, mask)
    X2, H2 = layer(*permute_nodes(perm, X, H, A, mask))
    torch.testing.assert_close(X2, X1[:, perm], rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(H2, H1[:, perm], rtol=1e-10, atol=1e-10)


def test_egn_layer_absent_nodes_have_no_influence() -> None:
    torch.manual_seed(5)
    layer = EGNLayer(HID, C, coord_init_gain=1.0)
    X, _, A, mask = random_graph(dtype=torch.float32)
    H = torch.randn(B, M, HID)
    Xg, Hg = fill_absent_with_garbage(X, H, mask)
    X1, H1 = layer(X, H, A, mask)
    X2, H2 = layer(Xg, Hg, A, mask)
    p = mask
    torch.testing.assert_close(X2[p], X1[p], rtol=0, atol=1e-6)
    torch.testing.assert_close(H2[p], H1[p], rtol=0, atol=1e-6)
    assert torch.equal(X2[~p], Xg[~p]) and torch.equal(H2[~p], Hg[~p])  # left unchanged


def test_egn_layer_split_first_layer_equals_concatenation() -> None:
    """W_i h_i + W_j h_j + W_e e_ij is the Linear on [h_i, h_j, e_ij]."""
    torch.manual_seed(6)
    layer = EGNLayer(HID, C).double()
    H = torch.randn(B, M, HID, dtype=torch.float64)
    e = torch.randn(B, M, M, layer.w_e.in_features, dtype=torch.float64)
    cat = torch.cat([H[:, :, None].expand(-1, -1, M, -1), H[:, None].expand(-1, M, -1, -1), e], -1)
    W = torch.cat([layer.w_i.weight, layer.w_j.weight, layer.w_e.weight], 1)
    expected = layer.phi_e(torch.nn.functional.linear(cat, W, layer.w_i.bias))
    torch.testing.assert_close(layer.message(H, e), expected, rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------- hierarchy
def test_soft_assignment_rows() -> None:
    torch.manual_seed(7)
    mask = torch.rand(B, M) > 0.3
    P = soft_assignment(torch.randn(B, M, K), mask)
    torch.testing.assert_close(P.sum(-1), mask.float())
    assert torch.equal(P[~mask], torch.zeros_like(P[~mask]))


def test_pool_then_remap_with_one_hot_is_exact() -> None:
    torch.manual_seed(8)
    X, H, _, _ = random_graph(p_absent=0.0)
    labels = torch.randint(0, K, (B, M))
    P = torch.nn.functional.one_hot(labels, K).double()
    X_map, H_map = remap(P, cluster_pool(P, X), cluster_pool(P, H))
    for b in range(B):
        for i in range(M):
            same = labels[b] == labels[b, i]
            torch.testing.assert_close(X_map[b, i], X[b, same].mean(0))
            torch.testing.assert_close(H_map[b, i], H[b, same].mean(0))
    # singleton clusters give the nodes back
    P = torch.eye(M, dtype=torch.float64).expand(B, M, M)
    X_map, H_map = remap(P, cluster_pool(P, X), cluster_pool(P, H))
    assert torch.equal(X_map, X) and torch.equal(H_map, H)
    # plain-sum pooling
    torch.testing.assert_close(cluster_pool(P, X, "sum"), X)


def test_coarsened_adjacency_is_a_valid_edge_weight_matrix() -> None:
    torch.manual_seed(9)
    _, _, A, mask = random_graph()
    P = soft_assignment(torch.randn(B, M, K, dtype=torch.float64), mask)
    A_high = coarsen_adjacency(P, A)
    assert torch.all(A_high >= 0) and torch.all(A_high <= 1 + 1e-12)
    assert torch.all(torch.diagonal(A_high, dim1=1, dim2=2) == 0)
    rows = A_high.sum(-1)
    assert torch.all((rows - 1).abs() < 1e-9)  # every cluster here has inter-cluster edges


def test_cluster_module_is_equivariant() -> None:
    torch.manual_seed(10)
    ecm = EquivariantClusterModule(HID, K).double()
    X, _, A, mask = random_graph()
    H = torch.randn(B, M, HID, dtype=torch.float64)
    Q = random_orthogonal(2, True)
    t = torch.zeros(1, 1, C, 2, dtype=torch.float64)
    t[..., 0, :] = 3.0
    g1 = ecm(X, H, A, mask)
    g2 = ecm(rotate(X, Q) + t, H, A, mask)
    torch.testing.assert_close(g2.X_high, rotate(g1.X_high, Q) + t)
    for a, b in [(g2.H_high, g1.H_high), (g2.A_high, g1.A_high), (g2.P, g1.P)]:
        torch.testing.assert_close(a, b)


# ---------------------------------------------------------------- partition loss
def test_partition_loss_invariant_under_orthogonal_and_permutation() -> None:
    torch.manual_seed(11)
    X, _, A, mask = random_graph()
    P = soft_assignment(torch.randn(B, M, K, dtype=torch.float64), mask)
    L = partition_loss(P, X[:, :, 0], A, mask, sigma=2.0, reduction="none")
    Q = random_orthogonal(2, True)
    perm = torch.randperm(M)
    L_rot = partition_loss(P, rotate(X[:, :, 0], Q) + 1.5, A, mask, sigma=2.0, reduction="none")
    L_perm = partition_loss(
        P[:, perm], X[:, perm, 0], A[:, perm][:, :, perm], mask[:, perm], sigma=2.0, reduction="none"
    )
    torch.testing.assert_close(L_rot, L)
    torch.testing.assert_close(L_perm, L)
    torch.testing.assert_close(partition_loss(P, X[:, :, 0], A, mask, sigma=2.0), L.mean())


def test_partition_loss_prefers_the_true_groups() -> None:
    torch.manual_seed(12)
    n_per = 4
    centres = torch.tensor([[0.0, 0.0], [20.0, 0.0]], dtype=torch.float64)
    pos = torch.cat([c + 0.3 * torch.randn(n_per, 2, dtype=torch.float64) for c in centres])[None]
    m = 2 * n_per
    A = (1 - torch.eye(m, dtype=torch.float64))[None]
    mask = torch.ones(1, m, dtype=torch.bool)
    labels = torch.arange(m) // n_per
    good = torch.nn.functional.one_hot(labels, 2).double()[None] * 0.98 + 0.01
    collapsed = torch.tensor([[0.99, 0.01]], dtype=torch.float64).expand(1, m, 2)
    mixed = torch.nn.functional.one_hot(torch.arange(m) % 2, 2).double()[None] * 0.98 + 0.01
    L_good, L_coll, L_mix = (partition_loss(P, pos, A, mask) for P in (good, collapsed, mixed))
    assert L_good < 0.1 < L_coll and L_good < L_mix


# ---------------------------------------------------------------- HEPN
def _transform(X: Tensor, Q: Tensor, t: Tensor) -> Tensor:
    Xq = rotate(X, Q)
    Xq[:, :, 0] += t  # translate positions only
    return Xq


READOUTS = ("eq17", "neighbours")


@pytest.mark.parametrize("readout", READOUTS)
@pytest.mark.parametrize("reflection", [False, True])
def test_hepn_actor_equivariant_and_critic_invariant(reflection: bool, readout: str) -> None:
    X, H, A, mask = random_graph()
    Q = random_orthogonal(2, reflection)
    t = torch.tensor([3.0, -4.0], dtype=torch.float64)
    perm = torch.cat([torch.zeros(1, dtype=torch.long), 1 + torch.randperm(M - 1)])
    actor, critic = make_hepn("action", readout=readout), make_hepn("value", seed=1, readout=readout)
    o, c = actor(X, H, A, mask, readout_nodes=None), critic(X, H, A, mask)
    assert o.action.abs().max() > 1e-2
    XL, _ = actor.egn_low(X, actor.embed(actor.norm(H)), A, mask)
    assert (XL - X)[mask].abs().max() > 1e-2  # coordinate updates are not ~0
    # O(2) and translation
    Xt = _transform(X, Q, t)
    o2, c2 = actor(Xt, H, A, mask, readout_nodes=None), critic(Xt, H, A, mask)
    torch.testing.assert_close(o2.action, rotate(o.action, Q), rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(o2.node_action, rotate(o.node_action, Q), rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(c2.value, c.value, rtol=1e-9, atol=1e-9)
    for a, b in [
        (o2.partition_loss_per_graph, o.partition_loss_per_graph),
        (c2.partition_loss_per_graph, c.partition_loss_per_graph),
        (o2.P, o.P),
    ]:
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)
    # permutation of the non-ego slots
    g = permute_nodes(perm, X, H, A, mask)
    o3, c3 = actor(*g), critic(*g)
    torch.testing.assert_close(o3.action, o.action, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(c3.value, c.value, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(o3.P, o.P[:, perm], rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(o3.partition_loss, o.partition_loss, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("readout", READOUTS)
def test_hepn_float32_matches_float64(readout: str) -> None:
    X, H, A, mask = random_graph()
    Q = random_orthogonal(2, True)
    actor64 = make_hepn("action", readout=readout)
    actor32 = make_hepn("action", dtype=torch.float32, readout=readout)
    ref = actor64(rotate(X, Q), H, A, mask).action
    out = actor32(rotate(X, Q).float(), H.float(), A.float(), mask).action
    out_eq = rotate(actor32(X.float(), H.float(), A.float(), mask).action.double(), Q)
    scale = ref.norm(dim=-1).clamp_min(1e-3)
    assert ((out.double() - ref).norm(dim=-1) / scale).max() < 1e-4
    assert ((out_eq - ref).norm(dim=-1) / scale).max() < 1e-4


@pytest.mark.parametrize("readout", READOUTS)
@pytest.mark.parametrize("out", ["action", "value"])
def test_hepn_absent_slots_have_no_influence(out: str, readout: str) -> None:
    X, H, A, mask = random_graph(dtype=torch.float32)
    model = make_hepn(out, dtype=torch.float32, readout=readout)
    Xg, Hg = fill_absent_with_garbage(X, H, mask)
    o1, o2 = model(X, H, A, mask, readout_nodes=None), model(Xg, Hg, A, mask, readout_nodes=None)
    for a, b in zip(o1, o2):
        assert (a is None and b is None) or torch.equal(a, b)


def test_hepn_sum_pooling_is_orthogonal_equivariant() -> None:
    X, H, A, mask = random_graph()
    Q = random_orthogonal(2, True)
    actor = make_hepn("action", pooling="sum")
    torch.testing.assert_close(actor(rotate(X, Q), H, A, mask).action, rotate(actor(X, H, A, mask).action, Q))


@pytest.mark.parametrize("readout", READOUTS)
def test_hepn_q_head_invariant(readout: str) -> None:
    X, H, A, mask = random_graph()
    Q = random_orthogonal(2, True)
    a = torch.randn(B, 2, dtype=torch.float64)
    qnet = make_hepn("q", readout=readout)
    q1 = qnet(X, H, A, mask, action=a).value
    q2 = qnet(rotate(X, Q), H, A, mask, action=rotate(a, Q)).value
    assert q1.shape == (B, 1)
    torch.testing.assert_close(q2, q1)
    torch.testing.assert_close(qnet.q_value(qnet(X, H, A, mask, action=a).h_out, a), q1)


@pytest.mark.parametrize("readout", READOUTS)
@pytest.mark.parametrize("out", ["action", "value", "q"])
def test_gradients_reach_every_parameter(out: str, readout: str) -> None:
    X, H, A, mask = random_graph(dtype=torch.float32)
    torch.manual_seed(13)
    model = HEPN(F, HID, n_clusters=K, out=out, readout=readout)  # default (small) phi_x initialisation
    a = torch.randn(B, 2)
    o = model(X, H, A, mask, action=a if out == "q" else None)
    head = o.action if out == "action" else o.value
    assert head.shape == ((B, 2) if out == "action" else (B, 1))
    (head.square().sum() + o.partition_loss).backward()
    bad = [n for n, p in model.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
    assert not bad, f"no gradient for {bad}"
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())

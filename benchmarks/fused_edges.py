"""A fused EGN edge block (``benchmarks/fused_edges.cpp``): a measured prototype, not used by the package.

The EGN layer's edge block (the edge invariants, the message MLP ``phi_e``, the coordinate MLP
``phi_x`` and both weighted means) runs on all ``M^2`` node pairs of every graph and, in PyTorch,
writes a dozen edge-sized intermediates to fresh memory per pass (``benchmarks/README.md``). The
C++ kernel evaluates it edge by edge in SIMD lanes, without edge tensors, and recomputes each edge
in the backward pass. This script builds it (``torch.utils.cpp_extension``: g++ and ninja, about
40 s once), checks its outputs and gradients against :class:`sb3_hepn.nn.egn.EGNLayer` on random
graphs, and times it side by side with the eager layer and inside whole HEPN-PPO updates.

Run: ``python -m benchmarks.fused_edges [--agents 4 8] [--threads 2] [--out results/probes/fused_edges.jsonl]``
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import sysconfig
import time
from collections.abc import Callable, Iterator
from typing import Any

import torch
from torch import Tensor

from sb3_hepn.nn.egn import EGNLayer, edge_weights

SOURCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "fused_edges.cpp")
#: the widths the kernel is compiled for: message_dim, coord_hidden_dim, channels, dimensions
KERNEL_SHAPE = (16, 16, 2, 2)


def build() -> tuple[Any, float]:
    """Compile (or load from torch's extension cache) the kernel; returns it and the seconds taken.

    torch looks for ``ninja`` on ``PATH``; the interpreter's own scripts folder (where ``pip install
    ninja`` puts it) is searched too, so a virtual environment need not be activated.
    """
    from torch.utils.cpp_extension import load

    start = time.perf_counter()
    path = os.environ.get("PATH", "")
    os.environ["PATH"] = os.pathsep.join(p for p in (path, sysconfig.get_path("scripts")) if p)
    try:
        ext = load(
            "sb3_hepn_fused_edges",
            [SOURCE],
            extra_cflags=["-O3", "-march=native", "-fopenmp", "-ffast-math"],
            extra_ldflags=["-fopenmp"],
        )
    finally:
        os.environ["PATH"] = path
    return ext, time.perf_counter() - start


class FusedEdges(torch.autograd.Function):
    """``(a, b, X, w, weights...) -> (xupd, magg)`` through the kernel, forward and backward."""

    @staticmethod
    def forward(ctx, ext, eps, a, b, X, w, We, W2, b2, W3, b3, W4):  # noqa: D102
        inputs = [t.contiguous() for t in (a, b, X, w, We, W2, b2, W3, b3, W4)]
        xupd, magg = ext.forward(*inputs, eps)
        ctx.save_for_backward(xupd, magg, *inputs)
        ctx.ext, ctx.eps = ext, eps
        return xupd, magg

    @staticmethod
    def backward(ctx, grad_xupd, grad_magg):  # noqa: D102
        xupd, magg, *inputs = ctx.saved_tensors
        grads = ctx.ext.backward(grad_xupd.contiguous(), grad_magg.contiguous(), xupd, magg, *inputs, ctx.eps)
        return (None, None, *grads)


def fused_layer_forward(
    ext: Any, layer: EGNLayer, X: Tensor, H: Tensor, A: Tensor, mask: Tensor, free: bool = False
) -> tuple[Tensor, Tensor]:
    """:meth:`EGNLayer.forward` with its edge block in the kernel (same inputs, same outputs).

    :param free: skip the edge block (zero updates: wrong outputs), which bounds what any edge
        kernel could save; everything around it runs as usual
    """
    _check_layer(layer, X)
    w = edge_weights(A, mask)
    a, b = layer.w_i(H), layer.w_j(H)
    if free:
        xupd, m_agg = torch.zeros_like(X), 0.0 * (a + b)
    else:
        xupd, m_agg = FusedEdges.apply(
            ext,
            layer.eps,
            a,
            b,
            X,
            w,
            layer.w_e.weight,
            layer.phi_e[1].weight,
            layer.phi_e[1].bias,
            layer.phi_x[0].weight,
            layer.phi_x[0].bias,
            layer.phi_x[2].weight,
        )
    H = torch.where(mask[..., None], H + layer.phi_h(torch.cat([H, m_agg], -1)), H)
    return X + xupd, H


def _check_layer(layer: EGNLayer, X: Tensor) -> None:
    shape = (layer.phi_e[1].out_features, layer.phi_x[0].out_features, *X.shape[-2:])
    if shape != KERNEL_SHAPE:
        raise ValueError(
            f"the kernel is compiled for (message_dim, coord_hidden_dim, channels, dimensions) = "
            f"{KERNEL_SHAPE}, got {shape}"
        )


@contextlib.contextmanager
def fused_egn_layers(ext: Any, free: bool = False) -> Iterator[None]:
    """Within the block every :class:`EGNLayer` runs its edge block in the kernel (or skips it, if
    ``free``) while gradients are enabled (training); rollouts and traced inference keep the eager
    layer."""
    eager = EGNLayer.forward

    def forward(self: EGNLayer, X: Tensor, H: Tensor, A: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        if torch.is_grad_enabled() and not torch.jit.is_tracing():
            return fused_layer_forward(ext, self, X, H, A, mask, free)
        return eager(self, X, H, A, mask)

    EGNLayer.forward = forward  # type: ignore[method-assign]
    try:
        yield
    finally:
        EGNLayer.forward = eager  # type: ignore[method-assign]


def _outputs_and_gradients(
    layer: EGNLayer, run: Callable, X: Tensor, H: Tensor, A: Tensor, mask: Tensor, seed: int
) -> list[Tensor]:
    leaves = [X, H, A, *layer.parameters()]
    for leaf in leaves:
        leaf.grad = None
    x, h = run(X, H, A, mask)
    generator = torch.Generator().manual_seed(seed)
    cotangents = torch.randn(x.shape, generator=generator), torch.randn(h.shape, generator=generator)
    ((x * cotangents[0]).sum() + (h * cotangents[1]).sum()).backward()
    return [x.detach(), h.detach()] + [leaf.grad.clone() for leaf in leaves]


def check(ext: Any, cases: int = 12) -> float:
    """Largest relative difference (to the largest entry) between the kernel's and the eager layer's
    outputs and gradients (of X, H, A and every weight) on ``cases`` seeded random graphs with absent
    nodes, random edge weights and a coordinate MLP at full gain; raises above 1e-4."""
    worst = 0.0
    for case in range(cases):
        generator = torch.Generator().manual_seed(case)
        B, M = 32, (3, 4, 7, 9)[case % 4]
        torch.manual_seed(case)
        layer = EGNLayer(64, 2, coord_init_gain=1.0, message_dim=16)
        X = torch.randn(B, M, 2, 2, generator=generator).requires_grad_()
        H = torch.randn(B, M, 64, generator=generator).requires_grad_()
        mask = torch.rand(B, M, generator=generator) > 0.3
        mask[:, 0] = True
        A = (torch.rand(B, M, M, generator=generator) * (1 - torch.eye(M))).requires_grad_()
        eager = _outputs_and_gradients(layer, layer, X, H, A, mask, case)
        fused = _outputs_and_gradients(layer, functools.partial(fused_layer_forward, ext, layer), X, H, A, mask, case)
        for u, v in zip(eager, fused):
            worst = max(worst, ((u - v).abs().max() / u.abs().max().clamp_min(1e-12)).item())
    if worst > 1e-4:
        raise AssertionError(f"the kernel differs from EGNLayer: largest relative difference {worst:.2e}")
    return worst


def _min_ms(fn: Callable[[], Any], reps: int) -> float:
    fn()
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1000 * min(times)


def time_layer(ext: Any, n_nodes: int, rows: int = 2048, reps: int = 10) -> dict[str, float]:
    """Fastest of ``reps`` forward-and-backward passes of one default-width layer, eager and fused."""
    torch.manual_seed(0)
    layer = EGNLayer(64, 2, message_dim=16)
    X = torch.randn(rows, n_nodes, 2, 2, requires_grad=True)
    H = torch.randn(rows, n_nodes, 64, requires_grad=True)
    mask = torch.ones(rows, n_nodes, dtype=torch.bool)
    A = (1 - torch.eye(n_nodes)).expand(rows, n_nodes, n_nodes).contiguous()

    def step(run: Callable) -> Callable[[], None]:
        def go() -> None:
            x, h = run(X, H, A, mask)
            (x.sum() + h.sum()).backward()

        return go

    fused = step(functools.partial(fused_layer_forward, ext, layer))
    return {"eager_ms": _min_ms(step(layer), reps), "fused_ms": _min_ms(fused, reps)}


#: how an update runs its EGN layers' edge blocks in training
EDGE_BLOCKS = ("eager", "fused", "free")


def time_update(ext: Any, n_agents: int, edges: str, updates: int = 2) -> dict[str, float]:
    """Seconds per HEPN-PPO update (the throughput benchmark's Rendezvous cell: 4 copies, ``n_steps``
    200, one full batch, 5 epochs, chunks of 2048 rows), after a warm-up update.

    :param edges: one of :data:`EDGE_BLOCKS`: PyTorch, the kernel, or no edge block at all in
        training (an upper bound on what any edge kernel could save; the policy learns nothing sensible)
    """
    from sb3_hepn import HEPNPPO, make_vec_env

    venv = make_vec_env("rendezvous", 4, dict(n_agents=n_agents), seed=0)
    rows = 200 * venv.num_envs
    with contextlib.nullcontext() if edges == "eager" else fused_egn_layers(ext, free=edges == "free"):
        model = HEPNPPO(
            "HEPNPolicy", venv, n_steps=200, gradient_chunk_size=2048, seed=0, policy_kwargs=dict(layout=venv.layout)
        )
        model.learn(rows)
        start = time.perf_counter()
        model.learn(updates * rows, reset_num_timesteps=False)
    seconds = (time.perf_counter() - start) / updates
    return {"update_s": seconds, "agent_steps_per_s": rows / seconds}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, nargs="+", default=[4, 8], help="team sizes N (graphs of N nodes)")
    parser.add_argument("--threads", type=int, default=2, help="torch (and OpenMP) threads")
    parser.add_argument("--out", default=None, help="append one JSON line per measurement to this file")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    ext, compile_s = build()
    records: list[dict[str, Any]] = [{"what": "check", "max_rel_diff": check(ext), "compile_s": compile_s}]
    for n in args.agents:
        records.append({"what": "layer", "n_nodes": n, "rows": 2048, **time_layer(ext, n)})
        for edges in 2 * EDGE_BLOCKS:  # alternated, so drift hits all alike
            records.append({"what": "update", "n_agents": n, "edges": edges, **time_update(ext, n, edges)})
    for record in records:
        record["threads"] = args.threads
        print(json.dumps(record))
    if args.out:
        os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
        with open(args.out, "a") as f:
            f.writelines(json.dumps(record) + "\n" for record in records)


if __name__ == "__main__":
    main()

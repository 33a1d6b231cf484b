"""The neighbour readout: equivariant outputs at the first R nodes of an EGN's output graph.

EGNN's readout, shared by :class:`~sb3_hepn.nn.heads.EGNNHead` and HEPN's ``readout="neighbours"``::

    r_ij = X_j - X_i                                    (C, n) per neighbour j of readout node i
    m_ij = psi_e(h_i, h_j, Gram(r_ij), a_ij)            one more message round, to the readout nodes
    m_i  = sum_j a_ij m_ij / sum_j a_ij
    s_i  = phi_o(Gram(b_i), h_i, z_i, m_i)              b_i: B basis vectors, z_i: extra scalars

    action:  a_i = sum_j a_ij sum_c psi_x(m_ij)_c r_ij,c / sum_j a_ij  +  sum_b s_i,b b_i,b
    value:   s_i is a hidden-size invariant vector (phi_o ends in SiLU); V_i = phi_v(s_i)

Exactly O(n)-equivariant: every vector (``r_ij``, the basis) is a difference of equivariant
positions or a velocity, multiplied by scalars built from invariants only; the neighbour term
is a weighted mean over ``j``, so permuting the other nodes changes nothing. The neighbour term
keeps the action informative where every basis vector starts near 0 (an ego at the origin whose
coordinate update starts at phi_x's 1e-3 init).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from sb3_hepn.nn.egn import channel_pair_products, init_split_linear, split_first_layer, weighted_mean

OUTS = ("action", "value")


class NeighbourReadout(nn.Module):
    """See the module docstring.

    :param hidden_dim: size of the node features ``h``
    :param message_dim: size of the readout messages ``m_ij``
    :param n_channels: C, vector channels of ``X`` (the neighbour offsets ``r_ij``)
    :param n_basis: B, basis vectors ``b_i`` per readout node
    :param extra_dim: size of the extra invariant scalars ``z_i`` (0: none)
    :param out: ``"action"`` (B coefficients and the neighbour term) or ``"value"`` (features)
    :param value_head: with ``out="value"``, end in ``V = phi_v(s)``; False: return ``s``
    :param init_basis: the basis vectors that are live at initialisation, the first ``init_basis``
        (None: all). The others and the extra scalars then start at 0 (a residual branch behind a
        closed gate), and ``phi_o``'s first layer is initialised with the fan-in of the live inputs
        alone: the readout starts as one built without the others (the same weight distribution)
    """

    def __init__(
        self,
        hidden_dim: int,
        message_dim: int,
        n_channels: int,
        n_basis: int,
        extra_dim: int = 0,
        out: str = "action",
        value_head: bool = True,
        init_basis: int | None = None,
    ) -> None:
        super().__init__()
        if out not in OUTS:
            raise ValueError(f"out must be one of {OUTS}, got {out!r}")
        self.register_buffer("pairs", torch.triu_indices(n_channels, n_channels), persistent=False)
        self.register_buffer("ego_pairs", torch.triu_indices(n_basis, n_basis), persistent=False)
        edge_in = self.pairs.shape[1] + 1
        # the message's first layer on [h_i, h_j, e_ij], split: u_i h_i + u_j h_j + u_e e_ij
        self.u_i = nn.Linear(hidden_dim, message_dim)
        self.u_j = nn.Linear(hidden_dim, message_dim, bias=False)
        self.u_e = nn.Linear(edge_in, message_dim, bias=False)
        init_split_linear((self.u_i, self.u_j, self.u_e), 2 * hidden_dim + edge_in)
        self.psi_e = nn.Sequential(nn.SiLU(), nn.Linear(message_dim, message_dim), nn.SiLU())
        readout_in = self.ego_pairs.shape[1] + hidden_dim + extra_dim + message_dim
        if out == "action":
            self.psi_x = nn.Linear(message_dim, n_channels)
            self.phi_o = nn.Sequential(nn.Linear(readout_in, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, n_basis))
            self.phi_v = None
        else:
            self.psi_x = None
            self.phi_o = nn.Sequential(
                nn.Linear(readout_in, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, hidden_dim), nn.SiLU()
            )
            self.phi_v = nn.Linear(hidden_dim, 1) if value_head else None
        if init_basis is not None:  # the fan-in of the live inputs: basis pairs of the first init_basis, h_i, m_i
            init_split_linear((self.phi_o[0],), init_basis * (init_basis + 1) // 2 + hidden_dim + message_dim)

    def forward(self, X: Tensor, H: Tensor, A: Tensor, basis: Tensor, extra: Tensor | None = None) -> Tensor:
        """
        :param X: (B, M, C, n) node vectors (the EGN's output)
        :param H: (B, M, hid) node features (the EGN's output)
        :param A: (B, M, M) masked edge weights (zero diagonal, 0 at absent nodes)
        :param basis: (B, R, B_, n) the basis vectors of the first R nodes
        :param extra: (B, R, extra_dim) extra invariant scalars of those nodes, or None
        :return: (B, R, n) actions, (B, R, 1) values, or (B, R, hid) features (``value_head=False``)
        """
        R = basis.shape[1]
        r = X[:, None] - X[:, :R, None]  # (B, R, M, C, n)
        w = A[:, :R]  # (B, R, M), 0 on i = j and at absent nodes
        e = torch.cat([channel_pair_products(r, self.pairs), w[..., None]], -1)
        m = self.psi_e(split_first_layer(self.u_i, self.u_j, self.u_e, H[:, :R], H, e))  # (B, R, M, msg)
        scalars = [channel_pair_products(basis, self.ego_pairs), H[:, :R]]
        if extra is not None:
            scalars.append(extra)
        s = self.phi_o(torch.cat([*scalars, weighted_mean(w, m)], -1))
        if self.psi_x is None:
            return s if self.phi_v is None else self.phi_v(s)
        neighbours = weighted_mean(w, (self.psi_x(m)[..., None] * r).sum(3))  # (B, R, n)
        return neighbours + (s[..., None] * basis).sum(2)

"""Lower-level transition functions generated top-down by H(s2).

`BasisTransition` (eq. 9-10): f_s = sum_k w_k M_k. We read eq. 10 in its tabular form, one slice of each
basis matrix per action: s_hat_{t+1} = ReLU(s_t^T sum_k w_k M_k[a_t]). (A single matrix applied to the
concatenation [s_t; a_t] is additive in s_t and a_t before the ReLU and cannot represent grid moves on
one-hot positions; see docs/model.md.)

`RNNTransition` (eq. 11-13): x_t = [e, s_t, a_t], h_t = tanh(x_t W1 + b1 + h_{t-1} W2 + b2),
s_hat_{t+1} = ReLU(h_t W3 + b3).

Both split a transition into a part that does not depend on s2 (`lower_inputs`, computed once per episode
during inference, where the model is frozen) and the part that does (`step`).
"""

from __future__ import annotations

import math

import torch
from torch import nn


class BasisTransition(nn.Module):
    def __init__(self, obs_dim: int, n_actions: int, n_basis: int):
        super().__init__()
        self.obs_dim, self.n_actions, self.n_basis = obs_dim, n_actions, n_basis
        # M: (K, A, n, n); row i of M_k[a] is the k-th basis prediction of the next state from state i.
        self.M = nn.Parameter(torch.randn(n_basis, n_actions, obs_dim, obs_dim) / math.sqrt(obs_dim))

    def lower_inputs(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """u[b, t, k] = s_t^T M_k[a_t]: (B, T, n), (B, T) -> (B, T, K, n)."""
        b, t, n = s.shape
        flat_s, flat_a = s.reshape(b * t, n), a.reshape(b * t)
        out = s.new_zeros(b * t, self.n_basis, n)
        for act in range(self.n_actions):  # A is small (4 moves): one matmul per action
            idx = (flat_a == act).nonzero(as_tuple=True)[0]
            if idx.numel():
                m = self.M[:, act].permute(1, 0, 2).reshape(n, self.n_basis * n)  # (n, K*n)
                out = out.index_copy(0, idx, (flat_s[idx] @ m).view(-1, self.n_basis, n))
        return out.view(b, t, self.n_basis, n)

    def step(self, w: torch.Tensor, u: torch.Tensor, h: torch.Tensor | None = None):
        """Eq. 9-10 for one or many transitions: w (B, K), u (B, [T,] K, n) -> s_hat (B, [T,] n)."""
        if u.dim() == 4:
            w = w[:, None]
        return torch.relu(torch.einsum("...k,...kn->...n", w, u)), h

    def flops_per_transition(self) -> int:
        return 2 * self.obs_dim * self.n_basis * self.obs_dim + 2 * self.n_basis * self.obs_dim


class RNNTransition(nn.Module):
    def __init__(self, obs_dim: int, n_actions: int, embed_dim: int, hidden: int):
        super().__init__()
        self.obs_dim, self.n_actions, self.hidden = obs_dim, n_actions, hidden
        self.W1_e = nn.Linear(embed_dim, hidden, bias=False)  # e-part of W1
        self.W1_sa = nn.Linear(obs_dim + n_actions, hidden)  # [s_t, a_t]-part of W1, with b1
        self.W2 = nn.Linear(hidden, hidden)  # h_{t-1} W2 + b2
        self.W3 = nn.Linear(hidden, obs_dim)  # h_t W3 + b3

    def lower_inputs(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """[s_t, a_t] W1 + b1: (B, T, n), (B, T) -> (B, T, hidden)."""
        onehot = nn.functional.one_hot(a, self.n_actions).to(s.dtype)
        return self.W1_sa(torch.cat([s, onehot], dim=-1))

    def step(self, e: torch.Tensor, u: torch.Tensor, h: torch.Tensor | None = None):
        """Eq. 12-13 for one transition: e (B, E), u (B, hidden), h_{t-1} (B, hidden) -> s_hat, h_t."""
        if h is None:
            h = u.new_zeros(u.shape[0], self.hidden)
        h = torch.tanh(u + self.W1_e(e) + self.W2(h))
        return torch.relu(self.W3(h)), h

    def unroll(self, e: torch.Tensor, u: torch.Tensor, h: torch.Tensor | None = None):
        """All T transitions, teacher-forced: u (B, T, hidden) -> s_hat (B, T, n), h_T."""
        top = self.W1_e(e)  # (B, hidden), the same at every t
        if h is None:
            h = u.new_zeros(u.shape[0], self.hidden)
        hs = []
        for t in range(u.shape[1]):
            h = torch.tanh(u[:, t] + top + self.W2(h))
            hs.append(h)
        return torch.relu(self.W3(torch.stack(hs, dim=1))), h

    def flops_per_transition(self) -> int:
        n_in = self.W1_sa.in_features
        return 2 * self.hidden * (n_in + self.W1_e.in_features + self.hidden + self.obs_dim)

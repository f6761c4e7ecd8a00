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

from apclab.kernels import linear, matmul_autograd


def _one_hot(x: torch.Tensor) -> bool:
    """Whether every row of x (R, n) is one-hot: values >= 0, each row's largest 1 and its sum 1."""
    return bool(x.min() >= 0) and bool((x.amax(-1) == 1).all()) and bool((x.sum(-1) == 1).all())


class BasisTransition(nn.Module):
    def __init__(self, obs_dim: int, n_actions: int, n_basis: int, matmul: str = "torch", init: str = "random"):
        super().__init__()
        self.obs_dim, self.n_actions, self.n_basis = obs_dim, n_actions, n_basis
        # M: (K, A, n, n); row i of M_k[a] is the k-th basis prediction of the next state from state i.
        noise = torch.randn(n_basis, n_actions, obs_dim, obs_dim) / math.sqrt(obs_dim)
        if init == "identity":  # every M_k[a] starts as copying s_t, the noise tells the K apart
            noise = torch.eye(obs_dim) + 0.01 * noise
        self.M = nn.Parameter(noise)
        self.matmul = matmul  # kernels of the frozen-model products (kernels.py)
        self._kept: dict[str, tuple[tuple[int, int], torch.Tensor]] = {}  # layouts of M, while M is unchanged

    def _kept_layout(self, name: str, make) -> torch.Tensor:
        """`make(M)` (a copy of M laid out anew), kept until M changes (its version counter or storage), so that
        inference on a frozen model does not copy M on every call."""
        key = (self.M._version, self.M.data_ptr())
        if name not in self._kept or self._kept[name][0] != key:
            self._kept[name] = (key, make(self.M.detach()))
        return self._kept[name][1]

    def _by_action(self) -> torch.Tensor:
        """M regrouped as (A, n, K*n), one product per action (kept, without autograd: `_kept_layout`)."""
        k, n = self.n_basis, self.obs_dim
        if torch.is_grad_enabled() and self.M.requires_grad:
            return self.M.permute(1, 2, 0, 3).reshape(self.n_actions, n, k * n)
        return self._kept_layout("by_action", lambda m: m.permute(1, 2, 0, 3).reshape(self.n_actions, n, k * n))

    def by_cells(self) -> torch.Tensor:
        """M laid out as (A n, n, K), contiguous: row a n + i holds s^T M[:, a] for s one-hot at cell i, K values
        to a cell, as the compiled kernels read it (kept: `_kept_layout`)."""
        n = self.obs_dim
        return self._kept_layout("by_cells", lambda m: m.permute(1, 2, 3, 0).reshape(self.n_actions * n, n, -1)
                                 .contiguous())

    def one_hot_rows(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor | None:
        """Where every row of s (R, n) is one-hot and every action a (R,) in 0..A-1: the row a n + i of M laid
        out as (A n, n, K) that each s^T M[:, a] is (i the cell that is on), (R,) int64; otherwise None."""
        from apclab import online_kernels

        rows = torch.empty(len(s), dtype=torch.int64)
        a = a.to(torch.int64)
        fits = online_kernels.one_hot_rows(s.contiguous().numpy(), a.contiguous().numpy(), self.n_actions,
                                           rows.numpy())
        return rows if fits else None

    def error_grad_rows(self, w: torch.Tensor, rows: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """`error_grad` for one-hot s_t given as `one_hot_rows` (CPU, no autograd): the rows are read from M in
        place by one compiled call, nothing gathered; each episode alone, so that its gradient does not depend
        on the batch. w (B, K), rows (B,) and target (B, n), or rows (B, t) and target (B, t, n) for the mean
        over t transitions (window `seen`) -> (B, K)."""
        from apclab import online_kernels  # numba compiles (or loads its cache) on first use

        if rows.dim() == 1:
            rows, target = rows[:, None], target[:, None]
        w = w.contiguous()
        g_w = torch.empty_like(w)
        online_kernels.gathered_error_grads(w.numpy(), rows.contiguous().numpy(), self.by_cells().numpy(),
                                            target.contiguous().numpy(), 2.0 / rows.shape[1], g_w.numpy())
        return g_w

    def inputs_of_rows(self, rows: torch.Tensor) -> torch.Tensor:
        """The inputs s^T M[:, a] that `one_hot_rows` stand for, gathered: rows (...) -> (..., K, n)."""
        n, k = self.obs_dim, self.n_basis
        flat = self._by_action().reshape(self.n_actions * n, k * n).index_select(0, rows.reshape(-1))
        return flat.view(*rows.shape, k, n)

    def lower_inputs(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """u[b, t, k] = s_t^T M_k[a_t]: (B, T, n), (B, T) -> (B, T, K, n)."""
        b, t, n = s.shape
        k = self.n_basis
        flat_s, flat_a = s.reshape(b * t, n), a.reshape(b * t)
        if b * t == 1:  # one transition (online inference): K products s^T M_k[a], no regrouping of M
            return torch.matmul(flat_s, self.M[:, int(flat_a)]).view(b, t, k, n)
        by_action = self._by_action()  # (A, n, K*n): M[:, a] per row
        grad = torch.is_grad_enabled() and self.M.requires_grad
        if not grad and _one_hot(flat_s) and bool(((flat_a >= 0) & (flat_a < self.n_actions)).all()):
            # a one-hot s_t picks one row of M[:, a_t]: gathered, the same values as the products (1 x and 0 x
            # are exact), without their passes over the (B T, n) x (n, K n) operands
            return self.inputs_of_rows((flat_a * n + flat_s.argmax(-1)).view(b, t))
        out = s.new_zeros(b * t, k, n) if grad else s.new_empty(b * t, k, n)
        covered = 0
        for act in range(self.n_actions):  # A is small (4 moves): one matmul per action
            idx = (flat_a == act).nonzero(as_tuple=True)[0]
            if not idx.numel():
                continue
            covered += idx.numel()
            if grad:
                out = out.index_copy(0, idx, (flat_s[idx] @ by_action[act]).view(-1, k, n))
            else:  # inference, model frozen: in place, on the fastest kernels (one row too: batch invariance)
                u = linear(flat_s[idx], by_action[act].t(), matmul=self.matmul, min_rows=1)
                out.index_copy_(0, idx, u.view(-1, k, n))
        if not grad and covered < b * t:  # an action outside 0..A-1 contributes nothing, as with autograd
            out[(flat_a < 0) | (flat_a >= self.n_actions)] = 0
        return out.view(b, t, k, n)

    def step(self, w: torch.Tensor, u: torch.Tensor, h: torch.Tensor | None = None):
        """Eq. 9-10 for one or many transitions: w (B, K), u (B, [T,] K, n) -> s_hat (B, [T,] n)."""
        if u.dim() == 4:
            w = w[:, None]
        return torch.relu(torch.einsum("...k,...kn->...n", w, u)), h

    def predict(self, w: torch.Tensor, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Eq. 9-10 for all T transitions of each episode: w (B, K), s (B, T, n), a (B, T) -> s_hat (B, T, n).

        Two contraction orders give the same sum: contract each s_t with every basis matrix, then mix by w
        (`lower_inputs`, 2 n K n per transition), or mix the K basis matrices into each episode's own
        sum_k w_k M_k[a] once (2 K A n n per episode), then apply it (2 A n n per transition, with s_t placed in
        a_t's slot of an A n vector). The cheaper one is taken: mixing first once T is more than about A.
        """
        b, t, n = s.shape
        if not self.mix_first(t):
            return self.step(w, self.lower_inputs(s, a))[0]
        k, na = self.n_basis, self.n_actions
        # (B, A*n, n): row a*n+i is sum_k w_k M_k[a, i]
        mix = matmul_autograd(w, self.M.reshape(k, na * n * n).t(), self.matmul).view(b, na * n, n)
        x = (nn.functional.one_hot(a, na).to(s.dtype)[..., None] * s[..., None, :]).reshape(b, t, na * n)
        return torch.relu(torch.bmm(x, mix))  # (B, T, n)

    def mix_first(self, t: int) -> bool:
        """Whether `predict` mixes the basis matrices first for episodes of t transitions (fewer FLOPs)."""
        return self.flops_predict(t, True) < self.flops_predict(t, False)

    def flops_predict(self, t: int, mix_first: bool | None = None) -> int:
        """FLOPs of `predict`'s forward for one episode of t transitions, in the given order (default: taken)."""
        n, k, na = self.obs_dim, self.n_basis, self.n_actions
        if mix_first is None:
            mix_first = self.mix_first(t)
        if mix_first:
            return 2 * k * na * n * n + 2 * t * na * n * n
        return t * (2 * n * k * n + 2 * k * n)

    def error_grad(self, w: torch.Tensor, u: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """The gradient in w of eq. 1's error term, summed over episodes, without autograd.

        w (B, K), u (B, K, n), target (B, n): E_b = ||ReLU(w_b u_b) - target_b||^2. With u (B, t, K, n) and
        target (B, t, n), E_b is the mean over the t transitions (inference window `seen`). -> (B, K).
        """
        # The forward sum over k is written elementwise, not as a batched product: MKL's batched GEMV rounds an
        # episode's sum differently depending on its place in the batch (for n = 25), the elementwise sum does
        # not; the product for g_w rounds the same anywhere (tests/test_fast_paths.py: batch invariance).
        b, n = u.shape[0], u.shape[-1]
        if u.dim() == 3:
            pre = (w[:, :, None] * u).sum(1)  # (B, n)
            g = torch.ops.aten.threshold_backward((pre.clamp_min(0) - target).mul_(2), pre, 0)
            return torch.bmm(g[:, None], u.transpose(1, 2))[:, 0]  # (B, K)
        t = u.shape[1]
        pre = (w[:, None, :, None] * u).sum(2)  # (B, t, n)
        g = torch.ops.aten.threshold_backward((pre.clamp_min(0) - target).mul_(2 / t), pre, 0)
        g_w = torch.bmm(g.reshape(b * t, 1, n), u.reshape(b * t, -1, n).transpose(1, 2))  # (B*t, 1, K)
        return g_w.view(b, t, -1).sum(1)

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

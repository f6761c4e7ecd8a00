"""The basis variant's inference steps compiled with numba: one online agent's whole step, the pieces between
the products of N agents' rows (`AgentsS2Inference`), and batched training's error term on one-hot inputs read
as rows of M in place (`BasisTransition.error_grad_rows`).

For one agent the arrays of eq. 1-2 are vectors of a few hundred values: a torch op's dispatch (about 20 us
here) and even a numpy call's (about 1 us) cost more than its arithmetic, so `OneAgentS2Inference` runs the
whole step (the basis inputs, the hypernet's forward, the error's gradient in the mixture weights, its way back
to s2, Adam) as one compiled call. The hypernet's weights are held once, as W^T (a row per input unit): the
forward pass sums the rows of the inputs that are on (`_rows_times`: y += sum_i x[i] row_i, four rows a pass,
multiply-adds fused; a ReLU unit that is off is skipped), and the gradient goes back through the same rows as
dot products, one per input unit that is on (`_masked_dots`; the others' gradient is 0 through their ReLU). One
layout rather than W^T for the forward and W for the gradient halves the bytes a step reads (0.85 MB for the
paper's hypernet, which then fits a core's L2 beside the env). Skipping zeros leaves every finite result as it
was; sums run in another order than torch's (the dot products reassociated, so that they vectorize), so s2
agrees with `S2Inference` to rounding, not bitwise.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True, fastmath={"contract"})
def _axpy(y: np.ndarray, a: float, row: np.ndarray) -> None:  # y += a * row
    if a != 0:
        for j in range(y.shape[0]):
            y[j] += a * row[j]


@numba.njit(cache=True, nogil=True, fastmath={"contract"})
def _rows_times(y: np.ndarray, x: np.ndarray, rows: np.ndarray, nonzero: np.ndarray) -> None:
    """y += sum_i x[i] rows[i] over the i with x[i] != 0 (found first, without a branch per row), four rows a
    pass so that y is loaded and stored a quarter as often."""
    count = 0
    for i in range(x.shape[0]):
        nonzero[count] = i
        count += x[i] != 0
    i = 0
    while i + 4 <= count:
        i0, i1, i2, i3 = nonzero[i], nonzero[i + 1], nonzero[i + 2], nonzero[i + 3]
        a0, a1, a2, a3 = x[i0], x[i1], x[i2], x[i3]
        r0, r1, r2, r3 = rows[i0], rows[i1], rows[i2], rows[i3]
        for j in range(y.shape[0]):
            y[j] += a0 * r0[j] + a1 * r1[j] + a2 * r2[j] + a3 * r3[j]
        i += 4
    while i < count:
        _axpy(y, x[nonzero[i]], rows[nonzero[i]])
        i += 1


@numba.njit(cache=True, nogil=True, fastmath={"contract", "reassoc"})
def _dot(a: np.ndarray, b: np.ndarray) -> float:
    """a . b, summed in the arrays' own precision (started from the first product, so that fp32 stays fp32),
    reassociated so that it vectorizes."""
    acc = a[0] * b[0]
    for j in range(1, a.shape[0]):
        acc += a[j] * b[j]
    return acc


@numba.njit(cache=True, nogil=True, fastmath={"contract", "reassoc"})
def _masked_dots(out: np.ndarray, rows: np.ndarray, g: np.ndarray, on: np.ndarray, nonzero: np.ndarray) -> None:
    """out[i] = rows[i] . g where on[i] > 0, else 0: a layer's gradient back through W^T's rows, with its input
    units' ReLU applied (`on` holds their activations). Four rows a pass, so that g is loaded a quarter as
    often; each dot summed as `_dot` sums it."""
    count = 0
    for i in range(out.shape[0]):
        out[i] = 0.0
        nonzero[count] = i
        count += on[i] > 0
    i = 0
    while i + 4 <= count:
        i0, i1, i2, i3 = nonzero[i], nonzero[i + 1], nonzero[i + 2], nonzero[i + 3]
        r0, r1, r2, r3 = rows[i0], rows[i1], rows[i2], rows[i3]
        a0, a1, a2, a3 = r0[0] * g[0], r1[0] * g[0], r2[0] * g[0], r3[0] * g[0]
        for j in range(1, g.shape[0]):
            a0 += r0[j] * g[j]
            a1 += r1[j] * g[j]
            a2 += r2[j] * g[j]
            a3 += r3[j] * g[j]
        out[i0], out[i1], out[i2], out[i3] = a0, a1, a2, a3
        i += 4
    while i < count:
        out[nonzero[i]] = _dot(rows[nonzero[i]], g)
        i += 1


@numba.njit(cache=True, nogil=True, fastmath={"contract"})
def _lower_inputs(s: np.ndarray, Mt: np.ndarray, a: int, u: np.ndarray) -> None:
    """u = s^T M[:, a] (eq. 9's s2-independent part) with M laid out as Mt (A, n, n, K): u[j, k] = sum_i s[i]
    M_k[a][i, j], u (n, K) written in place; a row of Mt per input cell, added where s is not 0."""
    flat, rows = u.reshape(-1), Mt[a]
    flat[:] = 0
    for i in range(s.shape[0]):
        if s[i] != 0:
            row = rows[i].reshape(-1)
            for j in range(flat.shape[0]):
                flat[j] += s[i] * row[j]


@numba.njit(cache=True, nogil=True)
def inference_steps(s2: np.ndarray, m: np.ndarray, v: np.ndarray, k: int, w_in_t: np.ndarray, b_in: np.ndarray,
                    w_hid_t: np.ndarray, b_hid: np.ndarray, w_out_t: np.ndarray, b_out: np.ndarray,
                    M: np.ndarray, s: np.ndarray, a: int, u: np.ndarray, target: np.ndarray,
                    lam: float, eta: float, beta1: float, beta2: float, eps: float, steps: int,
                    acts: np.ndarray) -> int:
    """The newest transition's basis inputs, then `steps` Adam steps on s2 down eq. 1 for one agent, in place
    on s2 (d,), m (d,), v (d,); returns the new Adam step count (k is the count before).

    The hypernet's layers come as W^T (rows are input units): w_in_t (d, H), w_hid_t (L-1, H, H), w_out_t
    (H, K), and their biases, and M as Mt (A, n, n, K). First u[-1] = s^T M[:, a] (eq. 9's s2-independent
    part, `_lower_inputs`; s (n,)); then u (t, n, K) and target (t, n) are the transitions whose mean error is
    descended (t = 1: the newest, window `current`). acts (L, H) holds the hidden activations."""
    _lower_inputs(s, M, a, u[u.shape[0] - 1])
    return _steps(s2, m, v, k, w_in_t, b_in, w_hid_t, b_hid, w_out_t, b_out, u, target, lam, eta, beta1, beta2,
                  eps, steps, acts)


@numba.njit(cache=True, nogil=True)
def agents_inference_steps(s2: np.ndarray, m: np.ndarray, v: np.ndarray, k: np.ndarray, w_in_t: np.ndarray,
                           b_in: np.ndarray, w_hid_t: np.ndarray, b_hid: np.ndarray, w_out_t: np.ndarray,
                           b_out: np.ndarray, M: np.ndarray, s: np.ndarray, a: np.ndarray, target: np.ndarray,
                           lam: float, eta: float, beta1: float, beta2: float, eps: float, steps: int,
                           acts: np.ndarray, u: np.ndarray) -> None:
    """`inference_steps` for N agents on their newest transitions (window `current`), one after the other in
    one call: s2, m, v (N, d) and the step counts k (N,) in place; s (N, n), a (N,), target (N, n); u (1, n, K)
    and acts (L, H) are scratch. Each agent's s2 is the one it would have alone, bit for bit."""
    for i in range(s2.shape[0]):
        _lower_inputs(s[i], M, a[i], u[0])
        k[i] = _steps(s2[i], m[i], v[i], k[i], w_in_t, b_in, w_hid_t, b_hid, w_out_t, b_out, u, target[i:i + 1],
                      lam, eta, beta1, beta2, eps, steps, acts)


@numba.njit(cache=True, nogil=True)
def agents_lower_inputs(s: np.ndarray, Mt: np.ndarray, a: np.ndarray, u: np.ndarray) -> None:
    """`_lower_inputs` for each of N agents: s (N, n), a (N,), Mt (A, n, n, K) -> u (N, n, K)."""
    for i in range(s.shape[0]):
        _lower_inputs(s[i], Mt, a[i], u[i])


@numba.njit(cache=True, nogil=True)
def add_bias(z: np.ndarray, b: np.ndarray, relu: bool) -> None:
    """z (N, H) += b in place, then the ReLU where `relu`: a layer's output after its product."""
    for i in range(z.shape[0]):
        row = z[i]
        for j in range(row.shape[0]):
            x = row[j] + b[j]
            row[j] = x if not relu or x > 0 else 0.0


@numba.njit(cache=True, nogil=True)
def through_relu(g: np.ndarray, acts: np.ndarray) -> None:
    """g (N, H) set to 0 where acts (N, H) is not > 0: a gradient back through the ReLU that made acts."""
    for i in range(g.shape[0]):
        for j in range(g.shape[1]):
            if not acts[i, j] > 0:
                g[i, j] = 0.0


@numba.njit(cache=True, nogil=True)
def agents_error_grads(w: np.ndarray, u: np.ndarray, target: np.ndarray, g_w: np.ndarray) -> None:
    """`_error_grad` for each of N agents' newest transition: w (N, K), u (N, n, K), target (N, n) -> g_w (N, K)."""
    e, on = np.empty(u.shape[1], w.dtype), np.empty(u.shape[1], np.int64)
    for i in range(w.shape[0]):
        _error_grad(w[i], u[i:i + 1], target[i:i + 1], g_w[i], e, on)


@numba.njit(cache=True, nogil=True)
def one_hot_rows(s: np.ndarray, a: np.ndarray, n_actions: int, rows: np.ndarray) -> bool:
    """Whether every row of s (R, n) is one-hot (one value 1, the others 0) and every action a (R,) in
    0..n_actions-1; if so rows (R,) holds a n + the cell that is on. One pass, stopping at the first that is not."""
    n = s.shape[1]
    for i in range(s.shape[0]):
        if not 0 <= a[i] < n_actions:
            return False
        on = -1
        for j in range(n):
            x = s[i, j]
            if x == 1 and on < 0:
                on = j
            elif x != 0:
                return False
        if on < 0:
            return False
        rows[i] = a[i] * n + on
    return True


@numba.njit(cache=True, nogil=True)
def gathered_error_grads(w: np.ndarray, rows: np.ndarray, cells: np.ndarray, target: np.ndarray, scale: float,
                         g_w: np.ndarray) -> None:
    """`_error_grad` for one-hot s_t, times `scale`: the inputs s_t^T M[:, a_t] of episode i's transition t are
    row rows[i, t] of M laid out as cells (A n, n, K) (the row of s_t's cell under a_t), read in place rather
    than gathered. w (B, K), rows (B, t), target (B, t, n) -> g_w (B, K), summed over the t transitions. Each
    episode alone, so its result does not depend on the batch. (The row is taken here, not in a function
    between: passing `cells[rows[i, t]]` down as an argument cost a fifth of the time.)"""
    e, on = np.empty(cells.shape[1], w.dtype), np.empty(cells.shape[1], np.int64)
    for i in range(w.shape[0]):
        g, w_i = g_w[i], w[i]
        g[:] = 0
        for t in range(rows.shape[1]):
            u = cells[rows[i, t]]
            _add_rows(g, u, e, on, _cells_on(w_i, u, target[i, t], e, on))
        for kk in range(g.shape[0]):
            g[kk] *= scale


@numba.njit(cache=True, nogil=True)
def agents_adam(s2: np.ndarray, m: np.ndarray, v: np.ndarray, k: np.ndarray, g_s2: np.ndarray, scale: float,
                lam: float, eta: float, beta1: float, beta2: float, eps: float) -> None:
    """`_adam` for each of N agents, each with its own step count: s2, m, v (N, d) and k (N,) in place."""
    for i in range(s2.shape[0]):
        k[i] = _adam(s2[i], m[i], v[i], k[i], g_s2[i], scale, lam, eta, beta1, beta2, eps)


@numba.njit(cache=True, nogil=True)
def _steps(s2: np.ndarray, m: np.ndarray, v: np.ndarray, k: int, w_in_t: np.ndarray, b_in: np.ndarray,
           w_hid_t: np.ndarray, b_hid: np.ndarray, w_out_t: np.ndarray, b_out: np.ndarray, u: np.ndarray,
           target: np.ndarray, lam: float, eta: float, beta1: float, beta2: float, eps: float, steps: int,
           acts: np.ndarray) -> int:
    """The Adam steps of `inference_steps`, on inputs u (t, n, K) already made."""
    d, layers, n_basis = s2.shape[0], acts.shape[0], w_out_t.shape[1]
    t_len = u.shape[0]
    w = np.empty(n_basis, s2.dtype)
    g_w = np.empty(n_basis, s2.dtype)
    g = np.empty(acts.shape[1], s2.dtype)
    g_next = np.empty(acts.shape[1], s2.dtype)
    g_s2 = np.empty(d, s2.dtype)
    nonzero = np.empty(max(d, n_basis, acts.shape[1]), np.int64)
    e, on = np.empty(u.shape[1], s2.dtype), np.empty(u.shape[1], np.int64)
    scale = 2.0 / t_len
    for _ in range(steps):
        # forward: acts[l] = ReLU(W_l acts[l-1] + b_l), w = W_out acts[L-1] + b_out (eq. 8)
        x = acts[0]
        x[:] = b_in
        _rows_times(x, s2, w_in_t, nonzero)
        np.maximum(x, 0, x)
        for layer in range(layers - 1):
            y = acts[layer + 1]
            y[:] = b_hid[layer]
            _rows_times(y, acts[layer], w_hid_t[layer], nonzero)
            np.maximum(y, 0, y)
        w[:] = b_out
        _rows_times(w, acts[layers - 1], w_out_t, nonzero)
        _error_grad(w, u, target, g_w, e, on)
        # back through the hypernet to s2, each layer's gradient through its inputs' ReLU
        _masked_dots(g, w_out_t, g_w, acts[layers - 1], nonzero)
        for layer in range(layers - 1, 0, -1):
            _masked_dots(g_next, w_hid_t[layer - 1], g, acts[layer - 1], nonzero)
            g, g_next = g_next, g
        for i in range(d):
            g_s2[i] = _dot(w_in_t[i], g)
        k = _adam(s2, m, v, k, g_s2, scale, lam, eta, beta1, beta2, eps)
    return k


@numba.njit(cache=True, nogil=True)
def _error_grad(w: np.ndarray, u: np.ndarray, target: np.ndarray, g_w: np.ndarray, e: np.ndarray,
                on: np.ndarray) -> None:
    """The error's gradient in the mixture weights w (K,), up to eq. 1's factor 2/t: the sum over t of
    (ReLU(w u_t) - target_t) ReLU'(w u_t) u_t (eq. 9-10); u (t, n, K) (a row of K values per cell, so that the
    sums over K vectorize), target (t, n); e (n,) and on (n,) scratch.

    Each transition in two passes: every cell's w . u_j first, the cells whose ReLU is on and their errors
    packed into `on` and `e` (`_cells_on`: independent sums with no branch between them, so they overlap); then
    g_w += e_j u_j over those cells in their order, four a pass (`_add_rows`). Each g_w[k] gets the same
    products added in the same order as one loop over the cells that skips the ones off, so the result is that
    loop's to the bit, 1.6x faster (n = 25, K = 32, half the cells on: benchmarks/error_kernel.py)."""
    g_w[:] = 0
    for t in range(u.shape[0]):
        u_t = u[t]
        _add_rows(g_w, u_t, e, on, _cells_on(w, u_t, target[t], e, on))


@numba.njit(cache=True, nogil=True, fastmath={"contract", "reassoc"})
def _cells_on(w: np.ndarray, u: np.ndarray, target: np.ndarray, e: np.ndarray, on: np.ndarray) -> int:
    """How many cells j of u (n, K) have w . u_j > 0; their indices packed into on, their errors
    w . u_j - target_j into e, in the cells' order."""
    m = 0
    for j in range(u.shape[0]):
        p = _dot(w, u[j])
        e[m] = p - target[j]
        on[m] = j
        m += p > 0
    return m


@numba.njit(cache=True, nogil=True, fastmath={"contract"})
def _add_rows(g: np.ndarray, u: np.ndarray, e: np.ndarray, on: np.ndarray, m: int) -> None:
    """g += sum over q < m of e[q] u[on[q]], added in the order of q (not reassociated), four rows a pass over
    g so that g[k] stays in a register between them."""
    q = 0
    while q + 4 <= m:
        e0, e1, e2, e3 = e[q], e[q + 1], e[q + 2], e[q + 3]
        u0, u1, u2, u3 = u[on[q]], u[on[q + 1]], u[on[q + 2]], u[on[q + 3]]
        for k in range(g.shape[0]):
            g[k] = (((g[k] + e0 * u0[k]) + e1 * u1[k]) + e2 * u2[k]) + e3 * u3[k]
        q += 4
    while q < m:
        e0, u0 = e[q], u[on[q]]
        for k in range(g.shape[0]):
            g[k] += e0 * u0[k]
        q += 1


@numba.njit(cache=True, nogil=True)
def _adam(s2: np.ndarray, m: np.ndarray, v: np.ndarray, k: int, g_s2: np.ndarray, scale: float, lam: float,
          eta: float, beta1: float, beta2: float, eps: float) -> int:
    """torch.optim.Adam's update of s2 (d,) in place, on the gradient scale * g_s2 + 2 lam s2 (the prior's);
    returns the step count after it."""
    k += 1
    bias1 = 1.0 - beta1**k
    root2 = (1.0 - beta2**k) ** 0.5
    for i in range(s2.shape[0]):
        gi = g_s2[i] * scale + 2.0 * lam * s2[i]
        m[i] = beta1 * m[i] + (1.0 - beta1) * gi
        v[i] = beta2 * v[i] + (1.0 - beta2) * gi * gi
        s2[i] -= (eta / bias1) * m[i] / (np.sqrt(v[i]) / root2 + eps)
    return k


@numba.njit(cache=True, nogil=True, fastmath={"contract", "reassoc"})
def one_loop_error_grads(w: np.ndarray, rows: np.ndarray, cells: np.ndarray, target: np.ndarray, scale: float,
                         g_w: np.ndarray) -> None:
    """`gathered_error_grads` as one loop over the cells that skips those whose ReLU is off (how it was written
    before `_cells_on` and `_add_rows` split it): the reference that kernel must equal to the bit
    (tests/test_fast_paths.py) and the baseline it is timed against (benchmarks/error_kernel.py)."""
    for i in range(w.shape[0]):
        g_w[i] = 0
        for t in range(rows.shape[1]):
            u = cells[rows[i, t]]
            for j in range(u.shape[0]):
                e = _dot(w[i], u[j])
                if e > 0:
                    e -= target[i, t, j]
                    for kk in range(g_w.shape[1]):
                        g_w[i, kk] += e * u[j, kk]
        for kk in range(g_w.shape[1]):
            g_w[i, kk] *= scale

"""BatchNorm for channels-last batches on the CPU, in two compiled passes each way.

The image model's convolutions run on channels-last (NHWC) batches, where oneDNN is 1.3-1.7x faster at the
`small` preset's widths than on NCHW (docs/performance.md). torch's BatchNorm kernels are the other way round:
3-4x slower on a channels-last batch of 8 channels than on NCHW. A channels-last batch (N, C, H, W) is, in
memory, M = N H W rows of C values, so BatchNorm is per-column statistics of an (M, C) matrix: here one pass
sums each column and its squares (in float64), a second writes x * scale + shift; backward, one pass sums g and
g (x - mean) per column, a second writes the input gradient as a * g + b * x + c. The rows are read as rows of
16 C values (`_fold`), so that the loops run over a whole cache line of columns at once. The results are
torch's to rounding (tests/test_vision.py).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np
import torch
from torch import nn

CHANNELS_LAST = torch.channels_last
MIN_SPLIT_ROWS = 1024  # wide rows (16 C values each) below which a pass runs on one thread


def channels_last(x: torch.Tensor) -> torch.Tensor:
    """x (N, C, H, W) stored channels-last (NHWC). Same values; a convolution on it sums in another order."""
    return x.contiguous(memory_format=CHANNELS_LAST)


def _fold(m: int) -> int:
    """How many rows of (m, C) to read side by side: the largest of 16, 8, 4, 2, 1 that divides m."""
    r = 16
    while m % r:
        r //= 2
    return r


@numba.njit(cache=True, nogil=True)
def _column_sums(x: np.ndarray, s: np.ndarray, ss: np.ndarray) -> None:
    """s[j] = sum_i x[i, j] and ss[j] = sum_i x[i, j]^2 over the rows of x (R, W), in float64."""
    s[:] = 0
    ss[:] = 0
    for i in range(x.shape[0]):
        row = x[i]
        for j in range(row.shape[0]):
            v = np.float64(row[j])
            s[j] += v
            ss[j] += v * v


@numba.njit(cache=True, nogil=True)
def _grad_sums(g: np.ndarray, x: np.ndarray, mean: np.ndarray, s: np.ndarray, sx: np.ndarray) -> None:
    """s[j] = sum_i g[i, j] and sx[j] = sum_i g[i, j] (x[i, j] - mean[j]), in float64: g, x (R, W)."""
    s[:] = 0
    sx[:] = 0
    for i in range(g.shape[0]):
        gi, xi = g[i], x[i]
        for j in range(gi.shape[0]):
            v = np.float64(gi[j])
            s[j] += v
            sx[j] += v * (np.float64(xi[j]) - mean[j])


@numba.njit(cache=True, nogil=True, fastmath={"contract"})
def _affine(x: np.ndarray, out: np.ndarray, scale: np.ndarray, shift: np.ndarray) -> None:
    """out[i, j] = x[i, j] scale[j] + shift[j]."""
    for i in range(x.shape[0]):
        xi, oi = x[i], out[i]
        for j in range(xi.shape[0]):
            oi[j] = xi[j] * scale[j] + shift[j]


@numba.njit(cache=True, nogil=True, fastmath={"contract"})
def _two_affine(g: np.ndarray, x: np.ndarray, out: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> None:
    """out[i, j] = a[j] g[i, j] + b[j] x[i, j] + c[j]."""
    for i in range(g.shape[0]):
        gi, xi, oi = g[i], x[i], out[i]
        for j in range(gi.shape[0]):
            oi[j] = a[j] * gi[j] + b[j] * xi[j] + c[j]


_POOL: tuple[int, ThreadPoolExecutor] | None = None  # (its threads, the pool); none in a forked child


def _forget_pool() -> None:
    global _POOL
    _POOL = None  # a forked child has the pool's object but not its threads


os.register_at_fork(after_in_child=_forget_pool)


def _in_parts(fn, rows: tuple[np.ndarray, ...], cols: tuple[np.ndarray, ...] = (), sums: int = 0) -> list:
    """fn(*row blocks, *cols, *sums) on consecutive blocks of the arrays in `rows`, one block per torch thread
    (the kernels release the GIL, so the blocks run at once); `cols` are passed whole. With `sums` > 0, each
    block also gets that many float64 (W,) outputs of its own, and their totals are returned."""
    n = rows[0].shape[0]
    parts = max(1, min(torch.get_num_threads(), n // MIN_SPLIT_ROWS))
    bounds = np.linspace(0, n, parts + 1).astype(np.int64)
    outs = [[np.empty(rows[0].shape[1]) for _ in range(sums)] for _ in range(parts)]
    calls = [(lambda lo=lo, hi=hi, out=out: fn(*(a[lo:hi] for a in rows), *cols, *out))
             for lo, hi, out in zip(bounds[:-1], bounds[1:], outs, strict=True)]
    if parts > 1:
        global _POOL
        if _POOL is None or _POOL[0] < parts - 1:
            _POOL = (parts - 1, ThreadPoolExecutor(max_workers=parts - 1, thread_name_prefix="apclab-batchnorm"))
        futures = [_POOL[1].submit(c) for c in calls[1:]]
        calls[0]()
        for f in futures:
            f.result()
    else:
        calls[0]()
    return [sum(out[i] for out in outs) for i in range(sums)]


def _wide(rows: torch.Tensor) -> tuple[np.ndarray, int]:
    """The (M, C) rows as an (M / r, r C) float32 array, and r."""
    m, c = rows.shape
    r = _fold(m)
    return rows.detach().contiguous().numpy().reshape(m // r, c * r), r


def _tiled(v: np.ndarray, r: int) -> np.ndarray:
    return np.tile(v.astype(np.float32), r)


class _BatchNormRows(torch.autograd.Function):
    """BatchNorm's training step on rows x (M, C): y = (x - mean) / sqrt(var + eps) * weight + bias with each
    column's mean and biased variance; also returns them (for the running statistics)."""

    @staticmethod
    def forward(ctx, x, weight, bias, eps: float):  # type: ignore[override]
        m, c = x.shape
        wide, r = _wide(x)
        s, ss = _in_parts(_column_sums, (wide,), sums=2)
        mean = s.reshape(r, c).sum(0) / m
        var = np.maximum(ss.reshape(r, c).sum(0) / m - mean * mean, 0.0)
        invstd = 1.0 / np.sqrt(var + eps)
        w, b = weight.detach().double().numpy(), bias.detach().double().numpy()
        y = torch.empty_like(x)
        scale, shift = _tiled(invstd * w, r), _tiled(b - mean * invstd * w, r)
        _in_parts(_affine, (wide, y.numpy().reshape(wide.shape)), (scale, shift))
        ctx.save_for_backward(x, weight)
        ctx.stats = mean, invstd
        mean_t, var_t = torch.from_numpy(mean.astype(np.float32)), torch.from_numpy(var.astype(np.float32))
        ctx.mark_non_differentiable(mean_t, var_t)
        return y, mean_t, var_t

    @staticmethod
    def backward(ctx, g, _g_mean, _g_var):  # type: ignore[override]
        x, weight = ctx.saved_tensors
        mean, invstd = ctx.stats
        m, c = x.shape
        wide, r = _wide(x)
        g_wide = g.detach().contiguous().numpy().reshape(wide.shape)
        s, sx = _in_parts(_grad_sums, (g_wide, wide), (np.tile(mean, r),), sums=2)
        g_bias = s.reshape(r, c).sum(0)
        g_weight = sx.reshape(r, c).sum(0) * invstd  # sum g xhat
        # dx = w invstd (g - mean(g) - xhat mean(g xhat)), xhat = (x - mean) invstd
        w = weight.detach().double().numpy()
        a = w * invstd
        b = -a * invstd * g_weight / m
        shift = -a * g_bias / m - b * mean
        g_x = torch.empty_like(x)
        _in_parts(_two_affine, (g_wide, wide, g_x.numpy().reshape(wide.shape)),
                  (_tiled(a, r), _tiled(b, r), _tiled(shift, r)))
        dtype = weight.dtype
        return g_x, torch.from_numpy(g_weight).to(dtype), torch.from_numpy(g_bias).to(dtype), None


class BatchNorm2d(nn.BatchNorm2d):
    """nn.BatchNorm2d (the same parameters, buffers and state dict) that keeps a channels-last float32 CPU batch
    channels-last: `_BatchNormRows` in training, one affine pass with the running statistics in eval mode.
    Anything else (NCHW, other devices, bf16 under autocast, momentum None, no running statistics) goes to
    nn.BatchNorm2d."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if (x.device.type != "cpu" or x.dtype != torch.float32 or self.weight.dtype != torch.float32
                or x.dim() != 4 or x.is_contiguous() or not x.is_contiguous(memory_format=CHANNELS_LAST)
                or not self.track_running_stats or self.momentum is None or not self.affine):
            return super().forward(x)
        n, c, h, w = x.shape
        rows = x.permute(0, 2, 3, 1).reshape(-1, c)  # a view: channels-last is NHWC in memory
        if self.training:
            y, mean, var = _BatchNormRows.apply(rows, self.weight, self.bias, self.eps)
            with torch.no_grad():
                m = rows.shape[0]
                self.num_batches_tracked.add_(1)
                self.running_mean.lerp_(mean, self.momentum)
                self.running_var.lerp_(var * (m / max(m - 1, 1)), self.momentum)
        else:
            scale = self.weight * (self.running_var + self.eps).rsqrt()
            r = _fold(rows.shape[0])
            y = torch.addcmul((self.bias - self.running_mean * scale).repeat(r), rows.view(-1, c * r),
                              scale.repeat(r))
        return y.view(n, h, w, c).permute(0, 3, 1, 2)

"""Dense layers of the hypernet on the fastest matrix-product kernels torch has on this machine.

torch.matmul runs fp32 products on MKL, which on AMD CPUs takes its AVX2 path; oneDNN's AVX-512 kernels (the
ones torch.compile's CPU backend calls, `torch.ops.mkldnn._linear_pointwise`) compute the same fp32 products
about twice as fast there (docs/performance.md). `linear` and `Linear` pick them for CPU batches of `MIN_ROWS`
rows or more when `matmul = "auto"`; below that oneDNN's call overhead (about 10 us) costs more than it saves,
and elsewhere (CUDA, other dtypes) torch.matmul is used. Results differ from torch.matmul's only in rounding.

`precision = "bf16"` computes the products in bfloat16 (inputs rounded to bfloat16, sums in fp32, as
`torch.autocast` does) and returns fp32: about 2x again on CPUs with AVX512-BF16 or AMX.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

MATMULS = ("auto", "torch")
PRECISIONS = ("fp32", "bf16")
MIN_ROWS = 2
HAVE_ONEDNN = torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")


def onednn(x: torch.Tensor, matmul: str, min_rows: int = MIN_ROWS) -> bool:
    """Whether the product of `x` (B, in) goes to oneDNN."""
    return (matmul == "auto" and HAVE_ONEDNN and x.device.type == "cpu" and x.dtype == torch.float32
            and x.shape[0] >= min_rows)


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None, relu: bool = False,
           matmul: str = "auto", precision: str = "fp32", min_rows: int = MIN_ROWS) -> torch.Tensor:
    """ReLU?(x W^T + b) without autograd: x (B, in), W (out, in) (any strides), b (out,) -> (B, out) fp32."""
    use_dnn = onednn(x, matmul, min_rows)
    if precision == "bf16":
        x, weight = x.to(torch.bfloat16), weight.to(torch.bfloat16)
        bias = None if bias is None else bias.to(torch.bfloat16)
    if use_dnn:
        y = torch.ops.mkldnn._linear_pointwise(x, weight, bias, "relu" if relu else "none", [], "")
    else:
        y = torch.nn.functional.linear(x, weight, bias)
        if relu:
            y = y.clamp_min_(0)
    return y.float() if precision == "bf16" else y


def linear_t(g: torch.Tensor, weight: torch.Tensor, matmul: str = "auto", precision: str = "fp32") -> torch.Tensor:
    """g W (the input gradient of a linear layer): g (B, out), W (out, in) -> (B, in)."""
    if precision == "fp32" and not onednn(g, matmul):
        return g @ weight
    return linear(g, weight.t(), None, False, matmul, precision)


class _LinearFn(torch.autograd.Function):
    """A linear layer (with fused ReLU) whose forward and backward products all go through `linear`."""

    @staticmethod
    def forward(ctx, x, weight, bias, relu: bool, matmul: str, precision: str):  # type: ignore[override]
        y = linear(x, weight, bias, relu, matmul, precision)
        ctx.save_for_backward(x, weight, y)
        ctx.relu, ctx.matmul, ctx.precision = relu, matmul, precision
        return y

    @staticmethod
    def backward(ctx, g):  # type: ignore[override]
        x, weight, y = ctx.saved_tensors
        if ctx.relu:
            g = torch.ops.aten.threshold_backward(g, y, 0)
        gx = linear_t(g, weight, ctx.matmul, ctx.precision) if ctx.needs_input_grad[0] else None
        gw = None
        if ctx.needs_input_grad[1]:  # g^T x: torch.mm takes the transposes as they are (no copy of g^T)
            gw = (torch.mm(g.t().bfloat16(), x.bfloat16()).float() if ctx.precision == "bf16"
                  else torch.mm(g.t(), x))
        gb = g.sum(0) if ctx.needs_input_grad[2] else None
        return gx, gw, gb, None, None, None


def linear_autograd(x: torch.Tensor, layer: torch.nn.Linear, relu: bool, matmul: str, precision: str) -> torch.Tensor:
    """`layer(x)` (then ReLU) on `linear`'s kernels, differentiable in x and in the layer's weights."""
    if matmul == "torch" and precision == "fp32":
        y = layer(x)
        return torch.relu(y) if relu else y
    return _LinearFn.apply(x, layer.weight, layer.bias, relu, matmul, precision)


def matmul_autograd(x: torch.Tensor, weight: torch.Tensor, matmul: str) -> torch.Tensor:
    """x W^T on `linear`'s fp32 kernels, differentiable in x and W: x (B, in), W (out, in) -> (B, out)."""
    if not onednn(x, matmul):
        return x @ weight.t()
    return _LinearFn.apply(x, weight, None, False, matmul, "fp32")


_POOL: tuple[int, ThreadPoolExecutor] | None = None  # (its threads, the pool); none in a forked child


def _forget_pool() -> None:
    global _POOL
    _POOL = None  # a forked child has the pool's object but not its threads


os.register_at_fork(after_in_child=_forget_pool)


def in_row_blocks(fn: Callable, rows: tuple[np.ndarray, ...], cols: tuple = (), sums: int = 0,
                  min_rows: int = 1) -> list:
    """fn(*row blocks, *cols, *sums) on consecutive blocks of the arrays in `rows` (split along their first axis),
    one block per torch thread and at least `min_rows` rows a block: compiled kernels that release the GIL
    (numba's `nogil`) then run side by side. `cols` are passed whole. With `sums` > 0, each block also gets that
    many float64 (W,) outputs of its own, W = rows[0].shape[1], and their totals are returned. A kernel that
    treats each row alone (an episode's error term) gives the same bits for any number of blocks."""
    n = rows[0].shape[0]
    parts = max(1, min(torch.get_num_threads(), n // max(1, min_rows)))
    bounds = np.linspace(0, n, parts + 1).astype(np.int64)
    outs = [[np.empty(rows[0].shape[1]) for _ in range(sums)] for _ in range(parts)]
    calls = [(lambda lo=lo, hi=hi, out=out: fn(*(a[lo:hi] for a in rows), *cols, *out))
             for lo, hi, out in zip(bounds[:-1], bounds[1:], outs, strict=True)]
    if parts > 1:
        global _POOL
        if _POOL is None or _POOL[0] < parts - 1:
            _POOL = (parts - 1, ThreadPoolExecutor(max_workers=parts - 1, thread_name_prefix="apclab-rows"))
        futures = [_POOL[1].submit(c) for c in calls[1:]]
        calls[0]()
        for f in futures:
            f.result()
    else:
        calls[0]()
    return [sum(out[i] for out in outs) for i in range(sums)]

"""Dense layers of the hypernet on the fastest matrix-product kernels torch has on this machine.

torch.matmul runs fp32 products on MKL, which on AMD CPUs takes its AVX2 path; oneDNN's kernels for the CPU's
own vector width (the ones torch.compile's CPU backend calls, `torch.ops.mkldnn._linear_pointwise`) compute the
same fp32 products about twice as fast on an AVX-512 AMD EPYC, and as fast as MKL on an AVX2 one
(docs/performance.md). `linear` and `Linear` pick them for CPU batches of `MIN_ROWS`
rows or more when `matmul = "auto"`; below that oneDNN's call overhead (about 10 us) costs more than it saves,
and elsewhere (CUDA, other dtypes) torch.matmul is used. Results differ from torch.matmul's only in rounding.

`precision = "bf16"` computes the products in bfloat16 (inputs rounded to bfloat16, sums in fp32, as
`torch.autocast` does) and returns fp32: about 2x again on CPUs with AVX512-BF16 or AMX. Without AVX-512
oneDNN has no bf16 products, and they go to torch.matmul (`HAVE_ONEDNN_BF16`), many times slower than fp32.
"""

from __future__ import annotations

from pathlib import Path

import torch

MATMULS = ("auto", "torch")
PRECISIONS = ("fp32", "bf16")
MIN_ROWS = 2
HAVE_ONEDNN = torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")
# oneDNN's bfloat16 products need AVX512-BF16, AMX or (emulated) AVX-512; on an AVX2 CPU it cannot build them,
# and bf16 products go to torch.matmul's own (fp32 sums as well)
HAVE_ONEDNN_BF16 = HAVE_ONEDNN and bool(getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: False)())


def cpu_vendor_and_flags(cpuinfo: str | None = None) -> tuple[str, frozenset[str]]:
    """The first CPU's `vendor_id` and `flags` in /proc/cpuinfo (or in the text given); ("", {}) where there is
    none (not Linux)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return "", frozenset()
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    return fields.get("vendor_id", ""), frozenset(fields.get("flags", "").split())


def onednn_over_mkl(vendor: str, flags: frozenset[str]) -> bool:
    """Whether oneDNN's fp32 products beat MKL's on this CPU for torch.mm's own shapes: off Intel CPUs MKL runs
    its AVX2 code, so on an AVX-512 CPU of another vendor oneDNN's AVX-512 kernels are faster (about 1.4x for
    (64, 256) x (256, 256) on an AMD EPYC Zen 5, 2x at 256 rows); on Intel CPUs MKL is (a Xeon: 95 against
    204 us at 64 rows), and on AVX2 CPUs the two are even (docs/performance.md). A rule on the CPU, not a
    timing, so that the choice, and with it the rounding, is the same at every run on a machine."""
    return vendor not in ("", "GenuineIntel") and "avx512f" in flags


ONEDNN_OVER_MKL = HAVE_ONEDNN and onednn_over_mkl(*cpu_vendor_and_flags())


def onednn(x: torch.Tensor, matmul: str, min_rows: int = MIN_ROWS) -> bool:
    """Whether the product of `x` (B, in) goes to oneDNN."""
    return (matmul == "auto" and HAVE_ONEDNN and x.device.type == "cpu" and x.dtype == torch.float32
            and x.shape[0] >= min_rows)


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None, relu: bool = False,
           matmul: str = "auto", precision: str = "fp32", min_rows: int = MIN_ROWS) -> torch.Tensor:
    """ReLU?(x W^T + b) without autograd: x (B, in), W (out, in) (any strides), b (out,) -> (B, out) fp32."""
    use_dnn = onednn(x, matmul, min_rows) and (precision == "fp32" or HAVE_ONEDNN_BF16)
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

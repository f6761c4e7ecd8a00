"""The hypernetwork H(s2): an MLP from the abstract state to the parameters of the lower level (eq. 8, 11)."""

from __future__ import annotations

import torch
from torch import nn

from apclab.kernels import linear, linear_autograd, linear_t, onednn


class Hypernet(nn.Module):
    """`layers` hidden ReLU layers of width `hidden` (paper: 4 x 256), then a linear output of size `out`.

    For the basis variant `out = K` mixture weights w (eq. 8); for the embedding variant `out` is the size of
    the top-down embedding e (eq. 11). `matmul` and `precision` choose the kernels of its matrix products
    (kernels.py); `forward_saving` and `input_grad` are its forward and its gradient in s2 written out, for
    inference without an autograd graph.
    """

    def __init__(self, d: int, out: int, hidden: int = 256, layers: int = 4, matmul: str = "torch",
                 precision: str = "fp32"):
        super().__init__()
        self.matmul, self.precision = matmul, precision
        dims = [d] + [hidden] * layers
        blocks: list[nn.Module] = []
        for a, b in zip(dims, dims[1:], strict=False):
            blocks += [nn.Linear(a, b), nn.ReLU()]
        blocks.append(nn.Linear(dims[-1], out))
        self.net = nn.Sequential(*blocks)

    @property
    def linears(self) -> list[nn.Linear]:
        return [m for m in self.net if isinstance(m, nn.Linear)]

    def forward(self, s2: torch.Tensor) -> torch.Tensor:
        # autograd through s2 (inference with inference.gradient = "autograd") stays on nn.Linear: a custom
        # Function cannot tell that the weights' gradients are not wanted there, and would compute them
        if self.precision == "fp32" and (s2.requires_grad or not onednn(s2, self.matmul)):
            return self.net(s2)  # (B, d) -> (B, out)
        layers = self.linears
        x = s2
        for i, layer in enumerate(layers):
            x = linear_autograd(x, layer, i < len(layers) - 1, self.matmul, self.precision)
        return x

    @torch.no_grad()
    def forward_saving(self, s2: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """H(s2) and the hidden activations its gradient needs: (B, d) -> (B, out), [(B, hidden)] * layers."""
        layers = self.linears
        hidden, x = [], s2
        for layer in layers[:-1]:
            x = linear(x, layer.weight, layer.bias, True, self.matmul, self.precision)
            hidden.append(x)
        return linear(x, layers[-1].weight, layers[-1].bias, False, self.matmul, self.precision), hidden

    @torch.no_grad()
    def input_grad(self, hidden: list[torch.Tensor], g: torch.Tensor) -> torch.Tensor:
        """The gradient in s2 of sum(g * H(s2)), from `forward_saving`'s activations: g (B, out) -> (B, d)."""
        layers = self.linears
        for layer, h in zip(layers[:0:-1], hidden[::-1], strict=True):
            g = torch.ops.aten.threshold_backward(linear_t(g, layer.weight, self.matmul, self.precision), h, 0)
        return linear_t(g, layers[0].weight, self.matmul, self.precision)

    def flops(self) -> int:
        """Multiply-adds x 2 of one forward pass for one s2."""
        return sum(2 * m.in_features * m.out_features for m in self.linears)

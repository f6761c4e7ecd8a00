"""The hypernetwork H(s2): an MLP from the abstract state to the parameters of the lower level (eq. 8, 11)."""

from __future__ import annotations

import torch
from torch import nn


class Hypernet(nn.Module):
    """`layers` hidden ReLU layers of width `hidden` (paper: 4 x 256), then a linear output of size `out`.

    For the basis variant `out = K` mixture weights w (eq. 8); for the embedding variant `out` is the size of
    the top-down embedding e (eq. 11).
    """

    def __init__(self, d: int, out: int, hidden: int = 256, layers: int = 4):
        super().__init__()
        dims = [d] + [hidden] * layers
        blocks: list[nn.Module] = []
        for a, b in zip(dims, dims[1:], strict=False):
            blocks += [nn.Linear(a, b), nn.ReLU()]
        blocks.append(nn.Linear(dims[-1], out))
        self.net = nn.Sequential(*blocks)

    def forward(self, s2: torch.Tensor) -> torch.Tensor:
        return self.net(s2)  # (B, d) -> (B, out)

    def flops(self) -> int:
        """Multiply-adds x 2 of one forward pass for one s2."""
        return sum(2 * m.in_features * m.out_features for m in self.net if isinstance(m, nn.Linear))

"""The two-level APC world model: s2 -> H(s2) -> generated transition f_s (paper Fig. 1, 8)."""

from __future__ import annotations

import torch
from torch import nn

from apclab.config import ModelConfig
from apclab.models.hypernet import Hypernet
from apclab.models.transition import BasisTransition, RNNTransition


class APC(nn.Module):
    """One class, one method per component (`top_down`, `lower_inputs`, `step`, `predict`)."""

    def __init__(self, cfg: ModelConfig, obs_dim: int, n_actions: int):
        super().__init__()
        self.cfg, self.obs_dim, self.n_actions = cfg, obs_dim, n_actions
        if cfg.variant == "basis":
            self.hypernet = Hypernet(cfg.d, cfg.n_basis, cfg.hyper_hidden, cfg.hyper_layers, cfg.matmul,
                                     cfg.precision)
            self.transition: BasisTransition | RNNTransition = BasisTransition(obs_dim, n_actions, cfg.n_basis,
                                                                               cfg.matmul, cfg.basis_init)
            if cfg.basis_init == "identity":  # the K weights start summing to about 1: the mixture copies s_t
                with torch.no_grad():
                    self.hypernet.linears[-1].bias.fill_(1.0 / cfg.n_basis)
        else:
            self.hypernet = Hypernet(cfg.d, cfg.embed_dim, cfg.hyper_hidden, cfg.hyper_layers, cfg.matmul,
                                     cfg.precision)
            self.transition = RNNTransition(obs_dim, n_actions, cfg.embed_dim, cfg.rnn_hidden)

    @property
    def recurrent(self) -> bool:
        return isinstance(self.transition, RNNTransition)

    def top_down(self, s2: torch.Tensor) -> torch.Tensor:
        """Eq. 8 / 11: w = H(s2) (basis weights) or e = H(s2) (embedding). (B, d) -> (B, K | E)."""
        return self.hypernet(s2)

    def lower_inputs(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """The part of each transition that does not depend on s2: (B, T, n), (B, T) -> (B, T, ...)."""
        return self.transition.lower_inputs(s, a)

    def step(self, top: torch.Tensor, u_t: torch.Tensor, h: torch.Tensor | None = None
             ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """One transition under the generated function: -> (s_hat_{t+1} (B, n), h_t or None)."""
        return self.transition.step(top, u_t, h)

    def predict_from_inputs(self, top: torch.Tensor, u: torch.Tensor,
                            h: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Teacher-forced predictions of all T transitions: u (B, T, ...) -> (B, T, n), h_T."""
        if isinstance(self.transition, RNNTransition):
            return self.transition.unroll(top, u, h)
        return self.transition.step(top, u, h)

    def predict(self, s2: torch.Tensor, s: torch.Tensor, a: torch.Tensor,
                h: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """s_hat_{t+1} for every transition of each episode under its s2: (B, d), (B, T, n), (B, T)."""
        if isinstance(self.transition, BasisTransition):  # in the cheaper contraction order
            return self.transition.predict(self.top_down(s2), s, a), h
        return self.predict_from_inputs(self.top_down(s2), self.lower_inputs(s, a), h)

    def flops_per_transition(self) -> int:
        return self.hypernet.flops() + self.transition.flops_per_transition()

"""Two world models to compare APC against (experiment `baselines`; not models of the paper).

`GRUWorldModel` is the "single monolithic state transition network" the paper's introduction argues against:
a GRU reads the history [s_t, a_t] and predicts s_{t+1} from its hidden state, with no abstract state and no
generated transition function. Whatever it knows about the room lives in h_t.

`ContextEncoderModel` replaces APC's gradient inference of s2 (eq. 1-2) by amortized inference, like the
scaled APC of Fig. 3: an MLP encodes each observed transition [s_t, a_t, s_{t+1}], the codes are mean-pooled
into a context c (B, d), and c takes the place of s2 in APC's own hypernet H and basis transition (eq. 8-10).
Encoder, hypernet and basis matrices are trained together by backpropagation of eq. 3.

Both are trained on eq. 3 (sum over the tau transitions of ||s_hat_{t+1} - s_{t+1}||^2, mean over episodes),
and both answer `predict_after(context, continuation)`: the next-state predictions for a continuation of a
walk after having observed its first k transitions.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from apclab.config import ModelConfig
from apclab.models.hypernet import Hypernet
from apclab.models.transition import BasisTransition


def n_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def gru_params(obs_dim: int, n_actions: int, hidden: int) -> int:
    """Parameters of `GRUWorldModel`: 3 gates x (W_ih, W_hh, b_ih, b_hh), then the readout."""
    return 3 * hidden * (obs_dim + n_actions + hidden + 2) + hidden * obs_dim + obs_dim


def gru_hidden_for_budget(budget: int, obs_dim: int, n_actions: int) -> int:
    """The hidden size whose `gru_params` is closest to `budget` (the positive root of 3H^2 + bH + n = budget)."""
    b = 3 * (obs_dim + n_actions + 2) + obs_dim
    root = (-b + math.sqrt(b * b + 12 * max(budget - obs_dim, 0))) / 6
    candidates = [max(1, math.floor(root)), max(1, math.ceil(root))]
    return min(candidates, key=lambda h: abs(gru_params(obs_dim, n_actions, h) - budget))


def sq_error(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Eq. 3: the squared error summed over the observation and the T transitions, mean over episodes."""
    return ((pred - target) ** 2).sum(-1).sum(-1).mean()


class GRUWorldModel(nn.Module):
    """h_t = GRU([s_t, onehot(a_t)], h_{t-1});  s_hat_{t+1} = h_t W + b.

    The readout is linear, not eq. 7's ReLU: with a ReLU readout trained on eq. 3, output units die (5 of 25 at
    the small preset) and the cells they stand for can never be predicted (docs/experiments/baselines.md).
    """

    def __init__(self, obs_dim: int, n_actions: int, hidden: int):
        super().__init__()
        self.obs_dim, self.n_actions, self.hidden = obs_dim, n_actions, hidden
        self.gru = nn.GRU(obs_dim + n_actions, hidden, batch_first=True)
        self.readout = nn.Linear(hidden, obs_dim)

    def inputs(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """(B, T, n), (B, T) -> (B, T, n + A)."""
        return torch.cat([s, nn.functional.one_hot(a, self.n_actions).to(s.dtype)], dim=-1)

    def predict(self, s: torch.Tensor, a: torch.Tensor, h: torch.Tensor | None = None):
        """Teacher-forced s_hat_{t+1} for every t: (B, T, n), (B, T) -> (B, T, n), h_T (1, B, H)."""
        out, h = self.gru(self.inputs(s, a), h)  # (B, T, H)
        return self.readout(out), h

    def loss(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        pred, _ = self.predict(obs[:, :-1], actions)
        return sq_error(pred, obs[:, 1:])

    def predict_after(self, ctx_obs: torch.Tensor, ctx_actions: torch.Tensor, s: torch.Tensor, a: torch.Tensor):
        """Read the k context transitions (ctx_obs (B, k+1, n), ctx_actions (B, k)), then keep running over the
        continuation s (B, T, n), a (B, T): -> (B, T, n). The context's last state s_k is the first of `s`."""
        _, h = self.gru(self.inputs(ctx_obs[:, :-1], ctx_actions))
        return self.predict(s, a, h)[0]

    def predict_online(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """s_hat_{t+1} from all of s_0, a_0, ..., s_t, a_t, for every t: (B, T+1, n), (B, T) -> (B, T, n)."""
        return self.predict(obs[:, :-1], actions)[0]


class ContextEncoderModel(nn.Module):
    """c = mean_t phi([s_t, onehot(a_t), s_{t+1}]);  s_hat_{t+1} = ReLU(s_t^T sum_k H(c)_k M_k[a_t]) (eq. 8-10)."""

    def __init__(self, cfg: ModelConfig, obs_dim: int, n_actions: int, hidden: int):
        super().__init__()
        self.obs_dim, self.n_actions, self.d = obs_dim, n_actions, cfg.d
        self.phi = nn.Sequential(
            nn.Linear(2 * obs_dim + n_actions, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(),
            nn.Linear(hidden, cfg.d),
        )
        self.hypernet = Hypernet(cfg.d, cfg.n_basis, cfg.hyper_hidden, cfg.hyper_layers)
        self.transition = BasisTransition(obs_dim, n_actions, cfg.n_basis)

    def encode(self, ctx_obs: torch.Tensor, ctx_actions: torch.Tensor) -> torch.Tensor:
        """Amortized inference of the context: (B, k+1, n), (B, k) -> c (B, d), mean-pooled over the k."""
        onehot = nn.functional.one_hot(ctx_actions, self.n_actions).to(ctx_obs.dtype)
        x = torch.cat([ctx_obs[:, :-1], onehot, ctx_obs[:, 1:]], dim=-1)  # (B, k, 2n + A)
        return self.phi(x).mean(1)

    def predict(self, c: torch.Tensor, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """APC's generated transition with c in place of s2: (B, d), (B, T, n), (B, T) -> (B, T, n)."""
        return self.transition.step(self.hypernet(c), self.transition.lower_inputs(s, a))[0]

    def loss(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Like APC's learning step: the context of the tau transitions, then eq. 3 on the same transitions."""
        return sq_error(self.predict(self.encode(obs, actions), obs[:, :-1], actions), obs[:, 1:])

    def predict_after(self, ctx_obs: torch.Tensor, ctx_actions: torch.Tensor, s: torch.Tensor, a: torch.Tensor):
        return self.predict(self.encode(ctx_obs, ctx_actions), s, a)

    def predict_online(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """s_hat_{t+1} under the context of transitions 0..t-1, for every t: (B, T+1, n), (B, T) -> (B, T, n).
        At t = 0 no transition has been observed and c = 0 (the encoder never saw that case in training)."""
        onehot = nn.functional.one_hot(actions, self.n_actions).to(obs.dtype)
        codes = self.phi(torch.cat([obs[:, :-1], onehot, obs[:, 1:]], dim=-1))  # (B, T, d)
        b, t, d = codes.shape
        seen = torch.arange(1, t, device=obs.device, dtype=obs.dtype)[None, :, None]
        c = torch.cat([codes.new_zeros(b, 1, d), codes.cumsum(1)[:, :-1] / seen], dim=1)  # (B, T, d)
        return self.predict(c.reshape(b * t, d), obs[:, :-1].reshape(b * t, 1, -1),
                            actions.reshape(b * t, 1)).view(b, t, -1)

"""Inference of the abstract state s2 by gradient steps on prediction errors (eq. 1-2), model frozen.

For each episode, s2 starts at 0. After each observed transition (s_t, a_t, s_{t+1}), `steps_per_transition`
Adam steps at rate eta descend

    L_t(s2) = ||s_hat_{t+1} - s_{t+1}||^2 + lam ||s2||^2                               (eq. 1)

(`window = "seen"` averages the first term over all transitions observed so far). The batched loss is the sum
of the episodes' losses and Adam is elementwise, so every episode's s2 follows exactly the path it would
follow alone: batching changes speed, not results (tests/test_inference.py).

`S2Inference` is the one mechanism: batched inference loops it over time, and the online API is the same
object with a batch of one.
"""

from __future__ import annotations

import numpy as np
import torch

from apclab.config import InferenceConfig
from apclab.models.apc import APC


class S2Inference:
    """Running inference of s2 for a batch of episodes, one transition at a time."""

    def __init__(self, model: APC, cfg: InferenceConfig, batch: int = 1, device: str | torch.device = "cpu"):
        self.model, self.cfg = model, cfg
        d = model.cfg.d
        dtype = next(model.parameters()).dtype
        self.s2 = torch.zeros(batch, d, device=device, dtype=dtype)
        self._m = torch.zeros_like(self.s2)  # Adam first moment
        self._v = torch.zeros_like(self.s2)  # Adam second moment
        self._k = 0  # Adam step count
        self._h: torch.Tensor | None = None  # RNN state h_{t-1} (rnn variant, window "current")
        self._u: list[torch.Tensor] = []  # s2-independent inputs of the transitions seen (window "seen")
        self._targets: list[torch.Tensor] = []

    def _adam(self, g: torch.Tensor) -> None:
        """torch.optim.Adam's update, written out so that it runs on a (B, d) batch of independent s2."""
        c = self.cfg
        self._k += 1
        self._m.mul_(c.adam_beta1).add_(g, alpha=1 - c.adam_beta1)
        self._v.mul_(c.adam_beta2).addcmul_(g, g, value=1 - c.adam_beta2)
        bias1 = 1 - c.adam_beta1**self._k
        bias2 = 1 - c.adam_beta2**self._k
        denom = (self._v.sqrt() / (bias2**0.5)).add_(c.adam_eps)
        self.s2 = self.s2.addcdiv(self._m, denom, value=-c.eta / bias1)

    def _errors(self, top: torch.Tensor, u_t: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Prediction error per episode (B,) under the current s2: eq. 1's first term."""
        if self.cfg.window == "current":
            pred, _ = self.model.step(top, u_t, self._h)
            return ((pred - target) ** 2).sum(-1)
        u = torch.stack(self._u, dim=1)  # (B, t, ...)
        pred, _ = self.model.predict_from_inputs(top, u)
        return ((pred - torch.stack(self._targets, dim=1)) ** 2).sum(-1).mean(-1)

    def _descend(self, errors) -> None:
        """One Adam step on s2 down `errors(top) (B,)` + lam ||s2||^2 (eq. 1-2)."""
        s2 = self.s2.detach().requires_grad_(True)
        with torch.enable_grad():
            top = self.model.top_down(s2)
            loss = (errors(top) + self.cfg.lam * (s2**2).sum(-1)).sum()
            (g,) = torch.autograd.grad(loss, s2)
        self._adam(g)
        self.s2 = self.s2.detach()

    def settle(self, steps: int) -> torch.Tensor:
        """`steps` more Adam steps on the errors of every transition seen, after the episode's last one:
        inference run on towards convergence (`inference.final_steps`)."""
        u, targets = torch.stack(self._u, dim=1), torch.stack(self._targets, dim=1)

        def errors(top: torch.Tensor) -> torch.Tensor:
            pred, _ = self.model.predict_from_inputs(top, u)
            return ((pred - targets) ** 2).sum(-1).mean(-1)

        for _ in range(steps):
            self._descend(errors)
        return self.s2

    def observe_batch(self, s_t: torch.Tensor, a_t: torch.Tensor, s_next: torch.Tensor) -> torch.Tensor:
        """One transition per episode: s_t (B, n), a_t (B,), s_next (B, n) -> updated s2 (B, d)."""
        with torch.no_grad():
            u_t = self.model.lower_inputs(s_t[:, None], a_t[:, None])[:, 0]
        if self.cfg.window == "seen" or self.cfg.final_steps:
            self._u.append(u_t)
            self._targets.append(s_next)
        for _ in range(self.cfg.steps_per_transition):
            self._descend(lambda top: self._errors(top, u_t, s_next))
        if self.model.recurrent and self.cfg.window == "current":
            with torch.no_grad():  # carry h_t forward under the s2 just inferred
                _, self._h = self.model.step(self.model.top_down(self.s2), u_t, self._h)
        return self.s2


def infer(
    model: APC, obs: torch.Tensor, actions: torch.Tensor, cfg: InferenceConfig, trajectory: bool = False
) -> torch.Tensor:
    """s2 for each episode after its T transitions: obs (B, T+1, n), actions (B, T) -> (B, d).

    With `trajectory=True`, returns every intermediate estimate: (B, T+1, d), index 0 being the prior s2 = 0
    (and, with `cfg.final_steps`, the settled estimate after them: (B, T+2, d)).
    """
    state = S2Inference(model, cfg, obs.shape[0], obs.device)
    path = [state.s2]
    for t in range(actions.shape[1]):
        path.append(state.observe_batch(obs[:, t], actions[:, t], obs[:, t + 1]))
    if cfg.final_steps:
        path.append(state.settle(cfg.final_steps))
    return torch.stack(path, dim=1) if trajectory else path[-1]


class OnlineInference:
    """s2 for one agent inside a control loop: `observe(s_t, a_t, s_next)` updates and returns s2.

    >>> online = OnlineInference(model, cfg.inference)
    >>> s2 = online.observe(obs, action, next_obs)   # numpy (d,)
    """

    def __init__(self, model: APC, cfg: InferenceConfig):
        self.model, self.cfg = model, cfg
        self.reset()

    def reset(self) -> None:
        """Forget the episode: s2 back to the prior 0 (e.g. on entering a new room)."""
        self._state = S2Inference(self.model, self.cfg, 1, next(self.model.parameters()).device)

    @property
    def s2(self) -> np.ndarray:
        return self._state.s2[0].numpy().copy()

    def observe(self, s_t, a_t: int, s_next) -> np.ndarray:
        dtype = self._state.s2.dtype
        s = torch.as_tensor(np.asarray(s_t), dtype=dtype).reshape(1, -1)
        s1 = torch.as_tensor(np.asarray(s_next), dtype=dtype).reshape(1, -1)
        self._state.observe_batch(s, torch.tensor([int(a_t)]), s1)
        return self.s2

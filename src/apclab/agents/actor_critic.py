"""The model-free baseline of Fig. 6 (left): an advantage actor-critic (A2C) learning from reward alone.

The agent sees its state in the world (a one-hot over every cell of every room: more than the APC agent, which
sees only its cell in the current room's frame) and nothing of the goal; it learns where the goal is from the
reward. `envs` copies run the same episode in parallel (synchronous A2C, n-step returns); an episode's return
is their mean, so it gets `envs` times the APC agent's experience per episode.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from apclab.envs.gridworld import N_ACTIONS


@dataclass(frozen=True)
class A2CConfig:
    hidden: int = 128
    lr: float = 1e-3
    gamma: float = 0.99
    n_steps: int = 8
    entropy: float = 0.01
    value_coef: float = 0.5
    envs: int = 16


class ActorCritic(nn.Module):
    def __init__(self, n_states: int, hidden: int):
        super().__init__()
        self.n_states = n_states
        self.body = nn.Sequential(nn.Linear(n_states, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.pi = nn.Linear(hidden, N_ACTIONS)
        self.v = nn.Linear(hidden, 1)

    def forward(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.body(nn.functional.one_hot(state, self.n_states).float())
        return self.pi(h), self.v(h)[:, 0]


class A2CAgent:
    """Synchronous A2C over `cfg.envs` copies of a world given as a true transition table (S, 4)."""

    def __init__(self, table: np.ndarray, cfg: A2CConfig = A2CConfig(), seed: int = 0):
        torch.manual_seed(seed)
        self.table, self.cfg = table, cfg
        self.net = ActorCritic(len(table), cfg.hidden)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=cfg.lr)
        self.rng = np.random.default_rng([seed, 13])
        self.gen = torch.Generator().manual_seed(seed)

    def episode(self, start: int, goal: int, max_steps: int, step_reward: float = -0.01,
                goal_reward: float = 1.0) -> float:
        """Run one episode in every copy, learning as it goes; the mean return over the copies."""
        c = self.cfg
        e = c.envs
        state = np.full(e, start, dtype=np.int64)
        live = np.ones(e, dtype=bool)
        ret = np.zeros(e)
        t = 0
        while t < max_steps and live.any():
            logps, values, rewards, alive, entropies = [], [], [], [], []
            for _ in range(c.n_steps):
                if t >= max_steps or not live.any():
                    break
                logits, v = self.net(torch.as_tensor(state))
                dist = torch.distributions.Categorical(logits=logits)
                a = dist.sample()
                nxt = self.table[state, a.numpy()]
                reached = (nxt == goal) & live
                r = np.where(live, step_reward, 0.0) + np.where(reached, goal_reward, 0.0)
                ret += r
                logps.append(dist.log_prob(a))
                values.append(v)
                entropies.append(dist.entropy())
                rewards.append(torch.as_tensor(r, dtype=torch.float32))
                alive.append(torch.as_tensor(live, dtype=torch.float32))
                state = np.where(live, nxt, state)
                live = live & ~reached
                t += 1
            with torch.no_grad():
                _, bootstrap = self.net(torch.as_tensor(state))
            g = bootstrap * torch.as_tensor(live, dtype=torch.float32)
            returns = []
            for r, m in zip(reversed(rewards), reversed(alive), strict=True):
                g = r + c.gamma * g * m  # an ended copy's return stops at its goal step
                returns.append(g)
            returns.reverse()
            ret_t, v_t = torch.stack(returns), torch.stack(values)
            mask, logp_t = torch.stack(alive), torch.stack(logps)
            adv = (ret_t - v_t).detach()
            n = mask.sum().clamp(min=1)
            loss = (-(logp_t * adv * mask).sum() + c.value_coef * (((ret_t - v_t) ** 2) * mask).sum()
                    - c.entropy * (torch.stack(entropies) * mask).sum()) / n
            self.opt.zero_grad()
            loss.backward()
            self.opt.step()
        return float(ret.mean())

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


def a2c_update(opt: torch.optim.Optimizer, c: A2CConfig, bootstrap: torch.Tensor, live: np.ndarray, rewards: list,
               discounts: list, alive: list, values: list, logps: list, entropies: list) -> None:
    """One A2C step on a rollout of n decisions: n-step returns (each decision's discount: gamma, or gamma^k
    for an option of k steps), bootstrapped from the value of the copies still live; an ended copy's return
    stops at its goal step. Policy gradient with the advantage, value regression, entropy bonus."""
    g = bootstrap * torch.as_tensor(live, dtype=torch.float32)
    returns = []
    for r, dsc, m in zip(reversed(rewards), reversed(discounts), reversed(alive), strict=True):
        g = r + dsc * g * m
        returns.append(g)
    returns.reverse()
    ret_t, v_t = torch.stack(returns), torch.stack(values)
    mask, logp_t = torch.stack(alive), torch.stack(logps)
    adv = (ret_t - v_t).detach()
    n = mask.sum().clamp(min=1)
    loss = (-(logp_t * adv * mask).sum() + c.value_coef * (((ret_t - v_t) ** 2) * mask).sum()
            - c.entropy * (torch.stack(entropies) * mask).sum()) / n
    opt.zero_grad()
    loss.backward()
    opt.step()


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
            a2c_update(self.opt, c, bootstrap, live, rewards, [c.gamma] * len(rewards), alive, values, logps,
                       entropies)
        return float(ret.mean())


class OptionA2C:
    """A2C over the APC agent's abstract actions (an option-level actor-critic, semi-Markov): each decision picks
    one of the four exits (run by the subgoal policy) or "go to cell k" of the current room (run on the room's
    learned table), k over the room's cells; options to cells the table cannot reach are masked.

    It sees its state as the A2C over primitive actions does (one-hot over every cell of the world) and learns
    from reward alone; an option's reward is the sum over its steps, discounted by gamma per step. `run` is
    `(slot, pos, option) -> (slot, pos, steps, reached goal)` for a batch; `valid` (S, n_options) bool."""

    def __init__(self, n_states: int, valid: np.ndarray, run, cfg: A2CConfig = A2CConfig(), seed: int = 0):
        torch.manual_seed(seed)
        self.cfg, self.run, self.valid = cfg, run, torch.as_tensor(valid)
        self.net = ActorCritic(n_states, cfg.hidden)
        self.net.pi = nn.Linear(cfg.hidden, valid.shape[1])
        self.opt = torch.optim.Adam(self.net.parameters(), lr=cfg.lr)

    def episode(self, state_of, slot: np.ndarray, pos: np.ndarray, max_steps: int, step_reward: float = -0.01,
                goal_reward: float = 1.0) -> float:
        """One episode in every copy from (slot, pos) (E,), (E, 2); `state_of(slot, pos)` -> state ids (E,).
        Returns the mean return over the copies."""
        c = self.cfg
        e = len(slot)
        live = np.ones(e, dtype=bool)
        t = np.zeros(e, dtype=np.int64)
        ret = np.zeros(e)
        while live.any():
            logps, values, rewards, discounts, alive, entropies = [], [], [], [], [], []
            for _ in range(c.n_steps):
                if not live.any():
                    break
                state = state_of(slot, pos)
                logits, v = self.net(torch.as_tensor(state))
                logits = logits.masked_fill(~self.valid[state], -1e9)
                dist = torch.distributions.Categorical(logits=logits)
                o = dist.sample()
                budget = np.where(live, max_steps - t, 0)
                new_slot, new_pos, steps, reached = self.run(slot, pos, o.numpy(), budget)
                steps = np.where(live, steps, 0)
                reached = reached & live
                r = step_reward * (1 - c.gamma ** steps) / (1 - c.gamma) * live + goal_reward * c.gamma ** np.maximum(
                    steps - 1, 0) * reached  # the option's reward, discounted within it
                ret += step_reward * steps + goal_reward * reached
                logps.append(dist.log_prob(o))
                values.append(v)
                entropies.append(dist.entropy())
                rewards.append(torch.as_tensor(r, dtype=torch.float32))
                discounts.append(torch.as_tensor(c.gamma ** np.maximum(steps, 1), dtype=torch.float32))
                alive.append(torch.as_tensor(live, dtype=torch.float32))
                slot, pos = np.where(live, new_slot, slot), np.where(live[:, None], new_pos, pos)
                t += steps
                live = live & ~reached & (t < max_steps) & (steps > 0)
            with torch.no_grad():
                _, bootstrap = self.net(torch.as_tensor(state_of(slot, pos)))
            a2c_update(self.opt, c, bootstrap, live, rewards, discounts, alive, values, logps, entropies)
        return float(ret.mean())

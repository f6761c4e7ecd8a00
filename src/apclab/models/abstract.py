"""The higher level (paper Sec. II-D, VI-B, VIII): abstract actions and the abstract transition model f2.

**Abstract actions** `a2` are a fixed set of subgoals per room type, one-hot (Sec. VI-B): `exit-up`,
`exit-down`, `exit-left`, `exit-right` (walk to the door cell in the middle of that edge, then step through) and
`goal-0` .. `goal-3` (walk to the k-th free cell that is not a door cell, row-major). Eight in all. Which cells
a room type's goals are is read from the *learned* lower-level model (`model_table`), not from the rooms file.

**The lower-level policy** `pi(a_t | s_t, a2, s2)` is one network for all room types, conditioned on the room's
`s2`. It is learned by planning through the learned lower-level model: for inferred `s2` of each room, the
generated transition function `f_s(., .; s2)` is turned into a table of predicted moves, value iteration on that
table gives the number of steps to each subgoal, and the network is fit to the greedy actions (and, in a second
head, to the step counts: the option's duration, which the planner uses as the abstract action's cost).

**The abstract transition model** `f2(s2_T, a2_T) -> s2_{T+1}` is learned from higher-level steps recorded while
exploring a world (`planning.hierarchy.explore`). The room's place in the world is part of the higher-level state
(two rooms of one type look the same to `s2`), as a learned embedding per place the agent has visited; `f2`
predicts whether the exit is open (a door to a room) and the next room's `s2`.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from apclab.envs.gridworld import N_ACTIONS
from apclab.models.apc import APC

EXITS = ("exit-up", "exit-down", "exit-left", "exit-right")  # a2 = 0..3, exit action = a2
N_GOALS = 4
N_SUBGOALS = len(EXITS) + N_GOALS  # 8, as in the paper
UNREACHABLE = 10**6

PolicyExamples = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""The policy's training examples, as `policy_targets` gives and `fit_policy` takes: (s2 index, cell, a2,
optimal-action mask (N, 4), steps to the subgoal), one row per example."""


def door_cells(shape: tuple[int, int]) -> np.ndarray:
    """(4, 2) the door cell of each edge (up, down, left, right): the middle cell, where worlds join rooms."""
    h, w = shape
    return np.array([[0, w // 2], [h - 1, w // 2], [h // 2, 0], [h // 2, w - 1]], dtype=np.int64)


def model_table(model: APC, s2: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The generated transition function as a table: (P, n, 4) predicted next cell of each (cell, action).

    One batched model evaluation of n x 4 transitions per s2 (one-hot position observations)."""
    h, w = shape
    n = h * w
    p = len(s2)
    cells = torch.eye(n).repeat(N_ACTIONS, 1)  # (4n, n): every cell under every action
    actions = torch.arange(N_ACTIONS).repeat_interleave(n)  # (4n,)
    with torch.no_grad():
        z = torch.as_tensor(s2, dtype=torch.float32).repeat_interleave(N_ACTIONS * n, dim=0)
        pred, _ = model.predict(z, cells.repeat(p, 1)[:, None], actions.repeat(p)[:, None])
    pred = pred[:, 0].view(p, N_ACTIONS, n, n)  # (P, action, from cell, to cell)
    # A prediction with no cell above 0.5 (a ReLU output that is all but zero) is read as "stays put": the
    # model claims no move there. Argmax of near-zeros would name cell 0 for no reason.
    dest = torch.where(pred.max(-1).values >= 0.5, pred.argmax(-1), torch.arange(n)).numpy()
    return dest.transpose(0, 2, 1).copy()  # (P, n, 4)


def reachable(table: np.ndarray, start: np.ndarray) -> np.ndarray:
    """(P, n) cells reachable under each table from each start cell index (P,)."""
    p, n, _ = table.shape
    edges = np.zeros((p, n, n), dtype=bool)
    edges[np.arange(p)[:, None, None], np.arange(n)[None, :, None], table] = True  # (P, from, to)
    seen = np.zeros((p, n), dtype=bool)
    seen[np.arange(p), start] = True
    for _ in range(n):
        nxt = seen | np.einsum("pi,pij->pj", seen.astype(np.float32), edges.astype(np.float32)).astype(bool)
        if (nxt == seen).all():
            break
        seen = nxt
    return seen


def subgoal_cells(table: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(P, 8) target cell index of each subgoal under each table, -1 where the room has no such cell.

    Exits: the door cells. Goals: the free cells reachable from the room's doors that are not doors, row-major."""
    h, w = shape
    doors = door_cells(shape) @ np.array([w, 1])
    p = len(table)
    free = reachable(table, np.full(p, doors[0]))  # the part of the room joined to its up door
    out = np.full((p, N_SUBGOALS), -1, dtype=np.int64)
    out[:, :4] = np.where(free[:, doors], doors, -1)
    free[:, doors] = False
    for i in range(p):  # tiny (n cells); not a per-episode hot path
        goals = np.flatnonzero(free[i])[:N_GOALS]
        out[i, 4:4 + len(goals)] = goals
    return out


def value_iteration(table: np.ndarray, targets: np.ndarray, guess: np.ndarray | None = None) -> np.ndarray:
    """Steps from every cell to each target under each predicted table: (P, n, 4), (P, G) -> (P, G, n).

    Bellman iteration V(c) = min_a 1 + V(T[c, a]), V(target) = 0, on the learned model's table. `guess`
    (P, n, 4), where >= 0, names a second possible successor of (cell, action) at a cost of n steps instead of 1
    (the optimistic walker's untried walls, `agents.hierarchy`)."""
    p, n, _ = table.shape
    g = targets.shape[1]
    v = np.full((p, g, n), UNREACHABLE, dtype=np.int64)
    ok = targets >= 0
    v[np.arange(p)[:, None].repeat(g, 1)[ok], np.nonzero(ok)[1], targets[ok]] = 0
    nxt = table[:, None, :, :].repeat(g, 1)  # (P, G, n, 4)
    if guess is not None:
        opened = guess[:, None].repeat(g, 1) >= 0
        alt = np.maximum(guess, 0)[:, None].repeat(g, 1)
    for _ in range(n):
        succ = np.take_along_axis(v[..., None].repeat(N_ACTIONS, -1), nxt, axis=2)  # (P, G, n, 4)
        new = np.minimum(v, succ.min(-1) + 1)
        if guess is not None:
            via = np.take_along_axis(v[..., None].repeat(N_ACTIONS, -1), alt, axis=2) + n
            new = np.minimum(new, np.where(opened, via, UNREACHABLE).min(-1))
        if (new == v).all():
            break
        v = new
    return v


class SubgoalPolicy(nn.Module):
    """pi(a_t | s_t, a2, s2) and the option's duration D(s_t, a2, s2): MLP over [one-hot s_t, one-hot a2, s2]."""

    def __init__(self, n_cells: int, d: int, hidden: int = 128):
        super().__init__()
        self.n_cells, self.d = n_cells, d
        self.body = nn.Sequential(nn.Linear(n_cells + N_SUBGOALS + d, hidden), nn.ReLU(),
                                  nn.Linear(hidden, hidden), nn.ReLU())
        self.logits = nn.Linear(hidden, N_ACTIONS)
        self.duration = nn.Linear(hidden, 1)

    def forward(self, cell: torch.Tensor, a2: torch.Tensor, s2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """cell (B,), a2 (B,) int; s2 (B, d) -> action logits (B, 4), duration (B,) in steps."""
        x = torch.cat([nn.functional.one_hot(cell, self.n_cells).float(),
                       nn.functional.one_hot(a2, N_SUBGOALS).float(), s2], dim=-1)
        h = self.body(x)
        return self.logits(h), self.duration(h)[:, 0]

    def act(self, cell: np.ndarray, a2: np.ndarray, s2: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            logits, _ = self(torch.as_tensor(cell), torch.as_tensor(a2), torch.as_tensor(s2, dtype=torch.float32))
        return logits.argmax(-1).numpy()

    def steps(self, cell: np.ndarray, a2: np.ndarray, s2: np.ndarray) -> np.ndarray:
        """The predicted number of primitive steps the subgoal takes from `cell` (exits: including the exit step)."""
        with torch.no_grad():
            _, dur = self(torch.as_tensor(cell), torch.as_tensor(a2), torch.as_tensor(s2, dtype=torch.float32))
        return dur.numpy()


def policy_targets(model: APC, s2: np.ndarray, shape: tuple[int, int]) -> tuple[PolicyExamples, int]:
    """Training examples for the policy from the learned model: for each s2, subgoal and reachable cell,
    the set of optimal actions (multi-hot, (N, 4)) and the steps to the subgoal.

    Returns (s2 index, cell, a2, optimal-action mask, steps) as arrays, and the model evaluations used."""
    table = model_table(model, s2, shape)  # (P, n, 4)
    p, n, _ = table.shape
    targets = subgoal_cells(table, shape)  # (P, 8)
    v = value_iteration(table, targets)  # (P, 8, n)
    succ = np.take_along_axis(v[..., None].repeat(N_ACTIONS, -1), table[:, None].repeat(N_SUBGOALS, 1), axis=2)
    best = succ == succ.min(-1, keepdims=True)  # (P, 8, n, 4) greedy actions
    steps = v.astype(np.float64)
    at_target = np.arange(n)[None, None, :] == targets[:, :, None]  # (P, 8, n)
    exit_target = at_target & (np.arange(N_SUBGOALS) < 4)[None, :, None]
    # At an exit's door cell the option's last step is the exit move itself.
    exit_mask = np.zeros((N_SUBGOALS, N_ACTIONS), dtype=bool)
    exit_mask[np.arange(4), np.arange(4)] = True
    best = np.where(exit_target[..., None], exit_mask[None, :, None, :], best)
    steps = steps + (np.arange(N_SUBGOALS) < 4)[None, :, None]  # exits count their exit step
    keep = (v < UNREACHABLE) & (targets[:, :, None] >= 0) & ~(at_target & ~exit_target)
    pi, gi, ci = np.nonzero(keep)
    return (pi, ci, gi, best[pi, gi, ci], steps[pi, gi, ci]), p * n * N_ACTIONS


def fit_policy(policy: SubgoalPolicy, s2: np.ndarray, examples: PolicyExamples, steps: int = 1500, lr: float = 3e-3,
               seed: int = 0, batch: int = 8192) -> dict[str, float]:
    """Fit the policy (cross-entropy to the uniform distribution over optimal actions) and its duration head,
    on minibatches of `batch` examples drawn at random (all of them when there are fewer)."""
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    pi, ci, gi, best, dur = examples
    z = torch.as_tensor(s2, dtype=torch.float32)[torch.as_tensor(pi)]
    cell, a2 = torch.as_tensor(ci), torch.as_tensor(gi)
    target = torch.as_tensor(best, dtype=torch.float32)
    target = target / target.sum(-1, keepdim=True)
    dur_t = torch.as_tensor(dur, dtype=torch.float32)
    opt = torch.optim.Adam(policy.parameters(), lr=lr)
    n = len(cell)
    for _ in range(steps):
        i = torch.randint(n, (batch,), generator=gen) if n > batch else slice(None)
        logits, d = policy(cell[i], a2[i], z[i])
        loss = -(target[i] * logits.log_softmax(-1)).sum(-1).mean() + ((d - dur_t[i]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        logits, d = policy(cell, a2, z)
        greedy_ok = torch.as_tensor(best)[torch.arange(len(cell)), logits.argmax(-1)]
    return {"policy_fit_accuracy": float(greedy_ok.float().mean()),
            "duration_fit_mae": float((d - dur_t).abs().mean())}


class AbstractTransition(nn.Module):
    """f2: (place, s2_T, a2_T) -> (P(exit open), s2_{T+1}). The place is a learned embedding per visited place."""

    def __init__(self, n_places: int, d: int, place_dim: int = 16, hidden: int = 128):
        super().__init__()
        self.d = d
        self.place = nn.Embedding(n_places, place_dim)
        self.body = nn.Sequential(nn.Linear(place_dim + d + len(EXITS), hidden), nn.ReLU(),
                                  nn.Linear(hidden, hidden), nn.ReLU())
        self.open_logit = nn.Linear(hidden, 1)
        self.next_s2 = nn.Linear(hidden, d)

    def forward(self, place: torch.Tensor, s2: torch.Tensor, a2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """place (B,), s2 (B, d), a2 (B,) exit -> the exit's open logit (B,), the next s2 (B, d)."""
        x = torch.cat([self.place(place), s2, nn.functional.one_hot(a2, len(EXITS)).float()], dim=-1)
        h = self.body(x)
        return self.open_logit(h)[:, 0], s2 + self.next_s2(h)  # residual: a blocked exit keeps s2

    def predict(self, place: np.ndarray, s2: np.ndarray, a2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with torch.no_grad():
            logit, nxt = self(torch.as_tensor(place), torch.as_tensor(s2, dtype=torch.float32), torch.as_tensor(a2))
        return (logit > 0).numpy(), nxt.numpy()


def fit_f2(records: dict[str, np.ndarray], n_places: int, d: int, steps: int = 800, lr: float = 3e-3,
           seed: int = 0) -> AbstractTransition:
    """Learn f2 from higher-level steps: `place`, `s2`, `a2`, `opened` and `s2_target` (else `s2_next`) arrays,
    and `s2_memory` (the place's remembered s2) if given, by binary cross-entropy on the exit and squared
    error on the next s2."""
    torch.manual_seed(seed)
    f2 = AbstractTransition(n_places, d)
    inputs = [records["s2"]] + ([records["s2_memory"]] if "s2_memory" in records else [])
    k = len(inputs)  # each step once with the s2 inferred then, once with the s2 remembered of the place
    place, a2 = torch.as_tensor(records["place"]).repeat(k), torch.as_tensor(records["a2"]).repeat(k)
    s2 = torch.as_tensor(np.concatenate(inputs), dtype=torch.float32)
    opened = torch.as_tensor(records["opened"], dtype=torch.float32).repeat(k)
    s2_next = torch.as_tensor(records.get("s2_target", records["s2_next"]), dtype=torch.float32).repeat(k, 1)
    opt = torch.optim.Adam(f2.parameters(), lr=lr)
    for _ in range(steps):
        logit, pred = f2(place, s2, a2)
        loss = nn.functional.binary_cross_entropy_with_logits(logit, opened) + ((pred - s2_next) ** 2).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return f2


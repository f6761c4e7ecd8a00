"""Abstract actions learned, not listed (what the paper leaves as future work, Sec. VI-B and Supp. VI).

The paper: an abstract action `a2` is "a latent action vector that generates/modulates the lower-level policy
network", and "the latent codes for action abstractions can be learnt by a similar inference process" as the
state abstractions. Here:

- `OptionNet`: pi(a_t | s_t, s2; a2). A body reads the one-hot cell and the room's s2; a hypernetwork maps a2 to
  the weights and bias of the policy's output layer (the policy a2 generates, as s2 generates f_s).
- `infer_a2`: a2 inferred from a segment of behaviour by Adam steps on the policy's negative log-likelihood of
  the segment's actions, the network frozen (eq. 1-2 with the policy's likelihood for the prediction error).
- `fit_options`: the network learned with each segment's a2 frozen (eq. 3-4), alternating with inference; each
  segment's a2 is warm-started from its last inference, as an inference run over many updates.
- Segments come from the agent's own experience: the exits it saw happen while exploring (`find_exits`: a step
  whose observed cell jumps, not one cell over, went through a door), and, for each, the shortest path through
  the room's learned transition table (`models.abstract.model_table`) from every cell to it (`exit_segments`).
- `imagine`: an abstract action run on the learned table, to the first move the table says bumps (at a door: the
  exit); `offered_actions`: the abstract actions a place offers are the distinct exits the inferred a2 of its
  segments lead to, each one a2 inferred from all the segments whose own a2 lead there; the network is then
  learned on, with each segment's a2 frozen at its abstract action's, so each one runs from every cell.
- `OptionPlanner`: Dijkstra over (place, entry cell) with the abstract actions of each place (where each ends
  from each cell, and in how many steps, imagined once on the learned table), the exits the exploration mapped
  (f2 as a map of the places explored), and the learned table for the last leg; each read of any of them counts
  as one model evaluation.

The fixed set (`fixed_segments`: the four exits at edge middles, a2 one-hot and given, not inferred) runs through
the same network, planner and executor, so the two sets differ in nothing but where their abstract actions come
from.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from apclab.agents.search import graph_search
from apclab.envs.gridworld import MOVES, N_ACTIONS, Layout
from apclab.models.abstract import UNREACHABLE, door_cells, reachable, value_iteration


@dataclass
class Segments:
    """Padded segments of behaviour: `cells`, `actions` (M, L) int64, `mask` (M, L) bool, `s2` (M, d) the room's
    s2, `place` (M,) place id, `exit` (M,) index of the exit the segment ends through (for scoring only; the
    learned set never reads it), `a2` (M, m) given codes (the fixed set) or None (inferred)."""

    cells: np.ndarray
    actions: np.ndarray
    mask: np.ndarray
    s2: np.ndarray
    place: np.ndarray
    exit: np.ndarray
    a2: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.cells)

    def subset(self, idx: np.ndarray) -> Segments:
        return Segments(self.cells[idx], self.actions[idx], self.mask[idx], self.s2[idx], self.place[idx],
                        self.exit[idx], None if self.a2 is None else self.a2[idx])

    @staticmethod
    def concat(parts: list[Segments]) -> Segments:
        length = max(p.cells.shape[1] for p in parts)

        def pad(x: np.ndarray, fill) -> np.ndarray:
            return np.pad(x, ((0, 0), (0, length - x.shape[1])), constant_values=fill)

        a2 = None if parts[0].a2 is None else np.concatenate([p.a2 for p in parts])
        return Segments(np.concatenate([pad(p.cells, 0) for p in parts]),
                        np.concatenate([pad(p.actions, 0) for p in parts]),
                        np.concatenate([pad(p.mask, False) for p in parts]),
                        np.concatenate([p.s2 for p in parts]), np.concatenate([p.place for p in parts]),
                        np.concatenate([p.exit for p in parts]), a2)


class OptionNet(nn.Module):
    """pi(a | s, s2; a2): the body reads [one-hot s, s2]; a hypernetwork generates the output layer from a2."""

    def __init__(self, n_cells: int, d: int, m: int, hidden: int = 128):
        super().__init__()
        self.n_cells, self.d, self.m, self.hidden = n_cells, d, m, hidden
        self.body = nn.Sequential(nn.Linear(n_cells + d, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.hyper = nn.Sequential(nn.Linear(m, hidden), nn.ReLU(), nn.Linear(hidden, N_ACTIONS * (hidden + 1)))

    def logits(self, cell: torch.Tensor, s2: torch.Tensor, a2: torch.Tensor) -> torch.Tensor:
        """(N,) cells, (N, d) s2, (N, m) a2 -> (N, 4) action logits."""
        onehot = nn.functional.one_hot(cell, self.n_cells).float()
        h = self.body(torch.cat([onehot, s2], dim=1))  # (N, hidden)
        w = self.hyper(a2).view(-1, N_ACTIONS, self.hidden + 1)  # the generated layer: weights and bias
        return torch.einsum("nah,nh->na", w[..., :-1], h) + w[..., -1]

    def act(self, cell: np.ndarray, s2: np.ndarray, a2: np.ndarray) -> np.ndarray:
        """Greedy actions (N,) for numpy inputs."""
        with torch.no_grad():
            out = self.logits(torch.as_tensor(cell), torch.as_tensor(s2, dtype=torch.float32),
                              torch.as_tensor(a2, dtype=torch.float32))
        return out.argmax(1).numpy()


def segment_nll(net: OptionNet, seg: Segments, idx: np.ndarray, a2: torch.Tensor) -> torch.Tensor:
    """(B,) negative log-likelihood of each segment's actions under the policy a2 (B, m) generates."""
    mask = torch.as_tensor(seg.mask[idx])
    b, length = mask.shape
    cells = torch.as_tensor(seg.cells[idx]).reshape(-1)
    actions = torch.as_tensor(seg.actions[idx]).reshape(-1)
    s2 = torch.as_tensor(seg.s2[idx], dtype=torch.float32).repeat_interleave(length, dim=0)
    logp = torch.log_softmax(net.logits(cells, s2, a2.repeat_interleave(length, dim=0)), dim=1)
    nll = -logp.gather(1, actions[:, None])[:, 0].view(b, length)
    return (nll * mask).sum(1)


def infer_a2(net: OptionNet, seg: Segments, idx: np.ndarray | None = None, steps: int = 100, lr: float = 0.1,
             init: torch.Tensor | None = None) -> torch.Tensor:
    """a2 (B, m) for segments `idx`, by `steps` Adam steps on their actions' negative log-likelihood with the
    network frozen, from `init` (default 0). Each segment's a2 depends on its own actions alone."""
    idx = np.arange(len(seg)) if idx is None else idx
    a2 = (torch.zeros(len(idx), net.m) if init is None else init.clone()).requires_grad_(True)
    opt = torch.optim.Adam([a2], lr=lr)
    for _ in range(steps):
        (g,) = torch.autograd.grad(segment_nll(net, seg, idx, a2).sum(), a2)
        a2.grad = g
        opt.step()
    return a2.detach()


def fit_options(net: OptionNet, seg: Segments, updates: int, seed: int, batch: int = 64, lr: float = 1e-3,
                inner_steps: int = 5, inner_lr: float = 0.1) -> dict[str, float]:
    """Learn the network on `seg`: per minibatch, `inner_steps` inference steps on each segment's a2 (warm-started
    from its last value; skipped where the segments carry given codes), then one Adam step on the network with
    a2 frozen. Returns the final mean per-step NLL and the share of steps the greedy policy gets right."""
    torch.manual_seed(seed)
    rng = np.random.default_rng([seed, 41])
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    given = seg.a2 is not None
    memory = torch.as_tensor(seg.a2, dtype=torch.float32) if given else torch.zeros(len(seg), net.m)
    for _ in range(updates):
        idx = rng.choice(len(seg), size=min(batch, len(seg)), replace=False)
        if not given:
            memory[idx] = infer_a2(net, seg, idx, inner_steps, inner_lr, init=memory[idx])
        loss = segment_nll(net, seg, idx, memory[idx]).sum() / seg.mask[idx].sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return {"option_nll": float(loss.detach()), "option_updates": updates}


def room_cells(table: np.ndarray) -> np.ndarray:
    """The cells of a room as its learned table (n, 4) has them: those some move from another cell enters (a
    wall is never entered)."""
    return np.unique(table[table != np.arange(len(table))[:, None]])


def greedy_paths(table: np.ndarray, target: int, move: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """From every cell of the room on a learned table (n, 4) (the cells the table reaches from `target`, so never
    a wall) that reaches `target`, the shortest path there (ties: the lowest action), then `move`: (cells,
    actions, mask), each (P, L), one row per start cell."""
    v = value_iteration(table[None], np.array([[target]]))[0, 0]  # (n,)
    starts = np.flatnonzero((v < UNREACHABLE) & reachable(table[None], np.array([target]))[0])
    length = int(v[starts].max()) + 1
    cells = np.zeros((len(starts), length), dtype=np.int64)
    actions = np.zeros_like(cells)
    cell = starts.copy()
    for t in range(length):
        at = cell == target
        best = v[table[cell]].argmin(1)  # (P,) the first action of least value
        act = np.where(at, move, best)
        live = v[starts] >= t
        cells[:, t], actions[:, t] = np.where(live, cell, 0), np.where(live, act, 0)
        cell = np.where(at, cell, table[cell, best])
    mask = np.arange(length)[None] <= v[starts][:, None]
    return cells, actions, mask


def exit_segments(tables: dict[int, np.ndarray], s2: dict[int, np.ndarray],
                  exits: list[tuple[int, int, int]], a2: np.ndarray | None = None) -> Segments:
    """The segments to each exit (place, cell, move), one per start cell, through the place's learned table.
    `a2` (len(exits), m): codes given for the exits (the fixed set); None: left to inference."""
    parts = []
    for k, (place, cell, move) in enumerate(exits):
        c, a, m = greedy_paths(tables[place], cell, move)
        parts.append(Segments(c, a, m, np.repeat(s2[place][None], len(c), 0), np.full(len(c), place),
                              np.full(len(c), k), None if a2 is None else np.repeat(a2[k][None], len(c), 0)))
    return Segments.concat(parts)


def fixed_exits(shape: tuple[int, int]) -> list[tuple[int, int]]:
    """The fixed set: (door cell, exit move) at the middle of each edge (up, down, left, right)."""
    w = shape[1]
    return [(int(r * w + c), k) for k, (r, c) in enumerate(door_cells(shape))]


def imagine(net: OptionNet, table: np.ndarray, s2: np.ndarray, a2: np.ndarray, start: np.ndarray,
            max_steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run abstract actions on a learned table (B, n, 4) from cells `start` (B,): the policy acts, the table moves,
    until the first move the table says bumps (the cell stays): (cell (B,), move (B,), steps (B,)); move -1 where
    the run loops or is still going after `max_steps`. One policy call and one table read per step."""
    b = len(start)
    rows = np.arange(b)
    cell = start.copy()
    steps = np.zeros(b, dtype=np.int64)
    move = np.full(b, -1, dtype=np.int64)
    live = np.ones(b, dtype=bool)
    seen = np.zeros(table.shape[:2], dtype=bool)
    seen[rows, cell] = True
    for _ in range(max_steps):
        if not live.any():
            break
        act = net.act(cell, s2, a2)
        nxt = table[rows, cell, act]
        bump = live & (nxt == cell)
        move[bump] = act[bump]
        steps += live
        live &= ~bump
        cell = np.where(live, nxt, cell)
        live &= ~seen[rows, cell]  # back on a cell it stood on: a deterministic policy loops
        seen[rows, cell] = True
    return cell, move, steps


def find_exits(layout: Layout, slot: np.ndarray, pos: np.ndarray, place: np.ndarray, steps: int,
               rng: np.random.Generator) -> tuple[dict[tuple[int, int, int], tuple[int, int]], np.ndarray]:
    """Random walks of a batch of agents that know only their starting place (row, col) in the world's grid of
    rooms: a step whose observed cell is neither the cell before nor its neighbour in the move's direction went
    through a door, and the agent dead-reckons its place by that move. Returns the map of exits seen,
    {(place, cell, move): (next place, entry cell)} with places as `place_key`s, and the steps taken inside
    rooms as (place, cell, action, cell after) rows (what the agent saw happen)."""
    w = layout.room_shape[1]
    b = len(slot)
    found: dict[tuple[int, int, int], tuple[int, int]] = {}
    seen = []
    for _ in range(steps):
        act = rng.integers(0, N_ACTIONS, size=b)
        new_slot, new_pos = layout.step(slot, pos, act)
        expected = pos + MOVES[act]
        jumped = ~((new_pos == pos).all(1) | (new_pos == expected).all(1))
        new_place = place + MOVES[act] * jumped[:, None]
        for i in np.flatnonzero(jumped):
            key = (place_key(place[i]), int(pos[i, 0] * w + pos[i, 1]), int(act[i]))
            found[key] = (place_key(new_place[i]), int(new_pos[i, 0] * w + new_pos[i, 1]))
        keys = place[:, 0] * 10_000 + place[:, 1]
        seen.append(np.stack([keys, pos[:, 0] * w + pos[:, 1], act, new_pos[:, 0] * w + new_pos[:, 1]], 1)[~jumped])
        slot, pos, place = new_slot, new_pos, new_place
    return found, np.concatenate(seen)


def place_key(place: np.ndarray | tuple[int, int]) -> int:
    return int(place[0]) * 10_000 + int(place[1])


@dataclass
class Plan:
    legs: list[tuple[int, int]]  # (place, abstract action index) for each room crossed
    goal_steps: int  # imagined steps of the last leg
    evaluations: int


@dataclass
class OptionPlanner:
    """Dijkstra over (place, entry cell). `actions[place]` (A, m) the abstract actions each place offers;
    `exits` the exploration's map {(place, cell, move): (place, cell)}; `tables[place]` (n, 4) learned tables.

    Where each abstract action ends and how many steps it takes, from every cell, is imagined once on the learned
    table when the planner is built (`offline_steps` counts those imagined steps), as the fixed set's duration
    head is learned once in `agents.learn`: planning then reads one entry per (state, abstract action), one
    model evaluation, and one of the exit map (f2) for each that ends at an exit. The last leg, in the goal's
    room, is a breadth-first search on its learned table, one evaluation per (cell, action) read."""

    net: OptionNet
    actions: dict[int, np.ndarray]
    exits: dict[tuple[int, int, int], tuple[int, int]]
    tables: dict[int, np.ndarray]
    s2: dict[int, np.ndarray]
    max_steps: int = 50

    def __post_init__(self) -> None:
        self.outcome: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self.offline_steps = 0
        for p, acts in self.actions.items():
            if not len(acts):
                continue
            k, n = len(acts), len(self.tables[p])
            end, move, steps = imagine(self.net, np.repeat(self.tables[p][None], k * n, 0),
                                       np.repeat(self.s2[p][None], k * n, 0), np.repeat(acts, n, 0),
                                       np.tile(np.arange(n), k), self.max_steps)
            self.outcome[p] = (end.reshape(k, n), move.reshape(k, n), steps.reshape(k, n))
            self.offline_steps += int(steps.sum())

    def plan(self, place: int, cell: int, goal_place: int, goal: int) -> Plan | None:
        evals = 0
        best = {(place, cell): 0}
        prev: dict[tuple[int, int], tuple[tuple[int, int], int]] = {}
        heap = [(0, place, cell)]
        finish: tuple[int, tuple[int, int], int] | None = None
        while heap:
            d, p, c = heapq.heappop(heap)
            if d > best.get((p, c), UNREACHABLE) or (finish is not None and d >= finish[0]):
                continue
            if p == goal_place:  # the last leg, on the goal room's learned table
                dist, reads = table_distance(self.tables[p], c, goal)
                evals += reads
                if dist < UNREACHABLE and (finish is None or d + dist < finish[0]):
                    finish = (d + dist, (p, c), dist)
            if p not in self.outcome:
                continue
            ends, moves, steps = self.outcome[p]
            for k in range(len(ends)):
                evals += 1  # where abstract action k ends from c, and in how many steps
                e, m, n = int(ends[k, c]), int(moves[k, c]), int(steps[k, c])
                if m < 0:
                    continue
                evals += 1  # one read of the exit map (f2)
                nxt = self.exits.get((p, e, m))
                if nxt is None:
                    continue
                nd = d + n
                if nd < best.get(nxt, UNREACHABLE):
                    best[nxt] = nd
                    prev[nxt] = ((p, c), k)
                    heapq.heappush(heap, (nd, *nxt))
        if finish is None:
            return None
        legs, state = [], finish[1]
        while state in prev:
            state, k = prev[state]
            legs.append((state[0], k))
        return Plan(legs[::-1], finish[2], evals)


def table_distance(table: np.ndarray, start: int, goal: int) -> tuple[int, int]:
    """Breadth-first search on a learned table (n, 4) from `start` to `goal` (`agents.search.graph_search`):
    (steps or UNREACHABLE, (cell, action) entries read)."""
    try:
        steps, reads, _ = graph_search(table, start, goal)
    except ValueError:  # the table joins no path: every entry reachable from start was read
        return UNREACHABLE, 4 * int(reachable(table[None], np.array([start]))[0].sum())
    return steps, reads


def offered_actions(net: OptionNet, seg: Segments, a2: np.ndarray, tables: dict[int, np.ndarray],
                    s2: dict[int, np.ndarray], exits: dict[tuple[int, int, int], tuple[int, int]],
                    max_steps: int = 50, steps: int = 100) -> tuple[dict[int, np.ndarray], np.ndarray]:
    """The abstract actions each place offers: every inferred a2 (one per segment) is run on the place's learned
    table from every cell and grouped by the exit of the map it leads to from most cells. Each group becomes one
    abstract action: one a2 inferred from all its segments at once (from its member that leads there from the
    most cells), or that member where the shared a2 leads there from fewer cells. Returns (A, m) per place and
    each segment's abstract action (its row in its place's array; -1 where its a2 led to no exit)."""
    out = {}
    assign = np.full(len(seg), -1, dtype=np.int64)
    for p in np.unique(seg.place):
        where = np.flatnonzero(seg.place == p)
        table = tables[int(p)]
        cells = np.unique(seg.cells[where, 0])  # the cells its segments start from: the room's cells

        cand = a2[where]
        outcome = _outcomes(net, table, s2[int(p)], cells, cand, max_steps)
        groups: dict[int, list[int]] = {}  # exit -> members
        reach: dict[int, int] = {}  # candidate -> cells from which it reaches its exit
        for i in range(len(cand)):
            codes, counts = np.unique(outcome[i][outcome[i] >= 0], return_counts=True)
            ok = [(int(c), int(m)) for c, m in zip(codes, counts, strict=True)
                  if (int(p), int(c) // N_ACTIONS, int(c) % N_ACTIONS) in exits]
            if ok:
                code, reach[i] = max(ok, key=lambda x: x[1])
                groups.setdefault(code, []).append(i)
        chosen = []
        for code, members in groups.items():
            top = max(members, key=lambda i: reach[i])
            shared = infer_shared_a2(net, seg, where[members], steps, init=torch.as_tensor(cand[top][None]))
            count = int((_outcomes(net, table, s2[int(p)], cells, shared.numpy(), max_steps)[0] == code).sum())
            chosen.append((max(count, reach[top]), shared.numpy()[0] if count >= reach[top] else cand[top],
                           where[members]))
        chosen.sort(key=lambda x: -x[0])
        for k, (_, _, idx) in enumerate(chosen):
            assign[idx] = k
        out[int(p)] = np.stack([c for _, c, _ in chosen]) if chosen else np.zeros((0, net.m), dtype=np.float32)
    return out, assign


def _outcomes(net: OptionNet, table: np.ndarray, s2: np.ndarray, cells: np.ndarray, codes: np.ndarray,
              max_steps: int) -> np.ndarray:
    """(A, n) the exit (cell * 4 + move, -1 for none) each code's policy reaches on `table` from each cell."""
    k, n = len(codes), len(cells)
    end, move, _ = imagine(net, np.repeat(table[None], k * n, 0), np.repeat(s2[None], k * n, 0),
                           np.repeat(codes, n, 0), np.tile(cells, k), max_steps)
    return np.where(move >= 0, end * N_ACTIONS + move, -1).reshape(k, n)


def infer_shared_a2(net: OptionNet, seg: Segments, idx: np.ndarray, steps: int = 100, lr: float = 0.1,
                    init: torch.Tensor | None = None) -> torch.Tensor:
    """One a2 (1, m) for all segments `idx` together: Adam steps on their summed negative log-likelihood."""
    a2 = (torch.zeros(1, net.m) if init is None else init.clone().float()).requires_grad_(True)
    opt = torch.optim.Adam([a2], lr=lr)
    for _ in range(steps):
        (g,) = torch.autograd.grad(segment_nll(net, seg, idx, a2.expand(len(idx), -1)).sum(), a2)
        a2.grad = g
        opt.step()
    return a2.detach()


def option_optimal_share(net: OptionNet, actions: dict[int, np.ndarray], tables: dict[int, np.ndarray],
                         s2: dict[int, np.ndarray], max_steps: int = 50) -> float:
    """Share of (place, abstract action, start cell) whose imagined run on the place's table reaches the exit it
    reaches from most cells in the fewest steps the table allows (its shortest distance to the exit cell + 1),
    over the cells from which the table reaches that exit."""
    hits = []
    for p, codes in actions.items():
        table = tables[p]
        if not len(codes):
            continue
        cells = room_cells(table)
        k, n = len(codes), len(cells)
        end, move, steps = imagine(net, np.repeat(table[None], k * n, 0), np.repeat(s2[p][None], k * n, 0),
                                   np.repeat(codes, n, 0), np.tile(cells, k), max_steps)
        end, move, steps = end.reshape(k, n), move.reshape(k, n), steps.reshape(k, n)
        for i in range(k):
            ok = move[i] >= 0
            if not ok.any():
                hits.append(np.zeros(n, dtype=bool))
                continue
            codes_i, counts = np.unique(end[i][ok] * N_ACTIONS + move[i][ok], return_counts=True)
            target = int(codes_i[counts.argmax()]) // N_ACTIONS
            dist = value_iteration(table[None], np.array([[target]]))[0, 0]
            can = dist[cells] < UNREACHABLE  # cells from which the table reaches the exit at all
            hits.append((ok & (end[i] == target) & (steps[i] == dist[cells] + 1))[can])
    return float(np.concatenate(hits).mean()) if hits else float("nan")


def run_option(net: OptionNet, layout: Layout, slot: int, pos: np.ndarray, s2: np.ndarray, a2: np.ndarray,
               max_steps: int) -> tuple[int, np.ndarray, int, int]:
    """Execute one abstract action in the true world until it goes through a door: (slot, pos, steps, move
    through the door or -1 where the policy bumped, looped or ran out of steps)."""
    w = layout.room_shape[1]
    seen = {int(pos[0] * w + pos[1])}
    s, p = np.array([slot]), pos[None].copy()
    for t in range(1, max_steps + 1):
        act = net.act(np.array([p[0, 0] * w + p[0, 1]]), s2[None], a2[None])
        ns, np_ = layout.step(s, p, act)
        jumped = not ((np_ == p).all() or (np_ == p + MOVES[act]).all())
        s, p = ns, np_
        cell = int(p[0, 0] * w + p[0, 1])
        if jumped:
            return int(s[0]), p[0], t, int(act[0])
        if cell in seen:
            return int(s[0]), p[0], t, -1
        seen.add(cell)
    return int(s[0]), p[0], max_steps, -1


def walk_to(layout: Layout, slot: int, pos: np.ndarray, table: np.ndarray, target: int,
            max_steps: int) -> tuple[int, np.ndarray, int, bool]:
    """Closed loop to cell `target` of the current room, greedily on the values of the learned table, correcting
    the agent's copy of the table where a step ends elsewhere than it says: (slot, pos, steps, reached)."""
    w = layout.room_shape[1]
    table = table.copy()
    v = value_iteration(table[None], np.array([[target]]))[0, 0]
    s, p = np.array([slot]), pos[None].copy()
    for t in range(max_steps + 1):
        cell = int(p[0, 0] * w + p[0, 1])
        if cell == target:
            return int(s[0]), p[0], t, True
        if t == max_steps or v[cell] >= UNREACHABLE:
            break
        act = int(v[table[cell]].argmin())
        s, p = layout.step(s, p, np.array([act]))
        got = int(p[0, 0] * w + p[0, 1])
        if table[cell, act] != got:
            table[cell, act] = got
            v = value_iteration(table[None], np.array([[target]]))[0, 0]
    return int(s[0]), p[0], max_steps, False


def execute(planner: OptionPlanner, layout: Layout, slot: int, pos: tuple[int, int], place: tuple[int, int],
            goal_slot: int, goal: int, max_steps: int = 400, replans: int = 5) -> dict:
    """Plan from (place, cell) to `goal` of the goal's place and execute in the true world, planning again from
    wherever an abstract action ends if that is not where the plan said (up to `replans` times). Returns
    success, primitive steps and model evaluations (every plan's)."""
    w = layout.room_shape[1]
    goal_place = place_key(layout.slot_cell[goal_slot])
    here = np.array(place)
    p = np.array(pos)
    steps = evals = 0
    for _ in range(replans + 1):
        key, cell = place_key(here), int(p[0] * w + p[1])
        plan = planner.plan(key, cell, goal_place, goal)
        if plan is None:
            return {"success": False, "found": evals > 0, "steps": steps, "evaluations": evals}
        evals += plan.evaluations
        off_plan = False
        for i, (leg_place, k) in enumerate(plan.legs):
            slot, p, n, move = run_option(planner.net, layout, slot, p, planner.s2[leg_place],
                                          planner.actions[leg_place][k], planner.max_steps)
            steps += n
            if move >= 0:
                here = here + MOVES[move]
            expected = plan.legs[i + 1][0] if i + 1 < len(plan.legs) else goal_place
            if move < 0 or place_key(here) != expected or steps >= max_steps:
                off_plan = True
                break
        if off_plan:
            if steps >= max_steps:
                break
            continue
        slot, p, n, ok = walk_to(layout, slot, p, planner.tables[goal_place], goal, max_steps - steps)
        steps += n
        return {"success": bool(ok and slot == goal_slot), "found": True, "steps": steps, "evaluations": evals}
    return {"success": False, "found": True, "steps": steps, "evaluations": evals}

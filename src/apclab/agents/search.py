"""Planners over primitive actions with full access to the true dynamics: the baselines of Fig. 6 (right).

States are integers `slot * n + row * w + col`; `world_table` is the true transition function as a table
(every state under every action, one vectorized `Layout.step`). Planning cost counts model evaluations: one
per (state, action) whose successor a planner asks for, the same unit as `Planner.plan`'s count.

- `graph_search`: breadth-first search over states with duplicate detection (the fair baseline).
- `astar_search`: A* with duplicate detection and the Manhattan distance in world coordinates as its
  (admissible, consistent) heuristic: the strongest primitive-action baseline here.
- `tree_search`: the MPC planner's search, breadth-first over action *sequences* with no duplicate detection,
  so its cost grows as 4^depth. `tree_search_cost` counts its evaluations exactly without enumerating them
  (the tree has 4^k nodes at depth k whatever the dynamics; the last level is searched in order until the
  first sequence that ends at the goal, found by a backward pass over "reaches the goal in exactly j steps").
  `tree_search` really enumerates the tree, for small depths: the tests check both agree.
"""

from __future__ import annotations

import heapq

import numpy as np

from apclab.envs.gridworld import N_ACTIONS, Layout


def state_id(layout: Layout, slot: int, pos: tuple[int, int]) -> int:
    h, w = layout.room_shape
    return int(slot) * h * w + int(pos[0]) * w + int(pos[1])


def world_table(layout: Layout) -> np.ndarray:
    """(S, 4) the true next state of every state under every action (walls included; never entered)."""
    h, w = layout.room_shape
    ids = np.arange(layout.n_slots * h * w)
    slot, rest = np.divmod(ids, h * w)
    pos = np.stack(np.divmod(rest, w), axis=1)
    out = np.empty((len(ids), N_ACTIONS), dtype=np.int64)
    for a in range(N_ACTIONS):
        s, p = layout.step(slot, pos, np.full(len(ids), a))
        out[:, a] = s * h * w + p[:, 0] * w + p[:, 1]
    return out


def graph_search(table: np.ndarray, start: int, goal: int) -> tuple[int, int, list[int]]:
    """BFS with duplicate detection: (distance, model evaluations, actions), stopping when the goal is generated."""
    if start == goal:
        return 0, 0, []
    parent = {start: (-1, -1)}
    frontier = [start]
    evals = 0
    while frontier:
        nxt = []
        for x in frontier:
            for a in range(N_ACTIONS):
                y = int(table[x, a])
                evals += 1
                if y in parent:
                    continue
                parent[y] = (x, a)
                if y == goal:
                    actions = []
                    while y != start:
                        y, a_ = parent[y]
                        actions.append(a_)
                    return len(actions), evals, actions[::-1]
                nxt.append(y)
        frontier = nxt
    raise ValueError(f"goal state {goal} unreachable from {start}")


def world_coords(layout: Layout) -> np.ndarray:
    """(S, 2) each state's (row, col) in the whole world's grid of cells: the slot's place times the room's
    side plus the cell. One primitive step changes it by at most 1 in Manhattan distance."""
    h, w = layout.room_shape
    ids = np.arange(layout.n_slots * h * w)
    slot, rest = np.divmod(ids, h * w)
    r, c = np.divmod(rest, w)
    return np.stack([layout.slot_cell[slot, 0] * h + r, layout.slot_cell[slot, 1] * w + c], axis=1)


def astar_search(table: np.ndarray, coords: np.ndarray, start: int, goal: int) -> tuple[int, int]:
    """A* with duplicate detection, h = Manhattan distance of `coords` to the goal: (distance, model
    evaluations), one evaluation per (state, action) expanded, stopping when the goal is popped."""
    if start == goal:
        return 0, 0
    gr, gc = coords[goal]
    def h(x: int) -> int:
        return int(abs(coords[x, 0] - gr) + abs(coords[x, 1] - gc))
    best = {start: 0}
    heap = [(h(start), 0, start)]
    closed: set[int] = set()
    evals = 0
    while heap:
        _, neg_g, x = heapq.heappop(heap)
        g = -neg_g
        if x == goal:
            return g, evals
        if x in closed:
            continue
        closed.add(x)
        for a in range(N_ACTIONS):
            y = int(table[x, a])
            evals += 1
            if y not in closed and g + 1 < best.get(y, 1 << 60):
                best[y] = g + 1
                heapq.heappush(heap, (g + 1 + h(y), -(g + 1), y))  # ties: deeper first
    raise ValueError(f"goal state {goal} unreachable from {start}")


def distances_to(table: np.ndarray, goal: int) -> np.ndarray:
    """(S,) shortest number of steps from every state to `goal` (-1 if unreachable), by backward BFS."""
    n = len(table)
    dist = np.full(n, -1, dtype=np.int64)
    dist[goal] = 0
    frontier = np.array([goal])
    d = 0
    while len(frontier):
        d += 1
        into = np.isin(table, frontier).any(axis=1) & (dist < 0)
        dist[into] = d
        frontier = np.flatnonzero(into)
    return dist


def tree_search_cost(table: np.ndarray, start: int, goal: int) -> tuple[int, int]:
    """Exact (depth, model evaluations) of breadth-first tree search from start until a node at the goal.

    Every node at depths 1..D-1 is generated (4 + 16 + ... + 4^(D-1)); at depth D, nodes are generated in
    lexicographic order of their action sequences, up to and including the first that ends at the goal."""
    if start == goal:
        return 0, 0
    dist = distances_to(table, goal)
    depth = int(dist[start])
    if depth < 0:
        raise ValueError(f"goal state {goal} unreachable from {start}")
    # exact[j]: states from which some sequence of exactly j actions ends at the goal (standing still counts).
    exact = [np.zeros(len(table), dtype=bool)]
    exact[0][goal] = True
    for _ in range(depth):
        exact.append(exact[-1][table].any(axis=1))
    rank, x = 0, start
    for remaining in range(depth, 0, -1):
        for a in range(N_ACTIONS):
            y = int(table[x, a])
            if exact[remaining - 1][y]:
                x = y
                break
            rank += N_ACTIONS ** (remaining - 1)  # that whole subtree's last level is generated first
    return depth, sum(N_ACTIONS**k for k in range(1, depth)) + rank + 1


def tree_search(table: np.ndarray, start: int, goal: int, max_depth: int = 10) -> tuple[int, int]:
    """Breadth-first tree search, enumerated level by level: (depth, model evaluations). Small depths only."""
    if start == goal:
        return 0, 0
    level = np.array([start])
    evals = 0
    for depth in range(1, max_depth + 1):
        children = table[level].reshape(-1)  # lexicographic order of the action sequences
        hit = np.flatnonzero(children == goal)
        if len(hit):
            return depth, evals + int(hit[0]) + 1
        evals += len(children)
        level = children
    raise ValueError(f"goal not found within depth {max_depth}")

"""Floors and buildings: the world one level up (the 3-level APC of the paper's Fig. 7).

A **floor** is a world of rooms seen from the second level: its places (the slots of a grid of rooms) and which
neighbours a door joins. It is written as a world file whose rooms are one cell (`[p]` / `.`) and whose
`[doors]` section lists the doors, so `Layout.step` on it is exactly the floor's abstract dynamics: an abstract
step from a place by exit `a` (0 up, 1 down, 2 left, 3 right) enters the neighbouring place through a door, or
stays where there is none. The observation of an abstract step is the place, one-hot.

A **building** stacks floors; a stair joins one place of floor k to the same place of floor k + 1. Stairs are
abstract actions 4 (up) and 5 (down) of the second level, and the only actions of the third, whose state is
the floor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from apclab.envs.gridworld import N_ACTIONS, Layout
from apclab.envs.layouts import Room, World, parse_world

CELL = {"p": Room("p", np.ones((1, 1), dtype=bool))}


def random_floor(rows: int, cols: int, rng: np.random.Generator, extra: float = 0.35) -> World:
    """A `rows` x `cols` floor: a random spanning tree of doors between neighbouring places (every place
    reachable) plus each other neighbouring pair joined with probability `extra`."""
    edges = [((r, c), (r, c + 1), "right") for r in range(rows) for c in range(cols - 1)]
    edges += [((r, c), (r + 1, c), "down") for r in range(rows - 1) for c in range(cols)]
    order = rng.permutation(len(edges))
    parent = {(r, c): (r, c) for r in range(rows) for c in range(cols)}

    def root(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    lines = []
    for i in order:  # Kruskal on a random order: a uniformly shuffled spanning tree, then extras
        a, b, side = edges[i]
        joined = root(a) != root(b)
        if joined:
            parent[root(a)] = root(b)
        if joined or rng.random() < extra:
            lines.append(f"{a[0]} {a[1]} {side} 0")
    text = "\n".join(" ".join("p" for _ in range(cols)) for _ in range(rows)) + "\n[doors]\n" + "\n".join(lines)
    return parse_world(text + "\n", CELL, f"<random floor {rows}x{cols}>")


def distinct_floors(rows: int, cols: int, n: int, seed: int, extra: float = 0.35) -> list[World]:
    """`n` floors with distinct door sets."""
    rng = np.random.default_rng([seed, rows, cols, 43])
    out, codes = [], set()
    while len(out) < n:
        floor = random_floor(rows, cols, rng, extra)
        code = tuple(sorted(floor.doors))
        if code not in codes:
            codes.add(code)
            out.append(floor)
    return out


def floor_table(floor: World) -> np.ndarray:
    """(P, 4) the place each exit leads to from each place (itself where there is no door)."""
    layout = Layout.from_world(floor)
    p = layout.n_slots
    slot = np.repeat(np.arange(p), N_ACTIONS)
    nxt, _ = layout.step(slot, np.zeros((len(slot), 2), dtype=np.int64), np.tile(np.arange(N_ACTIONS), p))
    return nxt.reshape(p, N_ACTIONS)


def floor_posterior(tables: np.ndarray, slots: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """(N, F) exact posterior over floors (tables (F, P, 4)) of each walk (slots (N, T+1), actions (N, T)): every
    floor has the same places and the walks start uniformly over them with uniform actions, so P(walk | floor)
    is the same for every floor the walk is consistent with, 0 for the others."""
    nxt = tables[:, slots[:, :-1], actions]  # (F, N, T) where each floor says each step goes
    ok = (nxt == slots[None, :, 1:]).all(-1).T.astype(np.float64)  # (N, F)
    return ok / ok.sum(1, keepdims=True)


@dataclass(frozen=True)
class Building:
    """Floors stacked: `floors[k]` index into the floor types; `stairs[k]` the place joining floor k to k + 1."""

    floors: tuple[int, ...]
    stairs: tuple[int, ...]

    @staticmethod
    def random(n_floors: int, n_types: int, places: int, rng: np.random.Generator) -> Building:
        return Building(tuple(int(x) for x in rng.integers(n_types, size=n_floors)),
                        tuple(int(x) for x in rng.integers(places, size=n_floors - 1)))

    def step(self, per_floor: np.ndarray, floor: int, place: int, action: int) -> tuple[int, int]:
        """An abstract step under the floors' tables `per_floor` (F, P, 4), one per floor of the building (the true
        ones, `tables[list(floors)]`, or an agent's f2): exits 0-3 on the floor, 4 up and 5 down where a stair
        is."""
        if action < N_ACTIONS:
            return floor, int(per_floor[floor, place, action])
        if action == 4 and floor + 1 < len(self.floors) and self.stairs[floor] == place:
            return floor + 1, place
        if action == 5 and floor > 0 and self.stairs[floor - 1] == place:
            return floor - 1, place
        return floor, place

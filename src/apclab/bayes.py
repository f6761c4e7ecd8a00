"""Exact Bayes ceilings for gridworld walks: which room, and what comes next.

A walk starts in a room drawn uniformly (collect.rooms balances the rooms), at a free cell drawn uniformly among
that room's `n_free(r)` free cells; actions are drawn independently of both. Dynamics are deterministic, so

    P(o_0..o_t | room r, actions) = #{start cells of r that reproduce o_0..o_t} / n_free(r)

and the posterior over rooms is that count over `n_free(r)`, normalised over rooms (position observations see
the start cell; patch observations do not, and every start cell whose walk gives the same patches counts). The
best any classifier can do on a walk is its largest posterior, so the room-accuracy ceiling is
`E[max_r P(r | walk)]`, here the mean over the evaluated walks. The future ceiling is the accuracy of the
posterior predictive: at each step, the probability of the most probable next observation given everything
observed so far, `E[max_o P(o_{t+1} | o_0..o_t, actions)]`.

Every (episode, room, start cell) triple is simulated at once, vectorized over episodes.
"""

from __future__ import annotations

import numpy as np
import torch

from apclab.envs.gridworld import MOVES, Layout, observe
from apclab.envs.layouts import connected_all, kept_cells


def _triples(layout: Layout, n: int):
    """(slot, start position, start valid) of every (episode, slot, cell) triple, flattened in that order."""
    r = layout.n_slots
    h, w = layout.room_shape
    cells = np.stack(np.divmod(np.arange(h * w), w), axis=1)  # (C, 2)
    c = len(cells)
    slot = np.repeat(np.arange(r), c)  # (R*C,)
    start = np.tile(cells, (r, 1))  # (R*C, 2)
    valid = layout.free[slot, start[:, 0], start[:, 1]]  # a start must be a free cell
    return np.tile(slot, n), np.tile(start, (n, 1)), np.tile(valid, n).reshape(n, r, c)


def consistent_starts(layout: Layout, obs: np.ndarray, actions: np.ndarray, mode: str, patch: int = 3
                      ) -> np.ndarray:
    """(N, R, T+1) int: the start cells of room r that reproduce the first t+1 observations of episode n."""
    n, t1 = obs.shape[:2]
    r, c = layout.n_slots, layout.room_shape[0] * layout.room_shape[1]
    slot_b, pos_b, alive = _triples(layout, n)
    flat_obs = obs.reshape(n, t1, -1)
    out = np.zeros((n, r, t1), dtype=np.int64)
    for t in range(t1):
        if t > 0:
            slot_b, pos_b = layout.step(slot_b, pos_b, np.repeat(actions[:, t - 1], r * c))
        o = observe(layout, slot_b, pos_b, mode, patch).reshape(n, r, c, -1)
        alive &= (o == flat_obs[:, t, None, None, :]).all(axis=-1)
        out[:, :, t] = alive.sum(axis=2)
    return out


def consistent_rooms(layout: Layout, obs: np.ndarray, actions: np.ndarray, mode: str, patch: int = 3
                     ) -> np.ndarray:
    """(N, R, T+1) bool: room r explains the first t transitions of episode n."""
    return consistent_starts(layout, obs, actions, mode, patch) > 0


def n_free(layout: Layout) -> np.ndarray:
    """(R,) free cells of each slot's room."""
    return layout.free.reshape(layout.n_slots, -1).sum(axis=1)


def room_posterior(layout: Layout, obs: np.ndarray, actions: np.ndarray, mode: str, patch: int = 3
                   ) -> np.ndarray:
    """(N, R, T+1) P(room r | o_0..o_t, actions) under a uniform prior over rooms and start cells."""
    like = consistent_starts(layout, obs, actions, mode, patch) / n_free(layout)[None, :, None]
    total = like.sum(axis=1, keepdims=True)
    return like / np.where(total > 0, total, 1.0)


def room_ceiling(posterior: np.ndarray) -> np.ndarray:
    """(T+1,) the room-accuracy ceiling after each step: mean over episodes of the largest posterior."""
    return posterior.max(axis=1).mean(axis=0)


def predictive_ceiling(layout: Layout, obs: np.ndarray, actions: np.ndarray, mode: str, patch: int = 3,
                       first: int = 0) -> np.ndarray:
    """(T - first,) accuracy of the posterior predictive of each next observation o_{t+1}, t = first..T-1, given
    o_0..o_t and the actions: mean over episodes of max_o P(o_{t+1} = o | o_0..o_t). `obs` (N, T+1, D),
    `actions` (N, T)."""
    n, t1 = obs.shape[:2]
    r, c = layout.n_slots, layout.room_shape[0] * layout.room_shape[1]
    slot_b, pos_b, alive = _triples(layout, n)
    weight = np.broadcast_to((1.0 / n_free(layout))[None, :, None], (n, r, c))
    flat_obs = obs.reshape(n, t1, -1)
    episode = np.repeat(np.arange(n), r * c)
    out = []
    for t in range(t1):
        if t > 0:
            slot_b, pos_b = layout.step(slot_b, pos_b, np.repeat(actions[:, t - 1], r * c))
        o = observe(layout, slot_b, pos_b, mode, patch).reshape(n, r, c, -1)
        if t > first:  # the predictive of o_t from o_0..o_{t-1}: the mass of each distinct predicted o_t
            live = np.flatnonzero(alive.reshape(-1))  # only triples still consistent carry mass
            w = weight.reshape(-1)[live]
            keys = np.concatenate([episode[live, None].astype(np.float64),
                                   o.reshape(n * r * c, -1)[live].astype(np.float64)], axis=1)
            keys = np.ascontiguousarray(keys).view(np.dtype((np.void, keys.dtype.itemsize * keys.shape[1])))[:, 0]
            _, group = np.unique(keys, return_inverse=True)
            mass = np.bincount(group, weights=w)
            owner = np.zeros(len(mass), dtype=np.int64)
            owner[group] = episode[live]
            best = np.zeros(n)
            np.maximum.at(best, owner, mass)
            total = np.bincount(episode[live], weights=w, minlength=n)
            out.append(float((best / np.where(total > 0, total, 1.0)).mean()))
        alive &= (o == flat_obs[:, t, None, None, :]).all(axis=-1)
    return np.array(out)


# --- rooms from a generator -------------------------------------------------------------------------------------
#
# Rooms drawn by `layouts.random_room` are not a finite list but a distribution: each cell outside the kept door
# cells is a wall with probability `wall_share`, redrawn until the free cells are connected. For small sides the
# distribution is enumerable (side 5: 2^17 layouts), and the posterior over it is exact: a walk of position
# observations shows which cells are free (the cells it stood on) and which are walls (the in-grid targets of
# the moves that left it in place), and
#
#     P(layout m | walk) ∝ prior(m) / n_free(m) * [m agrees with the free cells and walls the walk showed].
#
# The next cell after (s_t, a_t) is the move's target if that cell is free, else s_t, so the posterior predictive
# is right with probability max(p, 1 - p), p = P(target free | transitions 0..t-1, s_t).


def generator_layouts(side: int, wall_share: float) -> tuple[np.ndarray, np.ndarray]:
    """Every layout `layouts.random_room(side, ..., wall_share)` can draw and its probability:
    (free (M, side, side) bool, prior (M,) summing to 1)."""
    keep = np.zeros((side, side), dtype=bool)
    for r, c in kept_cells(side):
        keep[r, c] = True
    open_cells = np.flatnonzero(~keep.ravel())
    if len(open_cells) > 20:
        raise ValueError(f"{2 ** len(open_cells)} layouts of side {side}: too many to enumerate (side <= 5)")
    codes = np.arange(2 ** len(open_cells))
    free = np.broadcast_to(keep.ravel(), (len(codes), side * side)).copy()
    free[:, open_cells] = (codes[:, None] >> np.arange(len(open_cells))) & 1 == 1
    free = free.reshape(-1, side, side)
    free = free[connected_all(free)]
    walls = (~free).reshape(len(free), -1).sum(axis=1)
    prior = wall_share ** walls * (1.0 - wall_share) ** (len(open_cells) - walls)
    return free, prior / prior.sum()


def generator_predictive(free: np.ndarray, prior: np.ndarray, cells: np.ndarray, actions: np.ndarray,
                         chunk: int = 512) -> np.ndarray:
    """(N, T) accuracy of the exact posterior predictive of cell t + 1 of each walk given cells 0..t and actions
    0..t (the transitions 0..t-1 seen), for walks in rooms drawn from `prior` over the layouts `free` (M, H, W).
    `cells` (N, T+1) flat cell indices of position observations, `actions` (N, T) moves of gridworld.MOVES."""
    m, h, w = free.shape
    n, t1 = cells.shape
    layouts = torch.as_tensor(free.reshape(m, -1), dtype=torch.float64)
    weight = torch.as_tensor(prior / free.reshape(m, -1).sum(axis=1), dtype=torch.float64)  # start cell uniform
    r, c = np.divmod(cells[:, :-1], w)
    move = np.asarray(MOVES)[actions]  # (N, T, 2)
    tr, tc = r + move[..., 0], c + move[..., 1]
    inside = (tr >= 0) & (tr < h) & (tc >= 0) & (tc < w)
    target = np.where(inside, tr * w + tc, 0)
    stayed = cells[:, 1:] == cells[:, :-1]
    seen_free = np.zeros((n, t1, h * w), dtype=bool)  # cells 0..t stood on
    seen_free[np.arange(n)[:, None], np.arange(t1)[None], cells] = True
    seen_free = np.maximum.accumulate(seen_free, axis=1)
    seen_wall = np.zeros((n, t1, h * w), dtype=bool)  # in-grid targets of the stays among transitions 0..t-1
    blocked = stayed & inside
    nn, tt = np.nonzero(blocked)
    seen_wall[nn, tt + 1, target[nn, tt]] = True
    seen_wall = np.maximum.accumulate(seen_wall, axis=1)
    # query (walk, t): predict cell t + 1 from what transitions 0..t-1 and cell t showed
    q_free = seen_free[:, :-1].reshape(-1, h * w)
    q_wall = seen_wall[:, :-1].reshape(-1, h * w)
    q_target = target.reshape(-1)
    q_open = inside.reshape(-1) & ~q_free[np.arange(len(q_target)), q_target] \
        & ~q_wall[np.arange(len(q_target)), q_target]  # an in-grid target of unknown state
    acc = np.ones(len(q_target))
    todo = np.flatnonzero(q_open)
    for i in range(0, len(todo), chunk):
        idx = todo[i : i + chunk]
        f = torch.as_tensor(q_free[idx], dtype=torch.float64)
        wl = torch.as_tensor(q_wall[idx], dtype=torch.float64)
        agree = (layouts @ f.T == f.sum(1)) & (layouts @ wl.T == 0)  # (M, Q)
        mass = agree * weight[:, None]
        p = (mass * layouts[:, torch.as_tensor(q_target[idx])]).sum(0) / mass.sum(0)
        acc[idx] = torch.maximum(p, 1 - p).numpy()
    return acc.reshape(n, t1 - 1)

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

from apclab.envs.gridworld import Layout, observe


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

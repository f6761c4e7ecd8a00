"""The exact Bayes ceiling for room classification on gridworld walks.

Dynamics are deterministic, so after a walk the posterior over rooms is uniform over the rooms in which
some start cell reproduces the observed sequence under the same actions. The best any classifier can do on
an episode is 1 / (number of consistent rooms); the ceiling is the mean of that over episodes.
"""

from __future__ import annotations

import numpy as np

from apclab.envs.gridworld import Layout, observe


def consistent_rooms(
    layout: Layout, obs: np.ndarray, actions: np.ndarray, mode: str, patch: int = 3
) -> np.ndarray:
    """(N, R, T+1) bool: room r explains the first t transitions of episode n (rooms = the layout's slots).

    Every (episode, room, start cell) triple is simulated at once; a triple survives while its observations
    equal the episode's.
    """
    n, t1 = obs.shape[:2]
    r = layout.n_slots
    h, w = layout.room_shape
    cells = np.stack(np.divmod(np.arange(h * w), w), axis=1)  # (C, 2)
    c = len(cells)
    slot = np.repeat(np.arange(r), c)  # (R*C,)
    start = np.tile(cells, (r, 1))  # (R*C, 2)
    valid = layout.free[slot, start[:, 0], start[:, 1]]  # start must be a free cell
    slot_b = np.tile(slot, n)  # (N*R*C,)
    pos_b = np.tile(start, (n, 1))
    alive = np.tile(valid, n).reshape(n, r, c)
    flat_obs = obs.reshape(n, t1, -1)
    out = np.zeros((n, r, t1), dtype=bool)
    for t in range(t1):
        if t > 0:
            act = np.repeat(actions[:, t - 1], r * c)
            slot_b, pos_b = layout.step(slot_b, pos_b, act)
        o = observe(layout, slot_b, pos_b, mode, patch).reshape(n, r, c, -1)
        alive &= (o == flat_obs[:, t, None, None, :]).all(axis=-1)
        out[:, :, t] = alive.any(axis=2)
    return out


def bayes_accuracy(consistent: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Ceiling after each step: (T+1,) mean over episodes of [true room consistent] / #consistent rooms."""
    n = consistent.shape[0]
    true = consistent[np.arange(n), labels]  # (N, T+1)
    count = consistent.sum(axis=1)
    return (true / np.maximum(count, 1)).mean(axis=0)

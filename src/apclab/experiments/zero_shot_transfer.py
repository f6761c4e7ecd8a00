"""`zero-shot-transfer` (paper Fig. 5): a model trained on the vertical and horizontal hallways only; points
on the line through the two clusters' centres (and beyond them) generate transition functions, and each is
drawn as the room it implies.

Reconstruction: under a fixed s2, the generated function predicts the next cell for every (cell, move) pair
(the limit of a long random policy); see `reconstruct` for how the free cells are read off.
"""

from __future__ import annotations

from dataclasses import dataclass

import matplotlib.pyplot as plt
import numpy as np
import torch

from apclab import collect
from apclab.envs.gridworld import MOVES
from apclab.envs.layouts import HALLWAYS, _connected, load_rooms, select_rooms
from apclab.evaluation import infer_dataset
from apclab.experiments.common import Context, train_rooms, write_results
from apclab.models.apc import APC

NAME = "zero-shot-transfer"
CLAIM = ("Paper Fig. 5: trained on two hallways only, s2 interpolated between their clusters generates "
         "transition functions of rooms never seen, changing smoothly along the line.")


@dataclass(frozen=True)
class Params:
    tau: int = 15
    train_episodes: int = 128_000  # walks collected to train on; the budget is the preset's train.episodes
    per_room: int = 200
    points: int = 201  # the generated room changes within narrow bands of alpha: sample finely
    low: float = -0.5  # line parameter alpha: 0 = hall-v centre, 1 = hall-h centre
    high: float = 1.5


def params_for(preset: str) -> Params:
    return Params(train_episodes=2000, per_room=50, points=9) if preset == "debug" else Params()


@torch.no_grad()
def reconstruct(model: APC, s2: np.ndarray, shape: tuple[int, int], confidence: float = 0.3) -> np.ndarray:
    """(P, H, W) bool free maps implied by the transition functions that each s2 (P, d) generates.

    From a cell, a move's prediction is confident when its largest output is >= `confidence`, and possible
    when it stays or steps to the neighbour in that direction. A cell is free when at least two of its moves
    are predicted confidently and every confident prediction is possible: rows of cells never visited in
    training (walls) keep their random initial values and give impossible predictions. The room is then what
    the predicted moves reach from the largest set of such cells connected both ways: a wall cell that is
    free in another training room has plausible rows, but no move of this room's function enters it.
    """
    h, w = shape
    n = h * w
    p = len(s2)
    cells = torch.eye(n).repeat(p * 4, 1)  # every (point, action, cell)
    actions = torch.arange(4).repeat_interleave(n).repeat(p)
    z = torch.as_tensor(s2, dtype=torch.float32).repeat_interleave(4 * n, 0)
    pred, _ = model.predict(z, cells[:, None], actions[:, None])
    pred = pred[:, 0].view(p, 4, n, n)  # (point, action, from cell, to cell)
    dest = pred.argmax(-1).numpy()  # (P, 4, n): predicted next cell index
    sure = (pred.max(-1).values >= confidence).numpy()
    rr, cc = np.divmod(np.arange(n), w)
    possible = np.ones((p, n), dtype=bool)
    for a, (dr, dc) in enumerate(MOVES):
        tr, tc = rr + dr, cc + dc
        inside = (tr >= 0) & (tr < h) & (tc >= 0) & (tc < w)
        step = np.where(inside, tr * w + tc, -1)
        possible &= ~sure[:, a] | (dest[:, a] == np.arange(n)) | (dest[:, a] == step)
    free = possible & (sure.sum(axis=1) >= 2)
    dest = np.where(sure, dest, np.arange(n))  # an unsure move counts as staying
    # Directed graph of predicted successful moves between candidate cells. Its largest strongly connected set
    # (cells the agent can walk between both ways) is the core of the room; the room is what an agent starting
    # there reaches, as a random policy run under the generated function would.
    edges = np.zeros((p, n, n), dtype=bool)
    for a in range(4):
        edges[np.arange(p)[:, None], np.arange(n)[None], dest[:, a]] = True
    edges &= free[:, :, None] & free[:, None, :]
    reach = edges | np.eye(n, dtype=bool)
    for _ in range(int(np.ceil(np.log2(n))) + 1):  # transitive closure by repeated squaring
        reach = reach | (reach.astype(np.float32) @ reach.astype(np.float32) > 0)
    scc = reach & reach.transpose(0, 2, 1) & free[:, :, None] & free[:, None, :]  # scc[p, i]: i's component
    biggest = scc.sum(axis=2).argmax(axis=1)
    free = reach[np.arange(p), biggest] & free
    return free.reshape(p, h, w)


def run(ctx: Context) -> dict:
    prm = ctx.params
    rooms = select_rooms(load_rooms(), HALLWAYS, "<builtin>")
    model, _, _ = train_rooms(ctx, "hallways", rooms, prm.tau, prm.train_episodes)
    ev = collect.rooms(rooms, prm.per_room * 2, prm.tau, seed=2)
    s2 = infer_dataset(model, ev, ctx.cfg)
    centres = np.stack([s2[ev.labels == i].mean(0) for i in range(2)])
    alphas = np.linspace(prm.low, prm.high, prm.points)
    line = centres[0] + alphas[:, None] * (centres[1] - centres[0])
    grids = reconstruct(model, np.concatenate([centres, line]), rooms[0].shape)
    at_centres, along = grids[:2], grids[2:]
    acc = [float((at_centres[i] == rooms[i].free).mean()) for i in range(2)]
    valid = [bool(g.any() and _connected(g)) for g in along]
    keys = [g.tobytes() for g, v in zip(along, valid, strict=True) if v]
    train_keys = {r.free.tobytes() for r in rooms}
    distinct = len(set(keys))
    novel = len(set(keys) - train_keys)
    steps = [int((a != b).sum()) for a, b in zip(along, along[1:], strict=False)]
    figure = _plot(ctx, along, alphas, valid, rooms)
    metrics = {
        "reconstruction_accuracy_hall_v": acc[0], "reconstruction_accuracy_hall_h": acc[1],
        "distinct_valid_rooms": distinct, "novel_valid_rooms": novel, "points": prm.points,
        "mean_cells_changed_between_neighbours": float(np.mean(steps)),
        "max_cells_changed_between_neighbours": int(max(steps)),
        "alphas": alphas.tolist(),
        "rooms": ["/".join("".join("." if f else "#" for f in row) for row in g) for g in along],
    }
    return write_results(ctx, NAME, CLAIM, metrics, [figure])


def _plot(ctx: Context, grids: np.ndarray, alphas: np.ndarray, valid: list[bool], rooms) -> str:
    """The rooms in order of alpha: the ends, the two centres, and every point where the room changes."""
    keep = {0, len(grids) - 1, int(np.abs(alphas).argmin()), int(np.abs(alphas - 1).argmin())}
    keep |= {i for i in range(1, len(grids)) if not np.array_equal(grids[i], grids[i - 1])}
    idx = sorted(keep)
    grids, alphas, valid = grids[idx], alphas[idx], [valid[i] for i in idx]
    n = len(grids)
    fig, axes = plt.subplots(1, n, figsize=(max(4.0, 1.1 * n), 1.8))
    for ax, g, a, v in zip(np.atleast_1d(axes), grids, alphas, valid, strict=True):
        ax.imshow(~g, cmap="Greys", vmin=0, vmax=1.4)
        ax.set_xticks([])
        ax.set_yticks([])
        label = {0.0: rooms[0].name, 1.0: rooms[1].name}.get(round(float(a), 6), f"a={a:.3f}")
        ax.set_title(label, fontsize=7, color="k" if v else "r")
    fig.suptitle("Rooms generated along s2 = c_v + a (c_h - c_v), where they change; grey = wall, red: not valid",
                 fontsize=8)
    fig.tight_layout()
    fig.savefig(ctx.out / "interpolated_rooms.png", dpi=130)
    plt.close(fig)
    return "interpolated_rooms.png"

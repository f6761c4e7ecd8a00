"""Gridworld dynamics, vectorized over agents, and a single-agent Gymnasium env over the same dynamics.

Every layout is compiled to *slots*: a slot is one placed room (a rooms collection is a set of unconnected
slots; a world is slots joined by doors). An agent is `(slot, row, col)`; all agents step at once in numpy.

Actions: 0 up, 1 down, 2 left, 3 right. A move into a wall or off the room's edge leaves the agent in place;
off the edge at a door (the middle cell of an edge shared with a neighbouring room, or wherever the world file's
`[doors]` puts one) it enters that room at the door's other cell.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from apclab.envs.layouts import Room, World, load_rooms, load_world, select_rooms
from apclab.errors import ApclabError

MOVES = np.array([[-1, 0], [1, 0], [0, -1], [0, 1]], dtype=np.int64)  # up, down, left, right
N_ACTIONS = 4
OBS_MODES = ("position", "patch", "position+patch")


@dataclass(frozen=True)
class Layout:
    """Compiled slots. `free` (S, H, W) bool in the world's frame (rooms smaller than the frame are padded with
    walls at their bottom and right); `neighbour` (S, 4) a slot reached through a door on each edge, -1 if none;
    `slot_room` (S,) index into `room_names`; `slot_cell` (S, 2) the slot's place in its world; `shape` (S, 2)
    each slot's own room size; `door_to` (S, H, W, 4) the state `slot * H * W + row * W + col` a move off the
    room's edge from that cell reaches through a door, -1 where it bumps."""

    free: np.ndarray
    neighbour: np.ndarray
    slot_room: np.ndarray
    slot_cell: np.ndarray
    room_names: tuple[str, ...]
    shape: np.ndarray
    door_to: np.ndarray

    @property
    def room_shape(self) -> tuple[int, int]:
        return self.free.shape[1], self.free.shape[2]

    @property
    def n_slots(self) -> int:
        return self.free.shape[0]

    @staticmethod
    def from_rooms(rooms: list[Room]) -> Layout:
        shapes = {r.shape for r in rooms}
        if len(shapes) != 1:
            raise ApclabError(f"rooms collected together must have one size, got {sorted(shapes)}")
        n = len(rooms)
        h, w = rooms[0].shape
        return Layout(
            free=np.stack([r.free for r in rooms]),
            neighbour=np.full((n, 4), -1, dtype=np.int64),
            slot_room=np.arange(n, dtype=np.int64),
            slot_cell=np.zeros((n, 2), dtype=np.int64),
            room_names=tuple(r.name for r in rooms),
            shape=np.tile(np.array([h, w], dtype=np.int64), (n, 1)),
            door_to=np.full((n, h, w, 4), -1, dtype=np.int64),
        )

    @staticmethod
    def from_world(world: World) -> Layout:
        names = tuple(world.rooms)
        cells = [(i, j) for i, row in enumerate(world.slots) for j, n in enumerate(row) if n is not None]
        index = {cell: s for s, cell in enumerate(cells)}
        h, w = world.room_shape
        free = np.zeros((len(cells), h, w), dtype=bool)
        shape = np.zeros((len(cells), 2), dtype=np.int64)
        for s, (i, j) in enumerate(cells):
            room = world.rooms[world.slots[i][j]]
            free[s, :room.shape[0], :room.shape[1]] = room.free
            shape[s] = room.shape
        neighbour = np.full((len(cells), 4), -1, dtype=np.int64)
        door_to = np.full((len(cells), h, w, 4), -1, dtype=np.int64)
        for door in world.door_list:
            (i, j, r, c), (i2, j2, r2, c2) = world.door_cells(door)
            a, b = index[(i, j)], index[(i2, j2)]
            out = 3 if door.side == "right" else 1  # the move from a to b: right or down; back is out ^ 1
            door_to[a, r, c, out] = (b * h + r2) * w + c2
            door_to[b, r2, c2, out ^ 1] = (a * h + r) * w + c
            neighbour[a, out], neighbour[b, out ^ 1] = b, a
        return Layout(
            free=free,
            neighbour=neighbour,
            slot_room=np.array([names.index(world.slots[i][j]) for i, j in cells], dtype=np.int64),
            slot_cell=np.array(cells, dtype=np.int64).reshape(-1, 2),
            room_names=names,
            shape=shape,
            door_to=door_to,
        )

    def free_cells(self, slot: int) -> np.ndarray:
        """(n, 2) free cells of one slot, row-major."""
        return np.argwhere(self.free[slot])

    def step(self, slot: np.ndarray, pos: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Move every agent: `slot` (B,), `pos` (B, 2), `action` (B,) -> new (slot, pos)."""
        h, w = self.room_shape
        target = pos + MOVES[action]  # (B, 2)
        size = self.shape[slot]  # (B, 2): each slot's own room
        inside = (target >= 0).all(axis=1) & (target < size).all(axis=1)
        tr, tc = np.clip(target[:, 0], 0, h - 1), np.clip(target[:, 1], 0, w - 1)
        move_in = inside & self.free[slot, tr, tc]
        # Leaving through an edge: only at a door, into the cell of the neighbouring room it joins.
        dest = self.door_to[slot, pos[:, 0], pos[:, 1], action]
        cross = ~inside & (dest >= 0)
        new_slot = np.where(cross, dest // (h * w), slot)
        through = np.stack(np.divmod(dest % (h * w), w), axis=1)
        new_pos = np.where(move_in[:, None], target, np.where(cross[:, None], through, pos))
        return new_slot, new_pos

    def random_starts(self, rng: np.random.Generator, slot: np.ndarray) -> np.ndarray:
        """A uniformly random free cell in each given slot: (B, 2)."""
        flat = self.free.reshape(self.n_slots, -1)
        # Inverse-CDF sampling over each slot's free cells, vectorized.
        cdf = np.cumsum(flat[slot], axis=1)
        u = rng.integers(0, cdf[:, -1])
        idx = (cdf <= u[:, None]).sum(axis=1)
        return np.stack(np.divmod(idx, self.room_shape[1]), axis=1)


def obs_size(mode: str, room_shape: tuple[int, int], patch: int) -> int:
    n = room_shape[0] * room_shape[1]
    return {"position": n, "patch": patch * patch, "position+patch": n + patch * patch}[mode]


def obs_spec(mode: str, room_shape: tuple[int, int], patch: int) -> list[dict]:
    """How to score a predicted observation: segments compared by argmax (`onehot`) or threshold (`binary`)."""
    n = room_shape[0] * room_shape[1]
    spec = []
    if "position" in mode:
        spec.append({"name": "position", "kind": "onehot", "size": n})
    if "patch" in mode:
        spec.append({"name": "patch", "kind": "binary", "size": patch * patch})
    return spec


def observe(layout: Layout, slot: np.ndarray, pos: np.ndarray, mode: str, patch: int = 3) -> np.ndarray:
    """Observations (B, D) uint8 in the room's own reference frame."""
    if mode not in OBS_MODES:
        raise ApclabError(f"obs mode {mode!r} unknown (choose from {', '.join(OBS_MODES)})")
    h, w = layout.room_shape
    parts = []
    if "position" in mode:
        onehot = np.zeros((len(slot), h * w), dtype=np.uint8)
        onehot[np.arange(len(slot)), pos[:, 0] * w + pos[:, 1]] = 1
        parts.append(onehot)
    if "patch" in mode:
        if patch < 1 or patch % 2 == 0:
            raise ApclabError(f"patch size must be odd and >= 1, got {patch}")
        k = patch // 2
        walls = np.pad(~layout.free, ((0, 0), (k, k), (k, k)), constant_values=True)
        dr, dc = np.meshgrid(np.arange(patch), np.arange(patch), indexing="ij")
        cells = walls[slot[:, None, None], pos[:, 0, None, None] + dr, pos[:, 1, None, None] + dc]
        parts.append(cells.reshape(len(slot), -1).astype(np.uint8))
    return np.concatenate(parts, axis=1)


def random_walks(
    layout: Layout, slot: np.ndarray, pos: np.ndarray, actions: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Roll out `actions` (B, T) from (slot, pos): returns slots (B, T+1) and positions (B, T+1, 2)."""
    slots, positions = [slot], [pos]
    for t in range(actions.shape[1]):
        slot, pos = layout.step(slot, pos, actions[:, t])
        slots.append(slot)
        positions.append(pos)
    return np.stack(slots, axis=1), np.stack(positions, axis=1)


class GridEnv(gym.Env):
    """
    ## Description
    An agent in a room of walls (`apclab/GridRoom-v0`) or in a world of rooms joined by doors
    (`apclab/GridWorld-v0`), the environments of the APC paper's gridworld experiments.

    ## Observation
    `position`: one-hot (H*W,) of the cell in the current room's own reference frame; `patch`: the k x k
    egocentric patch of walls (1 wall, 0 free; outside the room counts as wall); `position+patch`: both.
    Box(0, 1, float32).

    ## Action
    Discrete(4): 0 up, 1 down, 2 left, 3 right. Moves into walls or off the room's edge leave the agent in place.

    ## Reward
    0 each step, or 1 on reaching `goal` (slot index, row, col) when a goal is given.

    ## Termination
    Terminates on reaching the goal; truncates after `max_steps` steps.
    """

    metadata = {"render_modes": ["ansi"]}

    def __init__(
        self,
        layout: Layout,
        obs: str = "position",
        patch: int = 3,
        max_steps: int = 100,
        goal: tuple[int, int, int] | None = None,
        render_mode: str | None = None,
    ):
        if obs not in OBS_MODES:
            raise ApclabError(f"obs mode {obs!r} unknown (choose from {', '.join(OBS_MODES)})")
        self.layout, self.obs_mode, self.patch, self.max_steps, self.goal = layout, obs, patch, max_steps, goal
        self.render_mode = render_mode
        size = obs_size(obs, layout.room_shape, patch)
        self.observation_space = gym.spaces.Box(0.0, 1.0, (size,), dtype=np.float32)
        self.action_space = gym.spaces.Discrete(N_ACTIONS)
        self._slot = np.zeros(1, dtype=np.int64)
        self._pos = np.zeros((1, 2), dtype=np.int64)
        self._t = 0

    def _obs(self) -> np.ndarray:
        return observe(self.layout, self._slot, self._pos, self.obs_mode, self.patch)[0].astype(np.float32)

    def _info(self) -> dict:
        s = int(self._slot[0])
        return {"slot": s, "room": self.layout.room_names[self.layout.slot_room[s]], "pos": tuple(self._pos[0])}

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._slot = self.np_random.integers(0, self.layout.n_slots, size=1)
        self._pos = self.layout.random_starts(self.np_random, self._slot)
        self._t = 0
        return self._obs(), self._info()

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self._slot, self._pos = self.layout.step(self._slot, self._pos, np.array([int(action)]))
        self._t += 1
        reached = self.goal is not None and (int(self._slot[0]), *map(int, self._pos[0])) == tuple(self.goal)
        return self._obs(), float(reached), bool(reached), self._t >= self.max_steps, self._info()

    def render(self) -> str:
        s, (r, c) = int(self._slot[0]), self._pos[0]
        grid = [["." if f else "#" for f in row] for row in self.layout.free[s]]
        grid[r][c] = "A"
        return "\n".join("".join(row) for row in grid)


def make_room_env(rooms_file: str | None = None, room: str | None = None, **kwargs: Any) -> GridEnv:
    """`apclab/GridRoom-v0`: one room (default: the first built-in room)."""
    rooms = load_rooms(rooms_file)
    chosen = select_rooms(rooms, [room] if room else None, rooms_file or "<builtin>")[:1]
    return GridEnv(Layout.from_rooms(chosen), **kwargs)


def make_world_env(rooms_file: str | None = None, world_file: str | None = None, **kwargs: Any) -> GridEnv:
    """`apclab/GridWorld-v0`: a world of rooms (default: the built-in world)."""
    return GridEnv(Layout.from_world(load_world(world_file, load_rooms(rooms_file))), **kwargs)

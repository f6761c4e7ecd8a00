"""Rooms and worlds: the `*.rooms` and `*.world` text formats (docs/formats.md), parsed with one error per fault.

A room is a boolean grid `free[r, c]` (`.` free, `#` wall). A world places rooms of one size on a grid of
slots; adjacent rooms are joined by a door in the middle of their shared edge.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Collection
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from apclab.errors import ApclabError, where

BUILTIN_ROOMS = "builtin.rooms"
BUILTIN_WORLD = "builtin.world"
INFERENCE_ROOMS = ("kitchen", "bedroom", "bathroom", "study", "hall")  # five 5x5 rooms (Fig. 2A, 9)
HALLWAYS = ("hall-v", "hall-h")  # Fig. 5, zero-shot transfer
SMALL_ROOMS = ("ring", "cross")  # two 3x3 types composed into worlds (Fig. 11)


class LayoutError(ApclabError):
    """A malformed rooms or world file."""


@dataclass(frozen=True)
class Room:
    """One room: `free` is (H, W) bool, True where the agent may stand."""

    name: str
    free: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.free.shape  # type: ignore[return-value]

    def to_text(self) -> str:
        rows = ("".join("." if f else "#" for f in row) for row in self.free)
        return f"[{self.name}]\n" + "\n".join(rows) + "\n"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Room) and self.name == other.name and np.array_equal(self.free, other.free)

    def __hash__(self) -> int:
        return hash((self.name, self.free.tobytes(), self.free.shape))


def _connected(free: np.ndarray) -> bool:
    """True when the free cells are one 4-connected component."""
    cells = list(zip(*np.nonzero(free), strict=True))
    seen = {cells[0]}
    todo = deque([cells[0]])
    while todo:
        r, c = todo.popleft()
        for nr, nc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
            if 0 <= nr < free.shape[0] and 0 <= nc < free.shape[1] and free[nr, nc] and (nr, nc) not in seen:
                seen.add((nr, nc))
                todo.append((nr, nc))
    return len(seen) == len(cells)


def connected_all(free: np.ndarray) -> np.ndarray:
    """(M,) bool: the free cells of each (M, H, W) layout form one 4-connected component (`_connected` for many
    layouts at once, by flood fill from each layout's first free cell; a layout with no free cell counts)."""
    flat = free.reshape(len(free), -1)
    seed = flat.argmax(axis=1)  # the first free cell of each layout
    reach = np.zeros_like(free)
    reach.reshape(len(free), -1)[np.arange(len(free)), seed] = True
    while True:
        grown = reach.copy()
        grown[:, 1:] |= reach[:, :-1]
        grown[:, :-1] |= reach[:, 1:]
        grown[:, :, 1:] |= reach[:, :, :-1]
        grown[:, :, :-1] |= reach[:, :, 1:]
        grown &= free
        if np.array_equal(grown, reach):
            return (reach == free).all(axis=(1, 2))
        reach = grown


def parse_rooms(text: str, source: str = "<rooms>") -> dict[str, Room]:
    """Parse a rooms file. Returns rooms in file order; raises LayoutError naming `source:line`."""
    rooms: dict[str, Room] = {}
    name: str | None = None
    name_line = 0
    rows: list[str] = []

    def finish() -> None:
        if name is None:
            return
        if not rows:
            raise LayoutError(f"{where(source, name_line)}: room [{name}] has no rows")
        free = np.array([[ch == "." for ch in row] for row in rows], dtype=bool)
        if not free.any():
            raise LayoutError(f"{where(source, name_line)}: room [{name}] has no free cell")
        if not _connected(free):
            raise LayoutError(f"{where(source, name_line)}: room [{name}] has free cells that are not 4-connected")
        rooms[name] = Room(name, free)

    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith(";"):
            continue
        if line.startswith("["):
            finish()
            if not line.endswith("]") or len(line) < 3:
                raise LayoutError(f"{where(source, lineno)}: bad room header {line!r}, expected [name]")
            name = line[1:-1].strip()
            if not name or any(ch.isspace() for ch in name) or name == "-":
                raise LayoutError(f"{where(source, lineno)}: bad room name {name!r} (no spaces, not '-')")
            if name in rooms:
                raise LayoutError(f"{where(source, lineno)}: duplicate room name [{name}]")
            name_line, rows = lineno, []
            continue
        if name is None:
            raise LayoutError(f"{where(source, lineno)}: row before any [name] header")
        bad = sorted(set(line) - {".", "#"})
        if bad:
            raise LayoutError(
                f"{where(source, lineno)}: unknown character {bad[0]!r} in room [{name}] (use '.' free, '#' wall)"
            )
        if rows and len(line) != len(rows[0]):
            raise LayoutError(f"{where(source, lineno)}: row has {len(line)} cells, expected {len(rows[0])}")
        rows.append(line)
    finish()
    if not rooms:
        raise LayoutError(f"{source}: no rooms in file")
    return rooms


def rooms_to_text(rooms: dict[str, Room]) -> str:
    return "\n".join(room.to_text() for room in rooms.values())


@dataclass(frozen=True)
class World:
    """Rooms placed on a grid of slots; `slots[i][j]` is a room name or None."""

    slots: tuple[tuple[str | None, ...], ...]
    rooms: dict[str, Room]

    @property
    def room_shape(self) -> tuple[int, int]:
        return next(iter(self.rooms.values())).shape

    @property
    def grid_shape(self) -> tuple[int, int]:
        return len(self.slots), len(self.slots[0])

    def to_text(self) -> str:
        return "\n".join(" ".join(s or "-" for s in row) for row in self.slots) + "\n"


def parse_world(text: str, rooms: dict[str, Room], source: str = "<world>") -> World:
    """Parse a world file against `rooms`; checks sizes and that every pair of neighbours has a door."""
    rows: list[tuple[str | None, ...]] = []
    lines: list[int] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith(";"):
            continue
        names = line.split()
        for n in names:
            if n != "-" and n not in rooms:
                known = ", ".join(rooms)
                raise LayoutError(f"{where(source, lineno)}: unknown room {n!r} (rooms file has: {known})")
        if rows and len(names) != len(rows[0]):
            raise LayoutError(f"{where(source, lineno)}: row has {len(names)} slots, expected {len(rows[0])}")
        rows.append(tuple(None if n == "-" else n for n in names))
        lines.append(lineno)
    if not rows:
        raise LayoutError(f"{source}: no rows in world file")
    used = [(r, c, n) for r, row in enumerate(rows) for c, n in enumerate(row) if n is not None]
    if not used:
        raise LayoutError(f"{source}: world has no room, only empty slots")
    shape = rooms[used[0][2]].shape
    for r, _c, n in used:
        if rooms[n].shape != shape:
            raise LayoutError(
                f"{where(source, lines[r])}: room {n!r} is {rooms[n].shape[0]}x{rooms[n].shape[1]}, "
                f"other rooms in this world are {shape[0]}x{shape[1]}"
            )
    h, w = shape
    for r, c, n in used:
        right = rows[r][c + 1] if c + 1 < len(rows[r]) else None
        if right is not None and not (rooms[n].free[h // 2, w - 1] and rooms[right].free[h // 2, 0]):
            raise LayoutError(
                f"{where(source, lines[r])}: no door possible between {n!r} and {right!r}: "
                f"the middle cells of their shared edge (row {h // 2}) must both be free"
            )
        below = rows[r + 1][c] if r + 1 < len(rows) else None
        if below is not None and not (rooms[n].free[h - 1, w // 2] and rooms[below].free[0, w // 2]):
            raise LayoutError(
                f"{where(source, lines[r + 1])}: no door possible between {n!r} and {below!r}: "
                f"the middle cells of their shared edge (column {w // 2}) must both be free"
            )
    return World(tuple(rows), {n: rooms[n] for n in dict.fromkeys(n for _, _, n in used)})


def _read(path: str | Path) -> str:
    p = Path(path)
    if p.is_dir():
        raise LayoutError(f"{p}: is a directory, expected a text file")
    if not p.is_file():
        raise ApclabError(f"{p}: no such file")
    try:
        return p.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as e:
        raise LayoutError(f"{p}: not UTF-8 text ({e.reason} at byte {e.start})") from None


def load_rooms(path: str | Path | None = None, builtin: str = BUILTIN_ROOMS) -> dict[str, Room]:
    """Rooms from a file, or with no path the built-in rooms file named `builtin` (`builtin.rooms`,
    `office.rooms`: the package's copy of examples/office.rooms)."""
    if path is None:
        text = resources.files("apclab.assets").joinpath(builtin).read_text(encoding="utf-8")
        return parse_rooms(text, f"<builtin>/{builtin}")
    return parse_rooms(_read(path), str(path))


def load_world(path: str | Path | None, rooms: dict[str, Room], builtin: str = BUILTIN_WORLD) -> World:
    """A world file, or with no path the built-in world named `builtin` (`builtin.world`, `new.world`)."""
    if path is None:
        text = resources.files("apclab.assets").joinpath(builtin).read_text(encoding="utf-8")
        return parse_world(text, rooms, f"<builtin>/{builtin}")
    return parse_world(_read(path), rooms, str(path))


def select_rooms(rooms: dict[str, Room], names: list[str] | tuple[str, ...] | None, source: str) -> list[Room]:
    """The named rooms (all when `names` is empty), in the order given."""
    if not names:
        return list(rooms.values())
    for n in names:
        if n not in rooms:
            raise ApclabError(f"{source}: no room named {n!r} (has: {', '.join(rooms)})")
    return [rooms[n] for n in names]


def kept_cells(side: int) -> set[tuple[int, int]]:
    """The cells a random room of `side` always keeps free: the door cells (edge middles) and their inward
    neighbours."""
    m = side // 2
    return {(0, m), (side - 1, m), (m, 0), (m, side - 1), (1, m), (side - 2, m), (m, 1), (m, side - 2)}


def layout_split(free: np.ndarray, parts: int = 10) -> np.ndarray:
    """(...) int in 0..parts-1: a fixed hash of each (..., H, W) layout's walls, which splits the layouts of a
    generator into disjoint parts of about equal share (experiments keep parts apart for training and testing)."""
    flat = free.reshape(*free.shape[:-2], -1).astype(np.uint64)
    code = (flat << np.arange(flat.shape[-1], dtype=np.uint64)).sum(axis=-1, dtype=np.uint64)
    code = np.atleast_1d(code)  # arrays wrap on overflow silently, as the hash wants; numpy scalars warn
    mixed = (code * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(40)  # Fibonacci hashing: the high bits
    return (mixed % np.uint64(parts)).astype(np.int64).reshape(free.shape[:-2])


def random_room(side: int, rng: np.random.Generator, name: str, wall_share: float = 0.2) -> Room:
    """A `side` x `side` room of random interior walls: the door cells (edge middles) and their inward
    neighbours free, the free cells 4-connected. Redrawn until both hold (a few draws at the default share)."""
    if side < 3 or side % 2 == 0:
        raise LayoutError(f"random rooms need an odd side of at least 3 (doors sit at edge middles), got {side}")
    keep = kept_cells(side)
    for _ in range(1000):
        free = rng.random((side, side)) >= wall_share
        for r, c in keep:
            free[r, c] = True
        if _connected(free):
            return Room(name, free)
    raise LayoutError(f"no connected {side}x{side} room in 1000 draws at wall share {wall_share}")


def random_rooms(side: int, types: int, seed: int, wall_share: float = 0.2,
                 parts: Collection[int] | None = None) -> dict[str, Room]:
    """`types` distinct random rooms of one side, named `r<side>-<k>`; a (side, types, seed) names the set, and
    the first k rooms of a set are the set of k. With `parts`, only layouts whose `layout_split` is in it."""
    rng = np.random.default_rng([seed, side, 29])
    rooms: dict[str, Room] = {}
    codes: set[bytes] = set()
    stale = 0  # draws in a row that gave no new room
    while len(rooms) < types:
        room = random_room(side, rng, f"r{side}-{len(rooms)}", wall_share)
        code = np.packbits(room.free).tobytes()
        if code not in codes and (parts is None or int(layout_split(room.free)) in parts):
            codes.add(code)
            rooms[room.name] = room
            stale = 0
        elif (stale := stale + 1) >= 20_000:
            raise LayoutError(f"found only {len(rooms)} distinct random rooms of side {side} at wall share "
                              f"{wall_share} (20000 draws without a new one), fewer than the {types} asked for")
    return rooms


def sampled_rooms(side: int, n: int, seed: int, wall_share: float = 0.2, parts: Collection[int] | None = None,
                  prefix: str = "s") -> list[Room]:
    """`n` independent draws of `random_room` (a layout may repeat), restricted to the layouts whose
    `layout_split` is in `parts`: rooms distributed exactly as the generator conditioned on those parts."""
    rng = np.random.default_rng([seed, side, 37])
    out: list[Room] = []
    while len(out) < n:
        room = random_room(side, rng, f"{prefix}{side}-{len(out)}", wall_share)
        if parts is None or int(layout_split(room.free)) in parts:
            out.append(room)
    return out


def random_world(rooms: dict[str, Room], rows: int, cols: int, seed: int) -> World:
    """A full `rows` x `cols` grid of room types drawn uniformly from `rooms` (one size, door cells free), joined
    by a door wherever two rooms share an edge, as the world format puts them: every room is reachable."""
    rng = np.random.default_rng([seed, rows, cols, 31])
    names = list(rooms)
    slots = tuple(tuple(names[int(i)] for i in rng.integers(len(names), size=cols)) for _ in range(rows))
    return parse_world(World(slots, rooms).to_text(), rooms, f"<random {rows}x{cols} world, seed {seed}>")

"""Rooms and worlds: the `*.rooms` and `*.world` text formats (docs/formats.md), parsed with one error per fault.

A room is a boolean grid `free[r, c]` (`.` free, `#` wall). A world places rooms on a grid of slots; adjacent
rooms are joined by a door in the middle of their shared edge, or by the doors its `[doors]` section lists (at any
cell of a shared edge; rooms of different sizes line up at their top and left edges).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Collection
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import NamedTuple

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


SIDES = ("right", "down")  # a door line names the neighbour to the right of or below its slot


class Door(NamedTuple):
    """A door between slot (row, col) and its neighbour on `side` ("right": (row, col + 1), "down":
    (row + 1, col)), at cell `at` along their shared edge (a row for "right", a column for "down", counted from
    the top or left edge, where rooms of different sizes line up)."""

    row: int
    col: int
    side: str
    at: int


@dataclass(frozen=True)
class World:
    """Rooms placed on a grid of slots; `slots[i][j]` is a room name or None. `doors` joins neighbours; empty
    means the old convention, one door in the middle of every shared edge (`middle_doors`)."""

    slots: tuple[tuple[str | None, ...], ...]
    rooms: dict[str, Room]
    doors: tuple[Door, ...] = ()

    @property
    def room_shape(self) -> tuple[int, int]:
        """The frame every room of the world is observed in: the largest height and width (one room's shape in
        a world of one size)."""
        shapes = [r.shape for r in self.rooms.values()]
        return max(s[0] for s in shapes), max(s[1] for s in shapes)

    @property
    def grid_shape(self) -> tuple[int, int]:
        return len(self.slots), len(self.slots[0])

    def shared_edge(self, row: int, col: int, side: str) -> int:
        """Cells along the edge slot (row, col) shares with its neighbour on `side` (0: no neighbour)."""
        r2, c2 = (row, col + 1) if side == "right" else (row + 1, col)
        if r2 >= len(self.slots) or c2 >= len(self.slots[0]) or self.slots[r2][c2] is None:
            return 0
        a, b = self.rooms[self.slots[row][col]], self.rooms[self.slots[r2][c2]]
        axis = 0 if side == "right" else 1
        return min(a.shape[axis], b.shape[axis])

    def middle_doors(self) -> tuple[Door, ...]:
        """One door in the middle of every shared edge: the convention of world files without `[doors]`."""
        out = []
        for r, row in enumerate(self.slots):
            for c, name in enumerate(row):
                for side in SIDES:
                    n = self.shared_edge(r, c, side) if name is not None else 0
                    if n:
                        out.append(Door(r, c, side, n // 2))
        return tuple(out)

    @property
    def door_list(self) -> tuple[Door, ...]:
        return self.doors or self.middle_doors()

    def door_cells(self, door: Door) -> tuple[tuple[int, int, int, int], tuple[int, int, int, int]]:
        """The two cells a door joins, each as (slot row, slot col, cell row, cell col)."""
        r, c, side, k = door
        a = self.rooms[self.slots[r][c]]
        if side == "right":
            return (r, c, k, a.shape[1] - 1), (r, c + 1, k, 0)
        return (r, c, a.shape[0] - 1, k), (r + 1, c, 0, k)

    def to_text(self) -> str:
        grid = "\n".join(" ".join(s or "-" for s in row) for row in self.slots) + "\n"
        if not self.doors or set(self.doors) == set(self.middle_doors()):
            return grid
        by_edge: dict[tuple[int, int, str], list[int]] = {}
        for d in self.doors:
            by_edge.setdefault((d.row, d.col, d.side), []).append(d.at)
        lines = [f"{r} {c} {side} {' '.join(map(str, sorted(ks)))}" for (r, c, side), ks in by_edge.items()]
        return grid + "[doors]\n" + "\n".join(lines) + "\n"


def parse_world(text: str, rooms: dict[str, Room], source: str = "<world>") -> World:
    """Parse a world file against `rooms`: rows of room names, then optionally a `[doors]` section; checks
    that every door joins two free cells (and, with `[doors]`, that every room is reachable)."""
    rows: list[tuple[str | None, ...]] = []
    lines: list[int] = []
    door_lines: list[tuple[int, str]] = []
    doors_line = 0
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split(";", 1)[0].strip() if doors_line else raw.strip()
        if not line or line.startswith(";"):
            continue
        if line == "[doors]" and not doors_line:
            doors_line = lineno
            continue
        if doors_line:
            door_lines.append((lineno, line))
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
    world = World(tuple(rows), {n: rooms[n] for n in dict.fromkeys(n for _, _, n in used)})
    if not doors_line:
        for door in world.middle_doors():
            (r, c, i, j), (r2, c2, i2, j2) = world.door_cells(door)
            if not (rooms[rows[r][c]].free[i, j] and rooms[rows[r2][c2]].free[i2, j2]):
                what = "row" if door.side == "right" else "column"
                raise LayoutError(
                    f"{where(source, lines[r2])}: no door possible between {rows[r][c]!r} and {rows[r2][c2]!r}: "
                    f"the middle cells of their shared edge ({what} {door.at}) must both be free")
        return world
    doors = _parse_doors(world, door_lines, source)
    if not doors:
        raise LayoutError(f"{where(source, doors_line)}: [doors] lists no door")
    world = replace(world, doors=doors)
    _check_reachable(world, source, doors_line)
    return world


def _parse_doors(world: World, door_lines: list[tuple[int, str]], source: str) -> tuple[Door, ...]:
    """The `[doors]` lines: `ROW COL right|down AT [AT ...]`, one door per AT."""
    rows = world.slots
    doors: list[Door] = []
    for lineno, line in door_lines:
        at = where(source, lineno)
        parts = line.split()
        if len(parts) < 4:
            raise LayoutError(f"{at}: door line {line!r}: expected ROW COL right|down AT [AT ...]")
        try:
            r, c, ks = int(parts[0]), int(parts[1]), [int(k) for k in parts[3:]]
        except ValueError:
            raise LayoutError(f"{at}: door line {line!r}: ROW, COL and AT must be whole numbers") from None
        side = parts[2]
        if side not in SIDES:
            raise LayoutError(f"{at}: door side {side!r} unknown (choose from right, down)")
        if not (0 <= r < len(rows) and 0 <= c < len(rows[0])) or rows[r][c] is None:
            raise LayoutError(f"{at}: no room at slot ({r}, {c})")
        n = world.shared_edge(r, c, side)
        if not n:
            raise LayoutError(f"{at}: room {rows[r][c]!r} at ({r}, {c}) has no neighbour {side}")
        for k in ks:
            if not 0 <= k < n:
                raise LayoutError(f"{at}: door at {k} is off the shared edge of {n} cells (0..{n - 1})")
            door = Door(r, c, side, k)
            if door in doors:
                raise LayoutError(f"{at}: door {r} {c} {side} {k} listed twice")
            (r1, c1, i, j), (r2, c2, i2, j2) = world.door_cells(door)
            a, b = world.rooms[rows[r1][c1]], world.rooms[rows[r2][c2]]
            if not (a.free[i, j] and b.free[i2, j2]):
                raise LayoutError(f"{at}: no door possible at {k} between {rows[r1][c1]!r} and {rows[r2][c2]!r}: "
                                  f"cell ({i}, {j}) of the one and ({i2}, {j2}) of the other must both be free")
            doors.append(door)
    return tuple(doors)


def _check_reachable(world: World, source: str, line: int) -> None:
    """Every room of a world with `[doors]` is reachable from the first through its doors."""
    cells = [(r, c) for r, row in enumerate(world.slots) for c, n in enumerate(row) if n is not None]
    links: dict[tuple[int, int], set[tuple[int, int]]] = {x: set() for x in cells}
    for d in world.doors:
        there = (d.row, d.col + 1) if d.side == "right" else (d.row + 1, d.col)
        links[(d.row, d.col)].add(there)
        links[there].add((d.row, d.col))
    seen, todo = {cells[0]}, deque([cells[0]])
    while todo:
        for y in links[todo.popleft()] - seen:
            seen.add(y)
            todo.append(y)
    for x in cells:
        if x not in seen:
            first = world.slots[cells[0][0]][cells[0][1]]
            raise LayoutError(f"{where(source, line)}: room {world.slots[x[0]][x[1]]!r} at {x} is not reachable "
                              f"through the doors from {first!r} at {cells[0]}")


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
    twice = sorted({n for n in names if list(names).count(n) > 1})
    if twice:  # each context has a label of its own: a room asked for twice would be two contexts of one name
        raise ApclabError(f"{source}: room {twice[0]!r} is asked for twice; name each room once")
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

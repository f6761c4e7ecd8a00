"""Home files: the rooms of an egocentric 3D home (`*.home.toml` or `*.home.json`), parsed with one error per fault.

A home is a set of axis-aligned rectangular rooms on the floor plane (metres; x grows east, z grows south, as
in MiniWorld), each with its own wall, floor and ceiling textures, and doors between rooms that share a wall.
Rooms may touch but not overlap. A door is an opening in the shared wall, `width` metres wide, centred at `at`
(a coordinate along the wall; default: the middle of the part of the wall the two rooms share).

    [[room]]
    name = "kitchen"
    x = [0.0, 5.0]          # west and east walls
    z = [0.0, 4.0]          # north and south walls
    wall = "brick_wall"     # MiniWorld texture names (docs/formats.md lists them)
    floor = "floor_tiles_bw"
    ceiling = "ceiling_tiles"

    [[door]]
    between = ["kitchen", "living"]
    width = 1.2             # optional (default 1.2)

Parsing needs no OpenGL: textures are checked against the files that the miniworld package ships.
"""

from __future__ import annotations

import importlib.util
import json
import math
import re
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from apclab.errors import ApclabError

BUILTIN_HOME = "builtin.home.toml"
DEFAULT_DOOR_WIDTH = 1.2
MIN_ROOM_SIDE = 1.5  # metres: the agent (radius 0.4) must fit and turn
MAX_COORD = 1000.0  # metres: a home is a building, not a map (and MiniWorld draws in float32)
AGENT_RADIUS = 0.4
ROOM_KEYS = ("name", "x", "z", "wall", "floor", "ceiling")
DOOR_KEYS = ("between", "width", "at")


class HomeError(ApclabError):
    """A malformed home file."""


@dataclass(frozen=True)
class HomeRoom:
    name: str
    x: tuple[float, float]  # (min_x, max_x)
    z: tuple[float, float]  # (min_z, max_z)
    wall: str
    floor: str
    ceiling: str

    def contains(self, px: float, pz: float) -> bool:
        return self.x[0] <= px <= self.x[1] and self.z[0] <= pz <= self.z[1]

    @property
    def area(self) -> float:
        return (self.x[1] - self.x[0]) * (self.z[1] - self.z[0])


@dataclass(frozen=True)
class Door:
    a: int  # room indices
    b: int
    axis: str  # "x": the shared wall is a line x = const, the door spans z; "z": the other way
    wall: float  # the shared wall's coordinate
    lo: float  # the opening along the wall
    hi: float


@dataclass(frozen=True)
class Home:
    rooms: tuple[HomeRoom, ...]
    doors: tuple[Door, ...]
    text: str  # the file's text, kept in dataset metadata so a dataset describes its home
    source: str

    @property
    def room_names(self) -> list[str]:
        return [r.name for r in self.rooms]

    def room_at(self, px: float, pz: float) -> int:
        """Index of the room containing the point; in a doorway, the first room listed (-1: outside)."""
        for i, r in enumerate(self.rooms):
            if r.contains(px, pz):
                return i
        return -1


def texture_names() -> list[str]:
    """MiniWorld textures loadable by name (`<name>_1.png` in the package's textures directory)."""
    spec = importlib.util.find_spec("miniworld")
    if spec is None or not spec.submodule_search_locations:
        raise HomeError("the miniworld package is not installed (pip install miniworld==2.1.0)")
    folder = Path(list(spec.submodule_search_locations)[0]) / "textures"
    return sorted(p.name[: -len("_1.png")] for p in folder.glob("*_1.png"))


def _line_of(text: str, table: str, index: int, key: str | None = None) -> int | None:
    """Line (1-based) of the `index`-th `[[table]]` header of a TOML text, or of `key` inside that table."""
    lines = text.splitlines()
    header = re.compile(rf"^\s*\[\[\s*{table}\s*\]\]")
    starts = [i for i, ln in enumerate(lines) if header.match(ln)]
    if index >= len(starts):
        return None
    start = starts[index]
    if key is None:
        return start + 1
    pattern = re.compile(rf"^\s*{re.escape(key)}\s*=")
    for i in range(start + 1, len(lines)):
        if lines[i].lstrip().startswith("["):
            break
        if pattern.match(lines[i]):
            return i + 1
    return start + 1


class _Where:
    """Names the place of a fault: `file:line: room[2] (kitchen).x` for TOML, `file: room[2].x` for JSON."""

    def __init__(self, source: str, text: str, toml: bool):
        self.source, self.text, self.toml = source, text, toml

    def __call__(self, table: str, index: int, key: str | None = None, name: str | None = None) -> str:
        line = _line_of(self.text, table, index, key) if self.toml else None
        place = f"{self.source}:{line}" if line is not None else self.source
        label = f"{table}[{index}]" + (f" ({name})" if name else "") + (f".{key}" if key else "")
        return f"{place}: {label}"


def _span(value: Any, at: str) -> tuple[float, float]:
    if (not isinstance(value, list) or len(value) != 2
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)):
        raise HomeError(f"{at}: expected [min, max] in metres, got {value!r}")
    if not all(math.isfinite(v) and abs(v) <= MAX_COORD for v in value):
        raise HomeError(f"{at}: expected finite metres within [-{MAX_COORD:g}, {MAX_COORD:g}], got {value!r}")
    lo, hi = float(value[0]), float(value[1])
    if not hi - lo >= MIN_ROOM_SIDE:
        raise HomeError(f"{at}: [{lo}, {hi}] is {hi - lo:g} m wide, a room needs at least {MIN_ROOM_SIDE} m")
    return lo, hi


def _overlap(a: tuple[float, float], b: tuple[float, float]) -> float:
    return min(a[1], b[1]) - max(a[0], b[0])


def _shared_wall(ra: HomeRoom, rb: HomeRoom) -> tuple[str, float, tuple[float, float]] | None:
    """The wall two rooms share: (axis, coordinate, extent along it), or None if they do not touch."""
    for axis, other in (("x", "z"), ("z", "x")):
        a_span, b_span = getattr(ra, axis), getattr(rb, axis)
        for wall in (a_span[1], a_span[0]):
            if wall in (b_span[0], b_span[1]) and (wall == a_span[1]) != (wall == b_span[1]):
                ext_a, ext_b = getattr(ra, other), getattr(rb, other)
                if _overlap(ext_a, ext_b) > 0:
                    return axis, wall, (max(ext_a[0], ext_b[0]), min(ext_a[1], ext_b[1]))
    return None


def parse_home(text: str, source: str = "<home>", fmt: str = "toml") -> Home:
    """Parse a home file's text (`fmt` "toml" or "json"); raises HomeError naming the file, line and field."""
    try:
        data = tomllib.loads(text) if fmt == "toml" else json.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise HomeError(f"{source}: not valid TOML ({e})") from None
    except json.JSONDecodeError as e:
        raise HomeError(f"{source}:{e.lineno}: not valid JSON ({e.msg})") from None
    if not isinstance(data, dict):
        raise HomeError(f"{source}: a home file is a table with `room` and `door` lists")
    unknown = sorted(set(data) - {"room", "door"})
    if unknown:
        raise HomeError(f"{source}: unknown key {unknown[0]!r} (a home has `room` and `door` lists)")
    at = _Where(source, text, fmt == "toml")
    rooms_raw = data.get("room", [])
    if not isinstance(rooms_raw, list) or len(rooms_raw) < 2:
        raise HomeError(f"{source}: a home needs at least 2 rooms ([[room]] tables), got "
                        f"{len(rooms_raw) if isinstance(rooms_raw, list) else 0}")
    textures = set(texture_names())
    rooms: list[HomeRoom] = []
    for i, raw in enumerate(rooms_raw):
        if not isinstance(raw, dict):
            raise HomeError(f"{at('room', i)}: expected a table")
        name = raw.get("name")
        for key in raw:
            if key not in ROOM_KEYS:
                raise HomeError(f"{at('room', i, key, name)}: unknown key (a room has {', '.join(ROOM_KEYS)})")
        for key in ROOM_KEYS:
            if key not in raw:
                raise HomeError(f"{at('room', i, None, name)}: missing key {key!r}")
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
            raise HomeError(f"{at('room', i, 'name')}: expected a name of letters, digits, _ . -, got {name!r}")
        if name in [r.name for r in rooms]:
            raise HomeError(f"{at('room', i, 'name', name)}: room name {name!r} used twice")
        for key in ("wall", "floor", "ceiling"):
            if not isinstance(raw[key], str) or raw[key] not in textures:
                raise HomeError(f"{at('room', i, key, name)}: unknown texture {raw[key]!r} "
                                f"(known: {', '.join(sorted(textures))})")
        x, z = _span(raw["x"], at("room", i, "x", name)), _span(raw["z"], at("room", i, "z", name))
        rooms.append(HomeRoom(name, x, z, raw["wall"], raw["floor"], raw["ceiling"]))
    for i, ra in enumerate(rooms):
        for j in range(i):
            rb = rooms[j]
            if _overlap(ra.x, rb.x) > 0 and _overlap(ra.z, rb.z) > 0:
                raise HomeError(f"{at('room', i, None, ra.name)}: overlaps room {rb.name!r}; rooms may share "
                                f"walls but not floor")
    doors = _parse_doors(data.get("door", []), rooms, at, source)
    _check_connected(rooms, doors, source)
    return Home(tuple(rooms), tuple(doors), text, source)


def _parse_doors(doors_raw: Any, rooms: list[HomeRoom], at: _Where, source: str) -> list[Door]:
    if not isinstance(doors_raw, list):
        raise HomeError(f"{source}: `door` must be a list of tables ([[door]])")
    names = [r.name for r in rooms]
    doors: list[Door] = []
    for k, raw in enumerate(doors_raw):
        if not isinstance(raw, dict):
            raise HomeError(f"{at('door', k)}: expected a table")
        for key in raw:
            if key not in DOOR_KEYS:
                raise HomeError(f"{at('door', k, key)}: unknown key (a door has {', '.join(DOOR_KEYS)})")
        pair = raw.get("between")
        if not isinstance(pair, list) or len(pair) != 2 or not all(isinstance(p, str) for p in pair):
            raise HomeError(f"{at('door', k, 'between')}: expected two room names, got {pair!r}")
        for p in pair:
            if p not in names:
                raise HomeError(f"{at('door', k, 'between')}: no room named {p!r} (rooms: {', '.join(names)})")
        a, b = names.index(pair[0]), names.index(pair[1])
        if a == b:
            raise HomeError(f"{at('door', k, 'between')}: a door joins two different rooms, got {pair[0]!r} twice")
        shared = _shared_wall(rooms[a], rooms[b])
        if shared is None:
            raise HomeError(f"{at('door', k, 'between')}: rooms {pair[0]!r} and {pair[1]!r} share no wall")
        axis, wall, (lo, hi) = shared
        width = raw.get("width", DEFAULT_DOOR_WIDTH)
        if isinstance(width, bool) or not isinstance(width, int | float) or not width >= 2 * AGENT_RADIUS + 0.1 \
                or not math.isfinite(width):
            raise HomeError(f"{at('door', k, 'width')}: expected a number >= {2 * AGENT_RADIUS + 0.1:g} m "
                            f"(the agent is {2 * AGENT_RADIUS:g} m wide), got {width!r}")
        centre = raw.get("at", (lo + hi) / 2)
        if isinstance(centre, bool) or not isinstance(centre, int | float) or not math.isfinite(centre):
            raise HomeError(f"{at('door', k, 'at')}: expected a finite number, got {centre!r}")
        d_lo, d_hi = float(centre) - width / 2, float(centre) + width / 2
        if d_lo < lo - 1e-9 or d_hi > hi + 1e-9:
            raise HomeError(f"{at('door', k, 'at' if 'at' in raw else 'width')}: the door spans "
                            f"[{d_lo:g}, {d_hi:g}] but the shared wall spans only [{lo:g}, {hi:g}]")
        if any({d.a, d.b} == {a, b} for d in doors):
            raise HomeError(f"{at('door', k, 'between')}: rooms {pair[0]!r} and {pair[1]!r} already have a door")
        doors.append(Door(a, b, axis, wall, d_lo, d_hi))
    return doors


def _check_connected(rooms: list[HomeRoom], doors: list[Door], source: str) -> None:
    seen, todo = {0}, [0]
    while todo:
        i = todo.pop()
        for d in doors:
            for u, v in ((d.a, d.b), (d.b, d.a)):
                if u == i and v not in seen:
                    seen.add(v)
                    todo.append(v)
    cut = [r.name for i, r in enumerate(rooms) if i not in seen]
    if cut:
        raise HomeError(f"{source}: rooms {', '.join(cut)} cannot be reached from {rooms[0].name!r} through doors")


def load_home(path: str | Path | None = None) -> Home:
    """A home file (`.toml`, or `.json`); None: the built-in home."""
    if path is None:
        text = resources.files("apclab.assets").joinpath(BUILTIN_HOME).read_text(encoding="utf-8")
        return parse_home(text, f"<builtin {BUILTIN_HOME}>")
    p = Path(path)
    if not p.is_file():
        raise HomeError(f"{p}: no such file")
    try:
        text = p.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as e:
        raise HomeError(f"{p}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    return parse_home(text, str(p), "json" if p.suffix.lower() == ".json" else "toml")

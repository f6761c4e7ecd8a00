"""Property-based fuzzing of every parser of user text (docs/errors.md, "Fuzzing"): the rooms and world
parsers and the config loader (TOML files and `--set` strings).

Random text never raises anything but the parser's own error type, and that error names where it came from;
a valid input printed and re-parsed is identical. Two more rooms properties are in test_layouts.py.
Each property runs EXAMPLES examples (a few seconds each on one core).
"""

from __future__ import annotations

import math
import tempfile
from collections import deque
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from apclab.config import SECTIONS, Config, ConfigError, field_types, load_toml, parse_set, preset, to_toml
from apclab.envs.layouts import LayoutError, Room, World, load_rooms, parse_rooms, parse_world, rooms_to_text

EXAMPLES = 2000
FUZZ = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# --- rooms ----------------------------------------------------------------------------------------------------


@FUZZ
@given(st.text(max_size=200))
def test_rooms_any_unicode_text_parses_or_raises_layout_error(text):
    try:
        rooms = parse_rooms(text, "u.rooms")
    except LayoutError as e:
        assert str(e).startswith("u.rooms") and "\n" not in str(e)
        return
    for room in rooms.values():  # what parses is a valid room
        assert room.free.any() and room.free.ndim == 2


@pytest.fixture(scope="module")
def scratch():
    with tempfile.TemporaryDirectory() as d:
        yield Path(d)


@FUZZ
@given(st.binary(max_size=120))
def test_rooms_file_of_any_bytes_is_read_or_refused(scratch, raw):
    path = scratch / "b.rooms"
    path.write_bytes(raw)
    try:
        load_rooms(path)
    except LayoutError as e:
        assert str(e).startswith(str(path))


# --- worlds ---------------------------------------------------------------------------------------------------

ROOMS = parse_rooms(
    "[a]\n...\n...\n...\n"  # doors on every side
    "[b]\n.#.\n...\n.#.\n"  # no door above or below
    "[c]\n...\n#.#\n...\n"  # no door left or right
    "[d]\n..\n..\n",  # another size
    "fuzz.rooms",
)
WORLD_ALPHABET = st.sampled_from(["a", "b", "c", "d", "e", "-", " ", "  ", "\n", ";", "\t", "ab", "--"])


def _world_or_error(text: str) -> World | None:
    try:
        return parse_world(text, ROOMS, "f.world")
    except LayoutError as e:
        assert str(e).startswith("f.world") and "\n" not in str(e)
        return None


@FUZZ
@given(st.lists(WORLD_ALPHABET, max_size=40).map("".join))
def test_world_random_text_parses_or_raises_layout_error(text):
    world = _world_or_error(text)
    if world is not None:  # what parses prints and re-parses to itself
        assert parse_world(world.to_text(), ROOMS, "again.world") == world


@FUZZ
@given(st.text(max_size=200))
def test_world_any_unicode_text_parses_or_raises_layout_error(text):
    _world_or_error(text)


def _component(free: np.ndarray, start: tuple[int, int]) -> np.ndarray:
    keep = np.zeros_like(free)
    keep[start] = True
    todo = deque([start])
    while todo:
        r, c = todo.popleft()
        for nr, nc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
            if 0 <= nr < free.shape[0] and 0 <= nc < free.shape[1] and free[nr, nc] and not keep[nr, nc]:
                keep[nr, nc] = True
                todo.append((nr, nc))
    return keep


@st.composite
def valid_worlds(draw):
    """Rooms of one size whose middle edge cells are free (a door on every side), on a random grid of slots."""
    h, w = draw(st.integers(1, 6)), draw(st.integers(1, 6))
    names = draw(st.lists(st.text("abcdefghijklmnopqrstuvwxyz0123456789_.#;[", min_size=1, max_size=5)
                          .filter(lambda s: s != "-" and not s.startswith((";", "["))),
                          min_size=1, max_size=4, unique=True))
    rooms = {}
    for name in names:
        free = np.array(draw(st.lists(st.booleans(), min_size=h * w, max_size=h * w)), dtype=bool).reshape(h, w)
        free[h // 2, :] = True  # the middle row and column join the four doors
        free[:, w // 2] = True
        rooms[name] = Room(name, _component(free, (h // 2, w // 2)))
    rows, cols = draw(st.integers(1, 4)), draw(st.integers(1, 4))
    slots = draw(st.lists(st.lists(st.sampled_from([*names, None]), min_size=cols, max_size=cols),
                          min_size=rows, max_size=rows).filter(lambda s: any(x for row in s for x in row)))
    return rooms, tuple(tuple(row) for row in slots)


@FUZZ
@given(valid_worlds())
def test_valid_world_printed_and_reparsed_is_identical(item):
    rooms, slots = item
    used = {n: rooms[n] for n in dict.fromkeys(n for row in slots for n in row if n is not None)}
    world = World(slots, used)
    again_rooms = parse_rooms(rooms_to_text(rooms), "rt.rooms")
    again = parse_world(world.to_text(), again_rooms, "rt.world")
    assert again.slots == world.slots
    assert list(again.rooms) == list(world.rooms)
    assert all(again.rooms[n] == world.rooms[n] for n in world.rooms)


# --- config: TOML files and --set strings ---------------------------------------------------------------------

KNOWN = [(section, key, typ) for section, cls in SECTIONS.items() for key, typ in field_types(cls).items()]
KEY_NAMES = st.sampled_from([k for _, k, _ in KNOWN] + ["bogus", "d ", "lr.x", "", "Model"])
SECTION_NAMES = st.sampled_from([*SECTIONS, "optim", "train.sub", "", "MODEL"])
TOML_VALUES = st.one_of(
    st.integers(-(2**70), 2**70).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["true", "false", '"basis"', '"rnn"', '"seen"', '"current"', "'x'", "[1, 2]", "{a = 1}",
                     "1979-05-27", "0x10", "1_000", "+inf", "-nan", '"""a\nb"""', "", "=", "[", '"']),
    st.text(max_size=12),
)


def _config_or_error(load, source: str) -> Config | None:
    try:
        return load()
    except ConfigError as e:  # one line, naming the file or --set
        assert str(e).startswith(source) and "\n" not in str(e), str(e)
        return None


@FUZZ
@given(st.lists(st.sampled_from([*"[]=.\"' \n#0123456789-+_eafnlsrtu", "model", "train", "lr", "d", "inf", "nan"]),
                max_size=60).map("".join))
def test_toml_random_text_loads_or_raises_config_error(scratch, text):
    path = scratch / "c.toml"
    path.write_text(text, encoding="utf-8")
    cfg = _config_or_error(lambda: load_toml(path, preset("paper")), str(path))
    if cfg is not None:
        assert load_toml(path, preset("paper")) == cfg


@FUZZ
@given(st.lists(st.tuples(SECTION_NAMES, st.lists(st.tuples(KEY_NAMES, TOML_VALUES), max_size=4)), max_size=3))
def test_toml_random_sections_keys_values_load_or_raise_config_error(scratch, sections):
    """Known and unknown sections and keys with values of every TOML type, in range or not."""
    text = "".join(f"[{s}]\n" + "".join(f"{k} = {v}\n" for k, v in items) for s, items in sections)
    path = scratch / "s.toml"
    path.write_text(text, encoding="utf-8")
    cfg = _config_or_error(lambda: load_toml(path, preset("debug")), str(path))
    if cfg is not None:  # whatever loads is a valid config: every value passes the checks again
        assert Config(**{s: type(getattr(cfg, s))(**vars(getattr(cfg, s))) for s in SECTIONS}) == cfg


SET_ITEMS = st.one_of(
    st.text(max_size=40),
    st.tuples(st.one_of(SECTION_NAMES, st.text(max_size=6)), st.sampled_from([".", "", ".."]),
              st.one_of(KEY_NAMES, st.text(max_size=6)), st.sampled_from(["=", "", "==", " = "]),
              st.one_of(TOML_VALUES, st.text(max_size=10))).map("".join),
)


@FUZZ
@given(st.lists(SET_ITEMS, max_size=3))
def test_set_random_strings_parse_or_raise_config_error(items):
    _config_or_error(lambda: parse_set(items, preset("paper")), "--set")


@FUZZ
@given(st.sampled_from(KNOWN), st.one_of(TOML_VALUES, st.text(max_size=20)))
def test_set_known_key_any_value_sets_exactly_it_or_raises_config_error(known, raw):
    section, key, typ = known
    cfg = _config_or_error(lambda: parse_set([f"{section}.{key}={raw}"], preset("paper")), "--set")
    if cfg is None:
        return
    value = getattr(getattr(cfg, section), key)
    assert isinstance(value, typ)
    if typ is float:
        assert math.isfinite(value)
    others = [(s, f.name) for s in SECTIONS for f in fields(SECTIONS[s]) if (s, f.name) != (section, key)]
    assert all(getattr(getattr(cfg, s), k) == getattr(getattr(preset("paper"), s), k) for s, k in others)


CHOICES = ["basis", "rnn", "current", "seen", "auto", "torch", "fp32", "bf16", "analytic",
           "autograd"]  # the values of the str fields (each field refuses the others)
VALUES = {int: st.integers(0, 2**40), bool: st.booleans(), str: st.sampled_from(CHOICES),
          float: st.one_of(st.floats(0, 1), st.floats(1e-30, 1e30), st.just(0.0))}


@st.composite
def valid_configs(draw):
    """Every field of every section drawn at random by type; a value the section refuses keeps the default."""
    sections = {}
    for name, cls in SECTIONS.items():
        section = cls()
        for key, typ in field_types(cls).items():
            try:
                section = replace(section, **{key: draw(VALUES[typ])})
            except ConfigError:
                pass
        sections[name] = section
    return Config(**sections)


@FUZZ
@given(valid_configs())
def test_valid_config_printed_and_reloaded_is_identical(scratch, cfg):
    path = scratch / "rt.toml"
    path.write_text(to_toml(cfg), encoding="utf-8")
    assert load_toml(path) == cfg

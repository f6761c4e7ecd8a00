"""Rooms and world files (src/apclab/envs/layouts.py): one clear error per fault, round trips, built-ins."""

from __future__ import annotations

import re
from collections import deque

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from apclab.envs.layouts import (
    HALLWAYS,
    INFERENCE_ROOMS,
    SMALL_ROOMS,
    Door,
    LayoutError,
    Room,
    load_rooms,
    load_world,
    parse_rooms,
    parse_world,
    rooms_to_text,
    select_rooms,
)
from apclab.errors import ApclabError


def bad_rooms(text: str, source: str = "x.rooms") -> str:
    with pytest.raises(LayoutError) as e:
        parse_rooms(text, source)
    return str(e.value)


# --- rooms files: each fault its own message, naming source and line -------------------------------------------


def test_unknown_character_names_line_char_and_room():
    msg = bad_rooms("; header comment\n[a]\n..\n.x\n")
    assert msg == "x.rooms:4: unknown character 'x' in room [a] (use '.' free, '#' wall)"


def test_ragged_rows_message_exact():
    text = "; c\n\n[a]\n.....\n.....\n\n.....\n......\n"
    assert bad_rooms(text) == "x.rooms:8: row has 6 cells, expected 5"


def test_ragged_rows_line_seven():
    # The brief's example: x.rooms:7: row has 6 cells, expected 5
    text = "[kitchen]\n.....\n.....\n.....\n.....\n.....\n......\n"
    assert bad_rooms(text) == "x.rooms:7: row has 6 cells, expected 5"


def test_shorter_row_is_ragged_too():
    assert bad_rooms("[a]\n...\n..\n") == "x.rooms:3: row has 2 cells, expected 3"


def test_no_free_cell_names_header_line():
    assert bad_rooms("[ok]\n.\n\n[a]\n##\n##\n") == "x.rooms:4: room [a] has no free cell"


def test_disconnected_free_cells():
    assert bad_rooms("\n[a]\n.#.\n") == "x.rooms:2: room [a] has free cells that are not 4-connected"


def test_diagonal_only_is_disconnected():
    assert bad_rooms("[d]\n.#\n#.\n") == "x.rooms:1: room [d] has free cells that are not 4-connected"


def test_duplicate_room_name():
    assert bad_rooms("[a]\n.\n;x\n[a]\n.\n") == "x.rooms:4: duplicate room name [a]"


def test_row_before_any_header():
    assert bad_rooms("; c\n\n..\n[a]\n.\n") == "x.rooms:3: row before any [name] header"


@pytest.mark.parametrize(
    "header, expected",
    [
        ("[a", "x.rooms:2: bad room header '[a', expected [name]"),
        ("[]", "x.rooms:2: bad room header '[]', expected [name]"),
        ("[a]b", "x.rooms:2: bad room header '[a]b', expected [name]"),
        ("[a b]", "x.rooms:2: bad room name 'a b' (no spaces, not '-')"),
        ("[ ]", "x.rooms:2: bad room name '' (no spaces, not '-')"),
        ("[-]", "x.rooms:2: bad room name '-' (no spaces, not '-')"),
    ],
)
def test_bad_header(header, expected):
    assert bad_rooms(f";\n{header}\n..\n") == expected


def test_header_without_rows():
    assert bad_rooms("[a]\n\n[b]\n.\n") == "x.rooms:1: room [a] has no rows"
    assert bad_rooms("[b]\n.\n[a]\n") == "x.rooms:3: room [a] has no rows"


@pytest.mark.parametrize("text", ["", "\n\n", "; only a comment\n\n;another\n", "   \n\t\n"])
def test_empty_file_has_no_rooms(text):
    assert bad_rooms(text) == "x.rooms: no rooms in file"


def test_layout_error_is_an_apclab_error():
    assert issubclass(LayoutError, ApclabError)


def test_comments_and_blank_lines_ignored():
    text = "; top\n\n[a]\n; inside a room\n..\n\n#.\n   \n;\n[b]\n.\n"
    rooms = parse_rooms(text)
    assert list(rooms) == ["a", "b"]
    np.testing.assert_array_equal(rooms["a"].free, [[True, True], [False, True]])
    np.testing.assert_array_equal(rooms["b"].free, [[True]])
    assert rooms["a"].shape == (2, 2)


def test_surrounding_whitespace_is_stripped():
    rooms = parse_rooms("  [ a ]  \n  .#  \n\t..\n")
    assert list(rooms) == ["a"]
    np.testing.assert_array_equal(rooms["a"].free, [[True, False], [True, True]])


def test_rooms_keep_file_order_and_to_text():
    rooms = parse_rooms("[z]\n.\n[a]\n.#\n..\n")
    assert list(rooms) == ["z", "a"]
    assert rooms["a"].to_text() == "[a]\n.#\n..\n"
    assert rooms_to_text(rooms) == "[z]\n.\n\n[a]\n.#\n..\n"


def test_round_trip_text():
    text = "; two\n[kitchen]\n.....\n.#.#.\n.....\n##...\n.....\n\n[hall-v]\n#...#\n#...#\n#...#\n#...#\n#...#\n"
    rooms = parse_rooms(text)
    again = parse_rooms(rooms_to_text(rooms))
    assert again == rooms
    assert list(again) == list(rooms)
    assert rooms_to_text(again) == rooms_to_text(rooms)


def test_design_example_hallway_is_disconnected():
    # a hallway [hall-v] of .#.#. in every row has three separate free columns: rejected.
    msg = bad_rooms("[hall-v]\n.#.#.\n.#.#.\n.#.#.\n.#.#.\n.#.#.\n")
    assert msg == "x.rooms:1: room [hall-v] has free cells that are not 4-connected"


def test_builtin_rooms_round_trip():
    rooms = load_rooms()
    assert parse_rooms(rooms_to_text(rooms)) == rooms


def test_room_equality_uses_name_and_cells():
    a = Room("a", np.array([[True, False]]))
    assert a == Room("a", np.array([[True, False]]))
    assert a != Room("b", np.array([[True, False]]))
    assert a != Room("a", np.array([[True, True]]))
    assert hash(a) == hash(Room("a", np.array([[True, False]])))


# --- built-ins ------------------------------------------------------------------------------------------------


def test_builtin_rooms_load():
    rooms = load_rooms()
    for name in ("kitchen", "bedroom", "bathroom", "study", "hall", "hall-v", "hall-h", "ring", "cross"):
        assert name in rooms
    assert set(INFERENCE_ROOMS) | set(HALLWAYS) | set(SMALL_ROOMS) <= set(rooms)
    for name in INFERENCE_ROOMS + HALLWAYS:
        assert rooms[name].shape == (5, 5)
    for name in SMALL_ROOMS:
        assert rooms[name].shape == (3, 3)
    np.testing.assert_array_equal(rooms["ring"].free, [[1, 1, 1], [1, 0, 1], [1, 1, 1]])
    np.testing.assert_array_equal(rooms["cross"].free, [[0, 1, 0], [1, 1, 1], [0, 1, 0]])
    np.testing.assert_array_equal(rooms["hall-v"].free, np.tile([0, 1, 1, 1, 0], (5, 1)).astype(bool))
    # five inference rooms are pairwise different
    grids = {rooms[n].free.tobytes() for n in INFERENCE_ROOMS}
    assert len(grids) == 5


def test_builtin_world_loads():
    rooms = load_rooms()
    world = load_world(None, rooms)
    assert world.grid_shape == (3, 3)
    assert world.room_shape == (3, 3)
    assert world.slots == (
        ("ring", "cross", "ring"),
        ("cross", "ring", "cross"),
        ("ring", "cross", "ring"),
    )
    assert list(world.rooms) == ["ring", "cross"]
    assert world.to_text() == "ring cross ring\ncross ring cross\nring cross ring\n"


def test_load_rooms_from_file_and_missing_file(tmp_path):
    p = tmp_path / "my.rooms"
    p.write_text("[a]\n..\n", encoding="utf-8")
    assert list(load_rooms(p)) == ["a"]
    with pytest.raises(ApclabError, match=re.escape(f"{tmp_path / 'nope.rooms'}: no such file")):
        load_rooms(tmp_path / "nope.rooms")
    bad = tmp_path / "bad.rooms"
    bad.write_text("[a]\n..\n.,\n", encoding="utf-8")
    with pytest.raises(LayoutError, match=re.escape(f"{bad}:3: unknown character ','")):
        load_rooms(bad)


def test_load_rooms_not_utf8(tmp_path):
    p = tmp_path / "latin.rooms"
    p.write_bytes(b"[caf\xe9]\n..\n")
    with pytest.raises(LayoutError, match=re.escape(f"{p}: not UTF-8 text")):
        load_rooms(p)


def test_select_rooms():
    rooms = parse_rooms("[a]\n.\n[b]\n.\n[c]\n.\n")
    assert [r.name for r in select_rooms(rooms, ["c", "a"], "f")] == ["c", "a"]
    assert [r.name for r in select_rooms(rooms, None, "f")] == ["a", "b", "c"]
    with pytest.raises(ApclabError, match=re.escape("f: no room named 'zz' (has: a, b, c)")):
        select_rooms(rooms, ["a", "zz"], "f")


# --- world files ----------------------------------------------------------------------------------------------

ROOMS = parse_rooms(
    "[a]\n...\n...\n...\n"
    "[b]\n...\n...\n...\n"
    "[w]\n...\n#.#\n...\n"  # middle row blocked at both ends: no left/right door
    "[t]\n...\n...\n.#.\n"  # bottom middle blocked: no door below
    "[big]\n....\n....\n",
    "r.rooms",
)


def bad_world(text: str) -> str:
    with pytest.raises(LayoutError) as e:
        parse_world(text, ROOMS, "x.world")
    return str(e.value)


def test_unknown_room_in_world():
    assert bad_world("a b\n\nzz a\n") == "x.world:3: unknown room 'zz' (rooms file has: a, b, w, t, big)"


def test_rooms_of_different_sizes_share_a_frame_and_line_up_at_the_top():
    world = parse_world("a big\n", ROOMS)
    assert world.room_shape == (3, 4)  # the frame: the largest height and width
    assert world.door_list == (Door(0, 0, "right", 1),)  # the middle of the 2 rows a and big share
    assert world.door_cells(world.door_list[0]) == ((0, 0, 1, 2), (0, 1, 1, 0))


def test_no_door_horizontal():
    msg = bad_world("a b\n- -\nb w\n")
    assert msg == (
        "x.world:3: no door possible between 'b' and 'w': the middle cells of their shared edge (row 1) "
        "must both be free"
    )


def test_no_door_horizontal_left_side():
    msg = bad_world("w a\n")
    assert msg.startswith("x.world:1: no door possible between 'w' and 'a'")


def test_no_door_vertical_names_line_of_lower_room():
    msg = bad_world("a -\n\nt -\na -\n")
    assert msg == (
        "x.world:4: no door possible between 't' and 'a': the middle cells of their shared edge (column 1) "
        "must both be free"
    )


def test_no_door_vertical_upper_side_blocked():
    # t's bottom middle is a wall; t below a is fine (a's bottom and t's top are free)
    parse_world("a\nt\n", ROOMS)
    msg = bad_world("t\nb\n")
    assert msg.startswith("x.world:2: no door possible between 't' and 'b'")


def test_empty_slots_break_adjacency():
    # w has no side doors, but with an empty slot between them there is no shared edge
    world = parse_world("w - a\n", ROOMS)
    assert world.slots == (("w", None, "a"),)
    assert list(world.rooms) == ["w", "a"]


def test_world_ragged_slot_rows():
    assert bad_world("a b\n; comment\na\n") == "x.world:3: row has 1 slots, expected 2"


def test_world_only_empty_slots():
    assert bad_world("- -\n- -\n") == "x.world: world has no room, only empty slots"


def test_world_no_rows():
    assert bad_world("; nothing\n\n") == "x.world: no rows in world file"


def test_world_parses_and_round_trips():
    world = parse_world("; c\na  b -\n\n-  a b\n", ROOMS)
    assert world.slots == (("a", "b", None), (None, "a", "b"))
    assert world.grid_shape == (2, 3)
    assert world.room_shape == (3, 3)
    assert list(world.rooms) == ["a", "b"]
    assert parse_world(world.to_text(), ROOMS) == world


# --- doors anywhere: the [doors] section -----------------------------------------------------------------------

def test_doors_section_puts_doors_off_the_middle_and_round_trips():
    text = "a b\nb a\n[doors]\n0 0 right 0 2   ; two doors on one edge\n0 0 down 0\n1 0 right 1\n"
    world = parse_world(text, ROOMS, "x.world")
    assert world.doors == (Door(0, 0, "right", 0), Door(0, 0, "right", 2), Door(0, 0, "down", 0),
                           Door(1, 0, "right", 1))
    again = parse_world(world.to_text(), ROOMS)
    assert again == world
    assert "[doors]" in world.to_text()


def test_world_without_doors_section_writes_the_old_format():
    world = parse_world("a b\n", ROOMS)
    assert world.doors == () and world.to_text() == "a b\n"
    listed = parse_world("a b\n[doors]\n0 0 right 1\n", ROOMS)
    assert listed.to_text() == "a b\n"  # the middle door listed is the old convention: the same world


def test_doors_section_errors_each_name_the_line():
    assert bad_world("a b\n[doors]\n0 0 left 1\n") == "x.world:3: door side 'left' unknown (choose from right, down)"
    assert bad_world("a b\n[doors]\n0 0 right\n") == (
        "x.world:3: door line '0 0 right': expected ROW COL right|down AT [AT ...]")
    assert bad_world("a b\n[doors]\n0 x right 1\n") == (
        "x.world:3: door line '0 x right 1': ROW, COL and AT must be whole numbers")
    assert bad_world("a b\n[doors]\n1 0 right 1\n") == "x.world:3: no room at slot (1, 0)"
    assert bad_world("a b\n[doors]\n0 1 right 1\n") == "x.world:3: room 'b' at (0, 1) has no neighbour right"
    assert bad_world("a b\n[doors]\n0 0 right 3\n") == (
        "x.world:3: door at 3 is off the shared edge of 3 cells (0..2)")
    assert bad_world("a w\n[doors]\n0 0 right 1\n") == (
        "x.world:3: no door possible at 1 between 'a' and 'w': cell (1, 2) of the one and (1, 0) of the other "
        "must both be free")
    assert bad_world("a b\n[doors]\n0 0 right 1 1\n") == "x.world:3: door 0 0 right 1 listed twice"
    assert bad_world("a b\n[doors]\n; none\n") == "x.world:2: [doors] lists no door"
    assert bad_world("a b\na b\n[doors]\n0 0 right 0\n0 0 down 0\n") == (
        "x.world:3: room 'b' at (1, 1) is not reachable through the doors from 'a' at (0, 0)")


# --- properties -----------------------------------------------------------------------------------------------

TEXT_ALPHABET = ".#[]; \nabcXY-"


@settings(max_examples=2000, deadline=None)
@given(st.text(alphabet=TEXT_ALPHABET, max_size=80))
def test_random_text_parses_or_raises_layout_error(text):
    try:
        rooms = parse_rooms(text, "h.rooms")
    except LayoutError as e:
        assert str(e).startswith("h.rooms")
        return
    assert rooms
    for name, room in rooms.items():
        assert room.name == name
        assert room.free.dtype == bool and room.free.any()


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
def connected_grids(draw):
    h = draw(st.integers(1, 8))
    w = draw(st.integers(1, 8))
    cells = draw(st.lists(st.booleans(), min_size=h * w, max_size=h * w))
    free = np.array(cells, dtype=bool).reshape(h, w)
    start = (draw(st.integers(0, h - 1)), draw(st.integers(0, w - 1)))
    free[start] = True
    return _component(free, start)


NAMES = st.text(alphabet="abcdefghijklmnopqrstuvwxyzABC0123456789-_.#;", min_size=1, max_size=8).filter(
    lambda s: s != "-"
)


@settings(max_examples=2000, deadline=None)
@given(st.lists(st.tuples(NAMES, connected_grids()), min_size=1, max_size=3, unique_by=lambda t: t[0]))
def test_valid_random_rooms_round_trip(items):
    rooms = {name: Room(name, free) for name, free in items}
    again = parse_rooms(rooms_to_text(rooms), "rt.rooms")
    assert list(again) == list(rooms)
    for name in rooms:
        assert again[name] == rooms[name]
        assert again[name].free.shape == rooms[name].free.shape

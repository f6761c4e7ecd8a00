"""Home files (envs/homes.py): the built-in and example homes parse; each kind of fault gets its own one-line
message naming the file, line and field; `apclab collect --home` on a bad file exits 2 and writes nothing."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from apclab.envs.homes import HomeError, load_home, parse_home, texture_names

ROOT = Path(__file__).parents[1]

TWO_ROOMS = """\
[[room]]
name = "a"
x = [0.0, 4.0]
z = [0.0, 3.0]
wall = "brick_wall"
floor = "wood"
ceiling = "white"

[[room]]
name = "b"
x = [4.0, 7.0]
z = [0.0, 5.0]
wall = "marble"
floor = "grass"
ceiling = "white"

[[door]]
between = ["a", "b"]
"""


def test_builtin_home_has_five_distinct_rooms():
    home = load_home()
    assert home.room_names == ["kitchen", "living", "bedroom", "bathroom", "study"]
    looks = {(r.wall, r.floor) for r in home.rooms}
    assert len(looks) == 5  # every room its own wall and floor
    assert len({r.area for r in home.rooms}) >= 4  # and sizes differ
    assert len(home.doors) == 5


def test_example_flat_parses_with_other_rooms():
    home = load_home(ROOT / "examples" / "flat.home.toml")
    assert home.room_names == ["corridor", "lounge", "garden", "lab", "pantry"]
    assert not {(r.wall, r.floor) for r in home.rooms} & {(r.wall, r.floor) for r in load_home().rooms}


def test_example_cottage_has_no_two_rooms_alike():
    home = load_home(ROOT / "examples" / "cottage.home.toml")
    assert home.room_names == ["hall", "den", "pool", "greenhouse"]
    assert len({r.wall for r in home.rooms}) == 4 and len(home.doors) == 5


@pytest.mark.parametrize("path", sorted((ROOT / "examples").glob("*.home.toml")), ids=lambda p: p.name)
def test_every_example_home_parses_and_each_room_is_reachable(path):
    home = load_home(path)
    reached, frontier = {0}, [0]
    while frontier:
        r = frontier.pop()
        for d in home.doors:
            for a, b in ((d.a, d.b), (d.b, d.a)):
                if a == r and b not in reached:
                    reached.add(b)
                    frontier.append(b)
    assert reached == set(range(len(home.rooms)))
    for d in home.doors:  # each door's middle lies on the wall of the two rooms it joins
        mid = (d.wall, (d.lo + d.hi) / 2) if d.axis == "x" else ((d.lo + d.hi) / 2, d.wall)
        assert home.rooms[d.a].contains(*mid) and home.rooms[d.b].contains(*mid)


def test_example_townhouse_has_two_look_alike_pairs_of_other_sizes():
    home = load_home(ROOT / "examples" / "townhouse.home.toml")
    rooms = {r.name: r for r in home.rooms}
    for a, b in (("hall", "closet"), ("galley", "parlour")):
        assert (rooms[a].wall, rooms[a].ceiling) == (rooms[b].wall, rooms[b].ceiling)
        assert rooms[a].area > 1.2 * rooms[b].area


def test_example_annex_pairs_share_no_texture_and_have_about_the_same_size():
    home = load_home(ROOT / "examples" / "annex.home.toml")
    rooms = {r.name: r for r in home.rooms}
    for a, b in (("office", "server"), ("salon", "porch")):
        assert rooms[a].wall != rooms[b].wall and rooms[a].floor != rooms[b].floor
        assert rooms[a].area == rooms[b].area


def test_door_geometry_and_room_lookup():
    home = parse_home(TWO_ROOMS, "t.toml")
    (door,) = home.doors
    # shared wall x = 4 over z in [0, 3]; the default door is centred there and 1.2 m wide
    assert (door.axis, door.wall) == ("x", 4.0)
    assert door.lo == pytest.approx(0.9) and door.hi == pytest.approx(2.1)
    assert home.room_at(1.0, 1.0) == 0 and home.room_at(5.0, 4.0) == 1 and home.room_at(1.0, 4.0) == -1


def test_json_home_equals_toml_home(tmp_path):
    import tomllib

    path = tmp_path / "two.home.json"
    path.write_text(json.dumps(tomllib.loads(TWO_ROOMS)))
    a, b = load_home(path), parse_home(TWO_ROOMS, "t.toml")
    assert (a.rooms, a.doors) == (b.rooms, b.doors)


def _with(old: str, new: str) -> str:
    assert old in TWO_ROOMS
    return TWO_ROOMS.replace(old, new, 1)


@pytest.mark.parametrize("text,message", [
    (_with('wall = "marble"', 'wall = "lava2"'), "bad.toml:13: room[1] (b).wall: unknown texture 'lava2'"),
    (_with('x = [4.0, 7.0]', 'x = [3.0, 7.0]'), "bad.toml:9: room[1] (b): overlaps room 'a'"),
    (_with('x = [4.0, 7.0]', 'x = [5.0, 8.0]'), "bad.toml:18: door[0].between: rooms 'a' and 'b' share no wall"),
    (_with('z = [0.0, 3.0]', 'z = [0.0, 1.0]'), "bad.toml:4: room[0] (a).z: [0.0, 1.0] is 1 m wide"),
    (_with('z = [0.0, 3.0]', 'z = "wide"'), "bad.toml:4: room[0] (a).z: expected [min, max] in metres"),
    (_with('z = [0.0, 3.0]', 'z = [0.0, inf]'), "bad.toml:4: room[0] (a).z: expected finite metres within"),
    (_with('z = [0.0, 3.0]', 'z = [0.0, 1e300]'), "bad.toml:4: room[0] (a).z: expected finite metres within"),
    (_with('wall = "marble"', 'wall = ["marble"]'), "bad.toml:13: room[1] (b).wall: unknown texture ['marble']"),
    (_with('between = ["a", "b"]', 'between = ["a", "b"]\nat = nan'),
     "bad.toml:19: door[0].at: expected a finite number, got nan"),
    (_with('between = ["a", "b"]', 'between = ["a", "c"]'), "door[0].between: no room named 'c'"),
    (_with('between = ["a", "b"]', 'between = ["a", "b"]\nwidth = 5.0'),
     "bad.toml:19: door[0].width: the door spans [-1, 4] but the shared wall spans only [0, 3]"),
    (_with('between = ["a", "b"]', 'between = ["a", "b"]\nwidth = 0.5'), "door[0].width: expected a number >= 0.9"),
    (_with('ceiling = "white"', 'ceiling = "white"\ncolour = 3'), "bad.toml:8: room[0] (a).colour: unknown key"),
    (_with('name = "b"', 'name = "a"'), "bad.toml:10: room[1] (a).name: room name 'a' used twice"),
    (_with('floor = "wood"\n', ''), "bad.toml:1: room[0] (a): missing key 'floor'"),
    (TWO_ROOMS.split("[[door]]")[0], "bad.toml: rooms b cannot be reached from 'a' through doors"),
    (TWO_ROOMS.split("[[room]]\nname = \"b\"")[0], "bad.toml: a home needs at least 2 rooms"),
    ("[[room]\nname = 1", "bad.toml: not valid TOML"),
    ("title = 'x'\n" + TWO_ROOMS, "bad.toml: unknown key 'title'"),
])
def test_bad_home_files_refused_by_name_and_line(text, message):
    with pytest.raises(HomeError) as err:
        parse_home(text, "bad.toml")
    assert message in str(err.value), str(err.value)
    assert "\n" not in str(err.value)


def test_bad_json_names_its_line(tmp_path):
    path = tmp_path / "bad.home.json"
    path.write_text('{"room": [\n{"name": "a",}\n]}')
    with pytest.raises(HomeError, match=r"bad.home.json:2: not valid JSON"):
        load_home(path)


def test_textures_come_from_the_miniworld_package():
    names = texture_names()
    assert {"brick_wall", "wood", "marble", "grass"} <= set(names)
    assert "floor_tiles_white" not in names  # shipped without a `_1` variant: not loadable by name


def test_collect_with_a_bad_home_exits_2_with_one_line_and_writes_nothing(tmp_path):
    bad = tmp_path / "bad.home.toml"
    bad.write_text(_with('wall = "marble"', 'wall = "lava2"'))
    out = tmp_path / "d.frames"
    r = subprocess.run([sys.executable, "-m", "apclab", "collect", "--home", str(bad), "--episodes", "2",
                        "--length", "2", "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert lines == [f"apclab: error: {bad}:13: room[1] (b).wall: unknown texture 'lava2' (known: "
                     + ", ".join(texture_names()) + ")"]
    assert list(tmp_path.iterdir()) == [bad]  # no dataset, no temporary directory

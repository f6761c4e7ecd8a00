"""Every kind of bad input each command can get, with its exact message: the rows of docs/errors.md.

Each row runs the CLI in-process in a fresh working directory (so paths in messages are relative) and checks
the contract docs/errors.md states: exit status 2, one line `apclab: error: MESSAGE` on stderr naming the file,
line, flag or field at fault, no traceback, nothing on stdout, and the working directory unchanged afterwards: no
output file left behind, not even a half-written one, and nothing of an existing run touched.

A message ending in `...` is matched up to there (the rest is another library's wording: a TOML position, a
safetensors header error). `{cwd}` stands for the working directory; `{sections}`, `{train keys}`,
`{inference keys}`, `{experiments}`, `{commands}` for lists that grow with apclab (PLACEHOLDERS).
`python tests/test_errors.py --write` puts the table into docs/errors.md; `test_docs_table_lists_every_row`
keeps the page and these rows in sync.
"""

from __future__ import annotations

import functools
import hashlib
import json
import shlex
import shutil
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import torch

import apclab
from apclab import collect, data
from apclab.cli import build_parser, main
from apclab.config import SECTIONS, InferenceConfig, TrainConfig, field_types
from apclab.envs.layouts import load_rooms, select_rooms
from apclab.experiments import EXPERIMENTS
from conftest import TinyRun

ROOT = Path(__file__).parents[1]
DOCS = ROOT / "docs" / "errors.md"
READ_ONLY = Path("/sys")  # not writable even by root (the tests here run as root, which passes every chmod)


@dataclass(frozen=True)
class Row:
    command: str
    input: str  # the kind of bad input: the table's second column
    args: str  # the command line after `apclab`
    message: str  # what follows `apclab: error: `
    files: dict[str, str | bytes] = field(default_factory=dict)  # written into the working directory first
    setup: Callable[[Path, TinyRun], None] | None = None  # more set-up: datasets, a copy of the tiny run
    skip: Callable[[], str | None] = lambda: None  # a reason this machine cannot show the fault, or None


# --- set-up helpers -------------------------------------------------------------------------------------------

RUN_SET = "--preset debug --set train.episodes=64 --set train.checkpoint_every=1"  # the trained run's config
CKPT = "run/checkpoints/step-00000002"
CKPT1 = "run/checkpoints/step-00000001"


def _arrays(tiny: TinyRun) -> dict[str, np.ndarray]:
    ds = data.load(tiny.data)
    return {"obs": ds.obs[:10, :5], "actions": ds.actions[:10, :4], "labels": ds.labels[:10],
            "label_names": np.array(ds.label_names), "meta": np.array(json.dumps(ds.meta))}


def npz(name: str = "d.npz", drop: str = "", pickle: bool = False, **changes: Callable | np.ndarray):
    """A set-up writing a small dataset with arrays dropped or changed (a change is an array or f(arrays))."""

    def setup(cwd: Path, tiny: TinyRun) -> None:
        arrays = _arrays(tiny)
        for key, change in changes.items():
            arrays[key] = change(arrays) if callable(change) else change
        arrays.pop(drop, None)
        with open(cwd / name, "wb") as f:
            np.savez(f, allow_pickle=pickle, **arrays)

    return setup


def _edited(arrays: dict, key: str, index: tuple, value) -> np.ndarray:
    x = arrays[key].copy()
    x[index] = value
    return x


def _meta(**changes) -> Callable:
    return lambda a: np.array(json.dumps({**json.loads(str(a["meta"])), **changes}))


def trained_run(*edits: Callable[[Path], None]) -> Callable[[Path, TinyRun], None]:
    """A set-up copying the tiny trained run (`run/`, trained on `d.npz`; conftest.py) into the working
    directory, then editing it."""

    def setup(cwd: Path, tiny: TinyRun) -> None:
        shutil.copy(tiny.data, cwd / "d.npz")
        shutil.copytree(tiny.run, cwd / "run")
        for ckpt in (cwd / "run" / "checkpoints").iterdir():  # the run's dataset is the copy
            state = json.loads((ckpt / "state.json").read_text())
            state["dataset_path"] = str(cwd / "d.npz")
            (ckpt / "state.json").write_text(json.dumps(state))
        for edit in edits:
            edit(cwd)

    return setup


def other_dataset(cwd: Path) -> None:
    rooms = select_rooms(load_rooms(), ["kitchen", "hall"], "t")
    data.save(collect.rooms(rooms, 20, 3, seed=5), cwd / "other.npz")


def edit_state(**changes) -> Callable[[Path], None]:
    def edit(cwd: Path) -> None:
        path = cwd / CKPT / "state.json"
        state = json.loads(path.read_text())
        for key, value in changes.items():
            if key == "config":
                for section, values in value.items():
                    state["config"][section].update(values)
            elif value is None:
                del state[key]
            else:
                state[key] = value
        path.write_text(json.dumps(state))

    return edit


def write_in_ckpt(name: str, content: bytes | Callable[[bytes], bytes]) -> Callable[[Path], None]:
    def edit(cwd: Path) -> None:
        path = cwd / CKPT / name
        path.write_bytes(content(path.read_bytes()) if callable(content) else content)

    return edit


def set_state(key: str, value, ckpt: str = CKPT) -> Callable[[Path], None]:
    """Set (or, with ..., delete) one top-level field of a checkpoint's state.json, as it is."""
    def edit(cwd: Path) -> None:
        path = cwd / ckpt / "state.json"
        state = json.loads(path.read_text())
        state.pop(key) if value is ... else state.__setitem__(key, value)
        path.write_text(json.dumps(state))

    return edit


def edit_optimizer(change: Callable[[dict], dict], ckpt: str = CKPT) -> Callable[[Path], None]:
    """Rewrite a checkpoint's optimizer.safetensors as `change(its tensors)`."""
    def edit(cwd: Path) -> None:
        from safetensors.torch import load_file, save_file

        path = cwd / ckpt / "optimizer.safetensors"
        save_file(change(load_file(str(path))), str(path))

    return edit


def _moment_of_wrong_shape(t: dict) -> dict:
    key = sorted(k for k in t if k.endswith("/exp_avg"))[0]
    return {**t, key: torch.zeros(3)}


def _with_future(a: dict, steps: int = 3, action: int | None = None) -> dict:
    fo = a["obs"][:, :steps].copy()
    fa = a["actions"][:, :steps].copy() if action is None else np.full((len(fo), steps), action, dtype=np.int64)
    return {"future_obs": fo, "future_actions": fa}


def zip_member(name: str, content: bytes) -> Callable[[Path, TinyRun], None]:
    """A set-up writing the small dataset, then adding a zip member that is not a .npy array."""
    def setup(cwd: Path, tiny: TinyRun) -> None:
        import zipfile

        npz()(cwd, tiny)
        with zipfile.ZipFile(cwd / "d.npz", "a") as z:
            z.writestr(name, content)

    return setup


def only_oldest(cwd: Path) -> None:
    """Drop the run's newest checkpoint: the run then resumes (from CKPT1), and loads its optimizer state."""
    shutil.rmtree(cwd / CKPT)


def only_newest(cwd: Path) -> None:
    """Drop the run's older checkpoint: a damaged newest one then has no valid one to fall back to."""
    shutil.rmtree(cwd / "run" / "checkpoints" / "step-00000001")


def truncate(b: bytes) -> bytes:
    return b[: len(b) // 2]


def remove(*names: str) -> Callable[[Path], None]:
    def edit(cwd: Path) -> None:
        for name in names:
            p = cwd / name
            shutil.rmtree(p) if p.is_dir() else p.unlink()

    return edit


def replace_training_data(cwd: Path) -> None:
    other_dataset(cwd)
    shutil.copy(cwd / "other.npz", cwd / "d.npz")
    (cwd / "other.npz").unlink()


ROOMS_AB = "[a]\n...\n...\n...\n[b]\n...\n#..\n...\n"  # two 3x3 rooms; b has no door on its left
NOT_UTF8 = b"[a]\n..\n\xff\xfe\n"

# --- the rows -------------------------------------------------------------------------------------------------

C = "--episodes 5 --length 3 --out d.npz"
TRAIN = "train --data d.npz --preset debug --out run"
EVAL = "evaluate --run run --data d.npz"
BUILTIN_NAMES = "kitchen, bedroom, bathroom, study, hall, hall-v, hall-h, ring, cross"
# Lists that grow as apclab does: the table shows the placeholder, the test fills in today's list.
PLACEHOLDERS = {
    "{sections}": lambda: ", ".join(SECTIONS),
    "{train keys}": lambda: ", ".join(field_types(TrainConfig)),
    "{inference keys}": lambda: ", ".join(field_types(InferenceConfig)),
    "{experiments}": lambda: ", ".join(EXPERIMENTS),
    "{commands}": lambda: ", ".join(repr(c) for c in build_parser()._subparsers._group_actions[0].choices),  # noqa
}


def expected_message(row: Row, cwd: Path) -> str:
    message = row.message.replace("{cwd}", str(cwd))
    for name, value in PLACEHOLDERS.items():
        message = message.replace(name, value())
    return message

ROWS: list[Row] = [
    # collect: rooms files
    Row("collect", "rooms file does not exist", f"collect --rooms nope.rooms {C}", "nope.rooms: no such file"),
    Row("collect", "rooms file is a directory", f"collect --rooms rdir {C}",
        "rdir: is a directory, expected a text file", setup=lambda d, _: (d / "rdir").mkdir()),
    Row("collect", "rooms file not UTF-8", f"collect --rooms bad.rooms {C}",
        "bad.rooms: not UTF-8 text (invalid start byte at byte 7)", {"bad.rooms": NOT_UTF8}),
    Row("collect", "rooms file: a row before any [name]", f"collect --rooms bad.rooms {C}",
        "bad.rooms:2: row before any [name] header", {"bad.rooms": "; rooms\n...\n"}),
    Row("collect", "rooms file: bad header", f"collect --rooms bad.rooms {C}",
        "bad.rooms:1: bad room header '[a', expected [name]", {"bad.rooms": "[a\n...\n"}),
    Row("collect", "rooms file: room name with a space", f"collect --rooms bad.rooms {C}",
        "bad.rooms:1: bad room name 'a b' (no spaces, not '-')", {"bad.rooms": "[a b]\n...\n"}),
    Row("collect", "rooms file: room name `-`", f"collect --rooms bad.rooms {C}",
        "bad.rooms:1: bad room name '-' (no spaces, not '-')", {"bad.rooms": "[-]\n...\n"}),
    Row("collect", "rooms file: duplicate room name", f"collect --rooms bad.rooms {C}",
        "bad.rooms:3: duplicate room name [a]", {"bad.rooms": "[a]\n..\n[a]\n..\n"}),
    Row("collect", "rooms file: unknown character", f"collect --rooms bad.rooms {C}",
        "bad.rooms:3: unknown character '?' in room [a] (use '.' free, '#' wall)", {"bad.rooms": "[a]\n..\n.?\n"}),
    Row("collect", "rooms file: ragged row", f"collect --rooms bad.rooms {C}",
        "bad.rooms:4: row has 4 cells, expected 3", {"bad.rooms": "[a]\n...\n...\n....\n"}),
    Row("collect", "rooms file: room without rows", f"collect --rooms bad.rooms {C}",
        "bad.rooms:1: room [a] has no rows", {"bad.rooms": "[a]\n[b]\n..\n"}),
    Row("collect", "rooms file: room without a free cell", f"collect --rooms bad.rooms {C}",
        "bad.rooms:1: room [a] has no free cell", {"bad.rooms": "[a]\n##\n##\n"}),
    Row("collect", "rooms file: free cells not 4-connected", f"collect --rooms bad.rooms {C}",
        "bad.rooms:1: room [a] has free cells that are not 4-connected", {"bad.rooms": "[a]\n.#\n#.\n"}),
    Row("collect", "rooms file: no room at all", f"collect --rooms bad.rooms {C}",
        "bad.rooms: no rooms in file", {"bad.rooms": "; only a comment\n\n"}),
    Row("collect", "--room not in the rooms file", f"collect --rooms my.rooms --room a --room c {C}",
        "my.rooms: no room named 'c' (has: a, b)", {"my.rooms": ROOMS_AB}),
    Row("collect", "--seed negative", f"collect --seed -1 {C}", "--seed: must be in [0, 2^63 - 1], got -1"),
    Row("collect", "--out a directory name (ends in /)", "collect --episodes 5 --length 3 --out new/",
        "--out new/: is a directory, expected a file path"),
    Row("collect", "--room given twice", f"collect --rooms my.rooms --room a --room a {C}",
        "my.rooms: room 'a' is asked for twice; name each room once", {"my.rooms": ROOMS_AB}),
    Row("collect", "--room not a built-in room", f"collect --room garage {C}",
        f"<builtin rooms>: no room named 'garage' (has: {BUILTIN_NAMES})"),
    Row("collect", "rooms of different sizes", f"collect --rooms mixed.rooms {C}",
        "mixed.rooms: rooms collected together must have one size, got [a] 1x2, [b] 1x3; choose rooms of one "
        "size with --room", {"mixed.rooms": "[a]\n..\n[b]\n...\n"}),
    # collect: world files
    Row("collect", "world file does not exist", f"collect --world nope.world --rooms my.rooms {C}",
        "nope.world: no such file", {"my.rooms": ROOMS_AB}),
    Row("collect", "world file not UTF-8", f"collect --world bad.world --rooms my.rooms {C}",
        "bad.world: not UTF-8 text (invalid start byte at byte 7)", {"bad.world": NOT_UTF8, "my.rooms": ROOMS_AB}),
    Row("collect", "world file: unknown room", f"collect --world bad.world --rooms my.rooms {C}",
        "bad.world:2: unknown room 'c' (rooms file has: a, b)", {"bad.world": "; w\na c\n", "my.rooms": ROOMS_AB}),
    Row("collect", "world file: ragged row of slots", f"collect --world bad.world --rooms my.rooms {C}",
        "bad.world:2: row has 1 slots, expected 2", {"bad.world": "a -\na\n", "my.rooms": ROOMS_AB}),
    Row("collect", "world file: a door on a wall", f"collect --world bad.world --rooms my.rooms {C}",
        "bad.world:3: no door possible at 1 between 'a' and 'b': cell (1, 2) of the one and (1, 0) of the other "
        "must both be free", {"bad.world": "a b\n[doors]\n0 0 right 1\n", "my.rooms": ROOMS_AB}),
    Row("collect", "world file: a room the doors do not reach", f"collect --world bad.world --rooms my.rooms {C}",
        "bad.world:2: room 'a' at (0, 2) is not reachable through the doors from 'a' at (0, 0)",
        {"bad.world": "a b a\n[doors]\n0 0 right 0\n", "my.rooms": ROOMS_AB}),
    Row("collect", "world file: no door between side-by-side rooms",
        f"collect --world bad.world --rooms my.rooms {C}",
        "bad.world:1: no door possible between 'a' and 'b': the middle cells of their shared edge (row 1) must "
        "both be free", {"bad.world": "a b\n", "my.rooms": ROOMS_AB}),
    Row("collect", "world file: no door between stacked rooms", f"collect --world bad.world --rooms my.rooms {C}",
        "bad.world:2: no door possible between 'a' and 'c': the middle cells of their shared edge (column 1) must "
        "both be free", {"bad.world": "a\nc\n", "my.rooms": ROOMS_AB + "[c]\n.#.\n...\n...\n"}),
    Row("collect", "world file: only empty slots", f"collect --world bad.world --rooms my.rooms {C}",
        "bad.world: world has no room, only empty slots", {"bad.world": "- -\n", "my.rooms": ROOMS_AB}),
    Row("collect", "world file: no rows", f"collect --world bad.world --rooms my.rooms {C}",
        "bad.world: no rows in world file", {"bad.world": "; nothing\n", "my.rooms": ROOMS_AB}),
    Row("collect", "world file with a bad rooms file", f"collect --world w.world --rooms bad.rooms {C}",
        "bad.rooms:3: row has 1 cells, expected 2", {"w.world": "a\n", "bad.rooms": "[a]\n..\n.\n"}),
    # collect: Gymnasium envs
    Row("collect", "--gym-env: a module that does not import", f"collect --gym-env nosuchpkg:X-v0 {C}",
        "gym env nosuchpkg:X-v0: cannot import module 'nosuchpkg' (No module named 'nosuchpkg'...."),
    Row("collect", "--gym-env: the same env twice", f"collect --gym-env CartPole-v1 --gym-env CartPole-v1 {C}",
        "gym env CartPole-v1: given twice; each env id is one context, give it once"),
    Row("collect", "--episodes that would not fit in memory", "collect --episodes 1000000000000 --length 15 "
        "--out d.npz", "episodes 1000000000000 x length 15: about ..."),
    Row("collect", "--gym-env: unknown id", f"collect --gym-env Nope-v0 {C}",
        "gym env Nope-v0: Environment `Nope` doesn't exist...."),
    Row("collect", "--gym-env: actions not Discrete", f"collect --gym-env Pendulum-v1 {C}",
        "gym env Pendulum-v1: action space Box(-2.0, 2.0, (1,), float32) is not Discrete"),
    Row("collect", "--gym-env: observation not an array", f"collect --gym-env Blackjack-v1 {C}",
        "gym env Blackjack-v1: observation space Tuple(Discrete(32), Discrete(11), Discrete(2)) is not an "
        "array (Box); register the env wrapped in gymnasium.wrappers.FlattenObservation (one flat Box) and collect "
        "from that id"),
    Row("collect", "--gym-env: observation a Discrete state", f"collect --gym-env FrozenLake-v1 {C}",
        "gym env FrozenLake-v1: observation space Discrete(16) is not an array (Box); register the env wrapped in "
        "gymnasium.wrappers.FlattenObservation (a one-hot Box) and collect from that id"),
    Row("collect", "--gym-env: envs of different sizes", f"collect --gym-env CartPole-v1 --gym-env MountainCar-v0 {C}",
        "gym envs CartPole-v1, MountainCar-v0: disagree on observation size [2, 4] or number of actions [2, 3]; "
        "one dataset needs one of each"),
    Row("collect", "--gym-env: episodes end too early", "collect --gym-env CartPole-v1 --episodes 2 --length 200 "
        "--out d.npz", "gym env CartPole-v1: episodes end before 400 steps ..."),
    # collect: counts, options, output
    Row("collect", "--episodes 0", "collect --episodes 0 --length 3 --out d.npz", "--episodes: must be >= 1, got 0"),
    Row("collect", "--length 0 (tau < 1)", "collect --episodes 5 --length 0 --out d.npz",
        "--length: must be >= 1, got 0"),
    Row("collect", "--gym-env with --length 0 (tau < 1)", "collect --gym-env CartPole-v1 --episodes 5 --length 0 "
        "--out d.npz", "--length: must be >= 1, got 0"),
    Row("collect", "--episodes not an integer", "collect --episodes many --length 3 --out d.npz",
        "argument --episodes: invalid int value: 'many' (see apclab collect --help)"),
    Row("collect", "--patch even", f"collect --obs patch --patch 2 {C}", "--patch: must be odd and >= 1, got 2"),
    Row("collect", "--obs unknown", f"collect --obs pixels {C}",
        "argument --obs: invalid choice: 'pixels' (choose from 'position', 'patch', 'position+patch') (see apclab "
        "collect --help)"),
    Row("collect", "two sources (--world and --gym-env)", f"collect --world w.world --gym-env CartPole-v1 {C}",
        "collect: give one of --rooms/--room, --world, --gym-env, --random-rooms"),
    Row("collect", "--workers 0", "collect --episodes 5 --length 3 --workers 0 --out d.npz",
        "--workers: must be >= 1, got 0"),
    Row("collect", "--out missing", "collect --episodes 5 --length 3",
        "the following arguments are required: --out (see apclab collect --help)"),
    Row("collect", "--out in a directory that does not exist", "collect --episodes 5 --length 3 --out no/d.npz",
        "--out no/d.npz: directory no does not exist"),
    Row("collect", "--out is a directory", "collect --episodes 5 --length 3 --out sub",
        "--out sub: is a directory, expected a file path", setup=lambda d, _: (d / "sub").mkdir()),
    Row("collect", "--out not writable", f"collect --episodes 5 --length 3 --out {READ_ONLY}/d.npz",
        f"--out {READ_ONLY}/d.npz: directory {READ_ONLY} is not writable (..."),
    # collect and rooms: random rooms
    Row("collect", "--random-rooms with a rooms file", f"collect --random-rooms 5 --rooms my.rooms {C}",
        "collect: give one of --rooms/--room, --world, --gym-env, --random-rooms", {"my.rooms": ROOMS_AB}),
    Row("collect", "--random-rooms below 1", f"collect --random-rooms 0 {C}", "--random-rooms: must be >= 1, got 0"),
    Row("collect", "--room-side even", f"collect --random-rooms 5 --room-side 4 {C}",
        "--room-side: must be odd and >= 3 (doors sit at the edge middles), got 4"),
    Row("collect", "--room-seed negative", f"collect --random-rooms 5 --room-seed -1 {C}",
        "--room-seed: must be in [0, 2^63 - 1], got -1"),
    Row("collect", "--wall-share out of [0, 1)", f"collect --random-rooms 5 --wall-share 1.5 {C}",
        "--wall-share: must be in [0, 1), got 1.5"),
    Row("collect", "--turn-degrees without --home", "collect --episodes 2 --length 2 --turn-degrees 30 --out d.npz",
        "--turn-degrees: the turn step of the egocentric home; give it with --home"),
    Row("collect", "--turn-degrees beyond a half turn", "collect --home builtin --episodes 2 --length 2 "
        "--turn-degrees 270 --out d.frames", "--turn-degrees: must be a number of degrees in (0, 180], got 270.0"),
    Row("rooms", "--random: more distinct rooms than the side has", "rooms --random 17 --side 3 --out r.rooms",
        "--random 17: found only 16 distinct random rooms of side 3 at wall share 0.2 (20000 draws without a new "
        "one), fewer than the 17 asked for"),
    Row("rooms", "--side too large", "rooms --random 2 --side 100001 --out s.rooms",
        "--side: must be <= 255 (a room of side s has s^2 cells, each a value of every observation), got 100001"),
    Row("rooms", "--side below 3", "rooms --random 2 --side 1 --out r.rooms",
        "--side: must be odd and >= 3 (doors sit at the edge middles), got 1"),
    Row("rooms", "--out exists", "rooms --random 2 --out r.rooms",
        "--out r.rooms: already exists; pass --force to replace it", {"r.rooms": "[a]\n.\n"}),
    # train: datasets
    Row("train", "--data does not exist", TRAIN, "d.npz: no such file"),
    Row("train", "--data is a directory", TRAIN, "d.npz: is a directory, expected a .npz dataset file",
        setup=lambda d, _: (d / "d.npz").mkdir()),
    Row("train", "--data not a zip archive", TRAIN, "d.npz: not a readable .npz dataset (not a zip archive)",
        {"d.npz": "hello, I am not a dataset\n"}),
    Row("train", "--data a damaged zip", TRAIN, "d.npz: not a readable .npz dataset (...",
        {"d.npz": b"PK\x03\x04" + bytes(40)}),
    Row("train", "--data truncated", TRAIN, "d.npz: not a readable .npz dataset (...",
        setup=lambda d, tiny: (d / "d.npz").write_bytes(truncate(tiny.data.read_bytes()))),
    Row("train", "--data a .npy array", "train --data a.npy --preset debug --out run",
        "a.npy: not a readable .npz dataset (not a zip archive)",
        setup=lambda d, _: np.save(d / "a.npy", np.zeros(3))),
    *[Row("train", f"dataset without `{k}`", TRAIN,
          f"d.npz: missing array {k!r} (a dataset has obs, actions, labels, label_names, meta)", setup=npz(drop=k))
      for k in ("obs", "actions", "labels", "label_names", "meta")],
    Row("train", "dataset: obs of the wrong shape", TRAIN, "d.npz: obs has shape (10, 5), expected (N, T+1, D)",
        setup=npz(obs=lambda a: a["obs"][:, :, 0])),
    Row("train", "dataset: obs of a non-numeric dtype", TRAIN,
        "d.npz: obs has dtype <U1, expected a real numeric type (bool, int or float)",
        setup=npz(obs=lambda a: np.full(a["obs"].shape, "x"))),
    Row("train", "dataset: obs of a complex dtype", TRAIN,
        "d.npz: obs has dtype complex128, expected a real numeric type (bool, int or float)",
        setup=npz(obs=lambda a: a["obs"].astype(np.complex128))),
    Row("train", "dataset: a zip member that is not a .npy array", TRAIN, "d.npz: member 'notes' is not a .npy array",
        setup=zip_member("notes", b"\x80\x04\x95 not an array")),
    Row("train", "dataset: label_names not strings", TRAIN,
        "d.npz: label_names has dtype int64, expected strings (the contexts' names)",
        setup=npz(label_names=lambda a: np.arange(len(a["label_names"])))),
    Row("train", "dataset: meta.obs_spec with a size below 1", TRAIN,
        "d.npz: meta.obs_spec[1].size must be an integer >= 1, got -5",
        setup=npz(meta=_meta(obs_spec=[{"name": "position", "kind": "onehot", "size": 30},
                                       {"name": "x", "kind": "real", "size": -5}]))),
    Row("train", "dataset: meta.obs_spec of an unknown kind", TRAIN,
        "d.npz: meta.obs_spec[0].kind must be one of onehot, binary, integer, real, got 'colour'",
        setup=npz(meta=_meta(obs_spec=[{"name": "position", "kind": "colour", "size": 25}]))),
    Row("train", "dataset: future_actions out of range", TRAIN, "d.npz: future_actions must lie in [0, 4), got "
        "[99, 99]", setup=npz(**{k: (lambda a, k=k: _with_future(a, action=99)[k])
                                  for k in ("future_obs", "future_actions")})),
    Row("train", "dataset: future_obs of no steps", TRAIN,
        "d.npz: future_obs has shape (10, 0, 25), expected (10, T', 25) with T' >= 1",
        setup=npz(**{k: (lambda a, k=k: _with_future(a, steps=0)[k]) for k in ("future_obs", "future_actions")})),
    Row("train", "dataset: obs with nan or inf", TRAIN,
        "d.npz: obs has 1 non-finite values (nan or inf), the first in episode 3",
        setup=npz(obs=lambda a: _edited({"obs": a["obs"].astype(np.float32)}, "obs", (3, 2, 0), np.nan))),
    Row("train", "dataset: episodes of 0 steps (tau < 1)", TRAIN,
        "d.npz: obs has 1 steps per episode, need at least 2 (T >= 1)",
        setup=npz(obs=lambda a: a["obs"][:, :1], actions=lambda a: a["actions"][:, :0])),
    Row("train", "dataset: actions of the wrong shape", TRAIN,
        "d.npz: actions has shape (10, 3), expected (10, 4) for obs (10, 5, 25)",
        setup=npz(actions=lambda a: a["actions"][:, :3])),
    Row("train", "dataset: actions of a float dtype", TRAIN, "d.npz: actions has dtype float64, expected int64",
        setup=npz(actions=lambda a: a["actions"].astype(np.float64))),
    Row("train", "dataset: actions out of range", TRAIN, "d.npz: actions must lie in [0, 4), got [0, 4]",
        setup=npz(actions=lambda a: _edited(a, "actions", (0, 0), 4))),
    Row("train", "dataset: labels of the wrong shape", TRAIN, "d.npz: labels has shape (9,), expected (10,)",
        setup=npz(labels=lambda a: a["labels"][:9])),
    Row("train", "dataset: labels of a float dtype", TRAIN, "d.npz: labels has dtype float32, expected int64",
        setup=npz(labels=lambda a: a["labels"].astype(np.float32))),
    Row("train", "dataset: labels out of range", TRAIN,
        "d.npz: labels must lie in [0, 5) (label_names has 5), got range [0, 7]",
        setup=npz(labels=lambda a: _edited(a, "labels", 2, 7))),
    Row("train", "dataset: negative labels", TRAIN,
        "d.npz: labels must lie in [0, 5) (label_names has 5), got range [-1, 2]",
        setup=npz(labels=lambda a: _edited(a, "labels", 2, -1))),
    Row("train", "dataset: meta not JSON", TRAIN, "d.npz: meta is not a JSON string (...",
        setup=npz(meta=np.array("{not json"))),
    Row("train", "dataset: meta not a JSON object", TRAIN, "d.npz: meta must be a JSON object",
        setup=npz(meta=np.array("[1, 2]"))),
    Row("train", "dataset: meta.n_actions not a positive integer", TRAIN,
        "d.npz: meta.n_actions must be a positive integer, got 'four'", setup=npz(meta=_meta(n_actions="four"))),
    Row("train", "dataset: meta.obs_spec of the wrong size", TRAIN,
        "d.npz: meta.obs_spec sizes add up to 24, obs has 25 values per step",
        setup=npz(meta=_meta(obs_spec=[{"name": "position", "kind": "onehot", "size": 24}]))),
    Row("train", "dataset: future_obs without future_actions", TRAIN,
        "d.npz: future_obs and future_actions come together; only one is present",
        setup=npz(future_obs=lambda a: a["obs"][:, 1:])),
    Row("train", "dataset: future arrays of the wrong shape", TRAIN,
        "d.npz: future_actions has shape (10, 2), expected (10, 4)",
        setup=npz(future_obs=lambda a: a["obs"][:, 1:], future_actions=lambda a: a["actions"][:, :2])),
    Row("train", "dataset: two contexts of one name", TRAIN, "d.npz: label_names holds 'kitchen' twice; each "
        "context needs a name of its own", setup=npz(label_names=lambda a: np.array(["kitchen"] * 5))),
    Row("train", "dataset with no episodes", TRAIN, "d.npz: holds no episodes (obs has shape (0, 5, 25)); collect "
        "at least one", setup=npz(obs=lambda a: a["obs"][:0], actions=lambda a: a["actions"][:0],
                                  labels=lambda a: a["labels"][:0])),
    Row("train", "dataset holding an object array (pickle)", TRAIN,
        "d.npz: refused: Object arrays cannot be loaded when allow_pickle=False",
        setup=npz(pickle=True, label_names=lambda a: a["label_names"].astype(object))),
    # train: config files
    Row("train", "--config does not exist", "train --data d.npz --config c.toml --out run", "c.toml: no such file",
        setup=npz()),
    Row("train", "--config is a directory", "train --data d.npz --config cdir --out run",
        "cdir: is a directory, expected a TOML file", setup=lambda d, tiny: (npz()(d, tiny), (d / "cdir").mkdir())),
    Row("train", "--config a device, not a file", "train --data d.npz --config /dev/null --out run",
        "/dev/null: not a regular file, expected a TOML file", setup=npz()),
    Row("train", "--config not valid TOML", "train --data d.npz --config c.toml --out run",
        "c.toml: not valid TOML (Expected ']' at the end of a table declaration (at line 1, column 7))",
        {"c.toml": "[model\nd = 8\n"}, npz()),
    Row("train", "--config not UTF-8", "train --data d.npz --config c.toml --out run",
        "c.toml: not valid TOML (...", {"c.toml": b"[model]\nd = \xff\n"}, npz()),
    Row("train", "--config: unknown section", "train --data d.npz --config c.toml --out run",
        "c.toml: unknown section [optimizer] (known: {sections})",
        {"c.toml": "[model]\nd = 8\n[optimizer]\nlr = 0.1\n"}, npz()),
    Row("train", "--config: unknown key", "train --data d.npz --config c.toml --out run",
        "c.toml: unknown key inference.etaa (known: {inference keys})", {"c.toml": "[inference]\netaa = 0.1\n"},
        npz()),
    Row("train", "--config: a key outside any section", "train --data d.npz --config c.toml --out run",
        "c.toml: unknown section [lr] (known: {sections})", {"c.toml": "lr = 0.1\n"}, npz()),
    Row("train", "--config: a section that is not a table", "train --data d.npz --config c.toml --out run",
        "c.toml: [model] must be a table", {"c.toml": "model = 3\n"}, npz()),
    Row("train", "--config: wrong type", "train --data d.npz --config c.toml --out run",
        "c.toml: train.lr: expected float, got str 'fast'", {"c.toml": "[train]\nlr = 'fast'\n"}, npz()),
    Row("train", "--config: negative learning rate", "train --data d.npz --config c.toml --out run",
        "c.toml: train.lr: must be > 0, got -0.001", {"c.toml": "[train]\nlr = -1e-3\n"}, npz()),
    Row("train", "--config: d = 0", "train --data d.npz --config c.toml --out run",
        "c.toml: model.d: must be > 0, got 0", {"c.toml": "[model]\nd = 0\n"}, npz()),
    Row("train", "--config and --preset together", "train --data d.npz --preset debug --config c.toml --out run",
        "--preset and --config: give one, not both", {"c.toml": ""}, npz()),
    Row("train", "--preset unknown", "train --data d.npz --preset huge --out run",
        "argument --preset: invalid choice: 'huge' (choose from 'debug', 'paper', 'small') (see apclab train --help)"),
    # train: --set keys
    *[Row("train", what, f"{TRAIN} --set {item}", message, setup=npz()) for what, item, message in [
        ("--set: unknown key", "train.bogus=1", "--set: unknown key train.bogus (known: {train keys})"),
        ("--set: unknown section", "optim.lr=1",
         "--set: unknown section [optim] (known: {sections})"),
        ("--set: a key with a newline", "'train.l\nr=1'", "--set: unknown key train.'l\\nr' (known: {train keys})"),
        ("--set: no `=`", "train.lr", "--set 'train.lr': expected section.key=value"),
        ("--set: no section", "lr=0.1", "--set 'lr=0.1': expected section.key=value"),
        ("--set: text for an integer", "model.d=abc", "--set: model.d: expected int, got str 'abc'"),
        ("--set: a float for an integer", "model.d=1.5", "--set: model.d: expected int, got float 1.5"),
        ("--set: a bool for an integer", "train.batch_size=true",
         "--set: train.batch_size: expected int, got bool True"),
        ("--set: text for a float", "train.lr=fast", "--set: train.lr: expected float, got str 'fast'"),
        ("--set: text for a bool", "train.tensorboard=yes", "--set: train.tensorboard: expected bool, got str 'yes'"),
        ("--set: two values in one", "'train.lr=0.1\nx = 2'", "--set: train.lr: expected float, got str "
         "'0.1\\nx = 2'"),
        ("--set: negative learning rate", "train.lr=-1", "--set: train.lr: must be > 0, got -1.0"),
        ("--set: zero learning rate", "train.lr=0", "--set: train.lr: must be > 0, got 0.0"),
        ("--set: infinite learning rate", "train.lr=inf", "--set: train.lr: must be finite, got inf"),
        ("--set: nan learning rate", "train.lr=nan", "--set: train.lr: must be > 0, got nan"),
        ("--set: zero inference rate", "inference.eta=0", "--set: inference.eta: must be > 0, got 0.0"),
        ("--set: d = 0", "model.d=0", "--set: model.d: must be > 0, got 0"),
        ("--set: negative d", "model.d=-4", "--set: model.d: must be > 0, got -4"),
        ("--set: batch size 0", "train.batch_size=0", "--set: train.batch_size: must be > 0, got 0"),
        ("--set: 0 inference steps", "inference.steps_per_transition=0",
         "--set: inference.steps_per_transition: must be > 0, got 0"),
        ("--set: negative prior weight", "inference.lam=-0.1", "--set: inference.lam: must be >= 0, got -0.1"),
        ("--set: Adam beta out of [0, 1)", "inference.adam_beta1=1.0",
         "--set: inference.adam_beta1: must be in [0, 1), got 1.0"),
        ("--set: unknown variant", "model.variant=lstm", "--set: model.variant: must be one of basis, rnn, got 'lstm'"),
        ("--set: unknown inference window", "inference.window=all",
         "--set: inference.window: must be one of current, seen, got 'all'"),
        ("--set: negative threads", "train.threads=-1", "--set: train.threads: must be >= 0, got -1"),
    ]],
    Row("train", "--nproc 0", f"{TRAIN} --nproc 0", "--nproc: must be >= 1, got 0", setup=npz()),
    Row("train", "--nproc above the batch size", f"{TRAIN} --nproc 33",
        "33 processes: more than the episodes per update (train.batch_size = 32); each rank needs at least one "
        "episode", setup=npz()),
    Row("train", "--device cuda without a GPU", f"{TRAIN} --device cuda", "--device cuda: no CUDA device is visible...",
        setup=npz(), skip=lambda: "a CUDA device is visible" if _cuda() else None),
    Row("train", "--device unknown", f"{TRAIN} --device tpu", "argument --device: invalid choice: 'tpu' (choose from "
        "'cpu', 'cuda') (see apclab train --help)", setup=npz()),
    Row("train", "--seed negative", f"{TRAIN} --seed -3", "--seed: must be in [0, 2^63 - 1], got -3", setup=npz()),
    Row("train", "--seed beyond 64 bits", f"{TRAIN} --seed 18446744073709551616",
        "--seed: must be in [0, 2^63 - 1], got 18446744073709551616", setup=npz()),
    Row("train", "--set train.threads too many", f"{TRAIN} --set train.threads=100000",
        "--set: train.threads: must be <= 1024, got 100000", setup=npz()),
    # train: output and existing runs
    Row("train", "--out in a directory that does not exist", "train --data d.npz --preset debug --out no/run",
        "--out no/run: directory no does not exist", setup=npz()),
    Row("train", "--out is a file", TRAIN, "--out run: exists and is not a directory", {"run": "x"}, npz()),
    Row("train", "--out not writable", f"train --data d.npz --preset debug --out {READ_ONLY}/run",
        f"--out {READ_ONLY}/run: directory {READ_ONLY} is not writable (...", setup=npz()),
    Row("train", "--out holds a run, no --resume", f"train --data d.npz {RUN_SET} --out run",
        "run: already holds a run (checkpoint step-00000002); pass --resume to continue it or choose another --out",
        setup=trained_run()),
    Row("train", "--resume with another config", f"train --data d.npz {RUN_SET} --set train.lr=0.01 --out run "
        "--resume", f"{CKPT}/state.json: the run was made with another config; resume with the same config (see "
        "run/config.toml)", setup=trained_run()),
    Row("train", "--resume with another dataset", f"train --data other.npz {RUN_SET} --out run --resume",
        f"{CKPT}/state.json: the run was trained on another dataset (hash ...",
        setup=trained_run(other_dataset)),
    Row("train", "--resume: checkpoint weights truncated", f"train --data d.npz {RUN_SET} --out run --resume",
        f"{CKPT}/model.safetensors: not a readable safetensors file (...",
        setup=trained_run(only_newest, write_in_ckpt("model.safetensors", truncate))),
    Row("train", "--resume: optimizer state truncated", f"train --data d.npz {RUN_SET} --out run --resume",
        f"{CKPT}/optimizer.safetensors: not a readable safetensors file (...",
        setup=trained_run(only_newest, write_in_ckpt("optimizer.safetensors", truncate))),
    Row("train", "--resume: checkpoint state truncated", f"train --data d.npz {RUN_SET} --out run --resume",
        f"{CKPT}/state.json: not valid JSON (...",
        setup=trained_run(only_newest, write_in_ckpt("state.json", truncate))),
    Row("train", "--resume: checkpoint without state.json", f"train --data d.npz {RUN_SET} --out run --resume",
        f"{CKPT}/state.json: missing (incomplete checkpoint)",
        setup=trained_run(only_newest, remove(f"{CKPT}/state.json"))),
    Row("train", "--resume: checkpoint state without its config", f"train --data d.npz {RUN_SET} --out run --resume",
        f"{CKPT}/state.json: config must be a JSON object, got None",
        setup=trained_run(only_newest, set_state("config", ...))),
    Row("train", "--resume: checkpoint state with a count of the wrong type",
        f"train --data d.npz {RUN_SET} --out run --resume", f"{CKPT}/state.json: obs_dim must be an integer >= 1, "
        "got 'abc'", setup=trained_run(only_newest, set_state("obs_dim", "abc"))),
    Row("train", "--resume: optimizer learning rate not a number", f"train --data d.npz {RUN_SET} --out run --resume",
        f"{CKPT1}/state.json: optimizer.param_groups.lr must be like 0.003, got 'fast'",
        setup=trained_run(only_oldest, lambda cwd: set_state("optimizer", {"param_groups": [
            {**json.loads((cwd / CKPT1 / "state.json").read_text())["optimizer"]["param_groups"][0], "lr": "fast"}]},
            CKPT1)(cwd))),
    Row("train", "--resume: optimizer moments of the wrong shape", f"train --data d.npz {RUN_SET} --out run --resume",
        f"{CKPT1}/optimizer.safetensors: ...",
        setup=trained_run(only_oldest, edit_optimizer(_moment_of_wrong_shape, CKPT1))),
    Row("train", "--resume: optimizer state empty", f"train --data d.npz {RUN_SET} --out run --resume",
        f"{CKPT1}/optimizer.safetensors: the optimizer state of ...",
        setup=trained_run(only_oldest, edit_optimizer(lambda t: {}, CKPT1))),
    Row("train", "--resume: optimizer without the RNG state", f"train --data d.npz {RUN_SET} --out run --resume",
        f"{CKPT1}/optimizer.safetensors: rng/torch must be torch's RNG state (...",
        setup=trained_run(only_oldest, edit_optimizer(lambda t: {k: v for k, v in t.items() if k != "rng/torch"},
                                                      CKPT1))),
    Row("train", "--resume: checkpoint from a newer apclab", f"train --data d.npz {RUN_SET} --out run --resume",
        f"{CKPT}/state.json: written by apclab 9.0.0, newer than this apclab {apclab.__version__}; upgrade "
        "apclab to read it", setup=trained_run(only_newest, edit_state(apclab_version="9.0.0"))),
    # evaluate
    Row("evaluate", "--run does not exist", EVAL, "run: no such run directory", setup=npz()),
    Row("evaluate", "--run without a checkpoint", EVAL,
        "run: no checkpoint (checkpoints/step-*/) in this run directory",
        setup=lambda d, tiny: (npz()(d, tiny), (d / "run" / "checkpoints").mkdir(parents=True))),
    Row("evaluate", "checkpoint weights truncated", EVAL,
        f"{CKPT}/model.safetensors: not a readable safetensors file (...",
        setup=trained_run(only_newest, write_in_ckpt("model.safetensors", truncate))),
    Row("evaluate", "checkpoint weights missing", EVAL, f"{CKPT}/model.safetensors: missing",
        setup=trained_run(only_newest, remove(f"{CKPT}/model.safetensors"))),
    Row("evaluate", "checkpoint weights a pickle (not run)", EVAL,
        f"{CKPT}/model.safetensors: not a readable safetensors file (...",
        setup=trained_run(only_newest, write_in_ckpt("model.safetensors", b"\x80\x04\x95" + bytes(64)))),
    Row("evaluate", "eval.knn_k above the reference episodes", EVAL, "eval.knn_k = 10000: more neighbours than "
        "the 20 reference episodes the room classifier is fit on; lower it or raise eval.reference_episodes",
        setup=trained_run(edit_state(config={"eval": {"knn_k": 10000}}))),
    Row("evaluate", "checkpoint from another config (shapes)", EVAL,
        f"{CKPT}/model.safetensors: tensor ...", setup=trained_run(edit_state(config={"model": {"d": 4}}))),
    Row("evaluate", "checkpoint from another config (tensors)", EVAL,
        f"{CKPT}/model.safetensors: does not match the model (missing [...",
        setup=trained_run(edit_state(config={"model": {"variant": "rnn"}}))),
    Row("evaluate", "checkpoint state with a bad config", EVAL, f"{CKPT}/state.json: model.d: must be > 0, got 0",
        setup=trained_run(edit_state(config={"model": {"d": 0}}))),
    Row("evaluate", "checkpoint state without obs_dim", EVAL, f"{CKPT}/state.json: missing field 'obs_dim'",
        setup=trained_run(edit_state(obs_dim=None))),
    Row("evaluate", "checkpoint state truncated", EVAL, f"{CKPT}/state.json: not valid JSON (...",
        setup=trained_run(only_newest, write_in_ckpt("state.json", truncate))),
    Row("evaluate", "checkpoint from a newer apclab", EVAL,
        f"{CKPT}/state.json: written by apclab 9.0.0, newer than this apclab {apclab.__version__}; upgrade "
        "apclab to read it", setup=trained_run(only_newest, edit_state(apclab_version="9.0.0"))),
    Row("evaluate", "--data does not exist", "evaluate --run run --data nope.npz", "nope.npz: no such file",
        setup=trained_run()),
    Row("evaluate", "--data not a dataset", "evaluate --run run --data notes.txt",
        "notes.txt: not a readable .npz dataset (not a zip archive)", {"notes.txt": "hello\n"}, trained_run()),
    Row("evaluate", "--data of another observation size", "evaluate --run run --data p.npz",
        "p.npz: episodes of 34 values per observation and 4 actions; the run run was trained on 25 and 4",
        setup=trained_run(lambda d: data.save(collect.rooms(
            [load_rooms()["kitchen"]], 5, 3, obs="position+patch"), d / "p.npz"))),
    Row("evaluate", "--val-data does not exist", "evaluate --run run --data other.npz --val-data nope.npz",
        "nope.npz: no such file", setup=trained_run(other_dataset)),
    Row("evaluate", "--val-data the same walks as --data", "evaluate --run run --data other.npz --val-data o.npz",
        "--val-data o.npz: the same walks as --data other.npz; collect the validation walks with another --seed",
        setup=trained_run(other_dataset, lambda d: shutil.copy(d / "other.npz", d / "o.npz"))),
    Row("evaluate", "the run's training dataset is gone", "evaluate --run run --data other.npz",
        "run: its training dataset {cwd}/d.npz is gone; room_accuracy needs it",
        setup=trained_run(other_dataset, remove("d.npz"))),
    Row("evaluate", "the run's training dataset changed since", EVAL,
        "run: its training dataset {cwd}/d.npz has changed since training (hash ...",
        setup=trained_run(replace_training_data)),
    # experiment
    Row("experiment", "unknown experiment", "experiment nope --out x",
        "unknown experiment 'nope' (apclab experiment --list: {experiments})"),
    Row("experiment", "--out missing", "experiment clusters", "experiment: --out DIR is required"),
    Row("experiment", "--out is a file", "experiment clusters --out x", "--out x: exists and is not a directory",
        {"x": "a file"}),
    Row("experiment", "--out below a file", "experiment clusters --out x/y", "--out x/y: x is not a directory",
        {"x": "a file"}),
    Row("experiment", "--out not writable", f"experiment clusters --out {READ_ONLY}/x",
        f"--out {READ_ONLY}/x: directory {READ_ONLY} is not writable (..."),
    Row("experiment", "--preset unknown", "experiment clusters --preset huge --out x",
        "argument --preset: invalid choice: 'huge' (choose from 'debug', 'paper', 'small') (see apclab experiment "
        "--help)"),
    Row("experiment", "--set: a bad config value", "experiment clusters --out x --set model.d=0",
        "--set: model.d: must be > 0, got 0"),
    Row("experiment", "--set: unknown parameter", "experiment clusters --out x --set exp.taus=5",
        "--set exp.taus: experiment clusters has no parameter 'taus' (has: tau, train_episodes, per_room, "
        "final_steps)"),
    Row("experiment", "--set: no `=`", "experiment clusters --out x --set exp.tau",
        "--set 'exp.tau': expected exp.key=value"),
    Row("experiment", "--set: text for a count", "experiment clusters --out x --set exp.tau=ten",
        "--set exp.tau: expected int, got str 'ten'"),
    Row("experiment", "--set: tau = 0 (tau < 1)", "experiment clusters --out x --set exp.tau=0",
        "--set exp.tau: must be in [1, 2^63 - 1], got 0"),
    Row("experiment", "--set: negative episodes", "experiment one-shot --out x --set exp.train_episodes=-5",
        "--set exp.train_episodes: must be in [1, 2^63 - 1], got -5"),
    Row("experiment", "--set: a count beyond 64 bits", "experiment sweep-dim --out x --set "
        "exp.dims=99999999999999999999999", "--set exp.dims: expected integers in [1, 2^63 - 1] separated by "
        "commas like '4,8,16,32,64', got '99999999999999999999999'"),
    Row("experiment", "fixed exits in a world with doors off the edge middles",
        "experiment planning --out x --world w.world",
        "w.world: this experiment's abstract actions are the fixed exits at edge middles, and this world has doors "
        "elsewhere (apclab experiment learned-subgoals plans in it)",
        {"w.world": "kitchen bedroom\n[doors]\n0 0 right 0\n"}),
    Row("experiment", "--set: a negative learning rate", "experiment planning-scale --out x --set exp.lr=-1",
        "--set exp.lr: must be >= 0 (0: train.lr of the config), got -1.0"),
    Row("experiment", "--set: a bad list of counts", "experiment sweep-length --out x --set exp.taus=2,x",
        "--set exp.taus: expected integers in [1, 2^63 - 1] separated by commas like '2,5,15,25,50', got '2,x'"),
    Row("experiment", "--set: a list of counts with 0", "experiment sweep-dim --out x --set exp.dims=0,8",
        "--set exp.dims: expected integers in [1, 2^63 - 1] separated by commas like '4,8,16,32,64', got '0,8'"),
    Row("experiment", "--set: not a list of integers", "experiment baselines --out x --set exp.ks=[1,2.5]",
        "--set exp.ks: expected a list of integers like [1, 2, 3, 5, 10, 15], got [1, 2.5]"),
    Row("experiment", "--set: a parameter out of the experiment's range", "experiment baselines --preset debug "
        "--out x/y --set exp.ks=[0,2]", "exp.ks: must be integers in 1..tau = 15, got (0, 2)"),
    Row("experiment", "unseen-rooms: a side with too many layouts to enumerate", "experiment unseen-rooms "
        "--preset debug --out x/y --set exp.side=7", "exp.side: must be 3 or 5 (odd, and small enough to enumerate "
        "every layout for the Bayes ceiling), got 7"),
    Row("experiment", "unseen-rooms: the rnn variant", "experiment unseen-rooms --preset debug --out x/y --set "
        "model.variant=rnn", "unseen-rooms: model.variant must be 'basis' (the online scores predict each "
        "transition from s2 alone; the rnn variant's state h would need threading through the walk), got 'rnn'"),
    Row("experiment", "--set: an infinite float", "experiment zero-shot-transfer --out x --set exp.high=inf",
        "--set exp.high: must be finite, got inf"),
    Row("experiment", "--set: a turn step of no degrees", "experiment home-clusters --out x --set "
        "exp.turn_degrees=0", "--set exp.turn_degrees: must be a number of degrees in (0, 180], got 0.0"),
    # reproduce
    Row("reproduce", "--out missing", "reproduce",
        "the following arguments are required: --out (see apclab reproduce --help)"),
    Row("reproduce", "--jobs 0", "reproduce --preset debug --out rep --jobs 0", "--jobs: must be >= 1, got 0"),
    Row("reproduce", "--seeds 0", "reproduce --preset debug --out rep --seeds 0", "--seeds: must be >= 1, got 0"),
    Row("reproduce", "--out is a file", "reproduce --out x", "--out x: exists and is not a directory",
        {"x": "a file"}),
    Row("reproduce", "--out below a file", "reproduce --out x/y", "--out x/y: x is not a directory",
        {"x": "a file"}),
    Row("reproduce", "--out not writable", f"reproduce --out {READ_ONLY}/x",
        f"--out {READ_ONLY}/x: directory {READ_ONLY} is not writable (..."),
    Row("reproduce", "--preset unknown", "reproduce --out x --preset huge",
        "argument --preset: invalid choice: 'huge' (choose from 'debug', 'paper', 'small') (see apclab reproduce "
        "--help)"),
    Row("reproduce", "--only: unknown experiment", "reproduce --out x --only clusters nope",
        "--only nope: unknown experiment (apclab experiment --list: {experiments})"),
    Row("reproduce", "--only without a name", "reproduce --out x --only",
        "argument --only: expected at least one argument (see apclab reproduce --help)"),
    Row("reproduce", "an experiment's directory holds files reproduce did not write",
        "reproduce --out x --only clusters", "--out x: x/clusters holds files not written by apclab reproduce "
        "(no stamp.json); move them away or choose another --out",
        setup=lambda d, _: ((d / "x" / "clusters").mkdir(parents=True), (d / "x" / "clusters" / "mine.txt").touch())),
    Row("reproduce", "an experiment's directory is a file", "reproduce --out x --only clusters",
        "--out x: x/clusters exists and is not a directory",
        setup=lambda d, _: ((d / "x").mkdir(), (d / "x" / "clusters").write_text("a file"))),
    Row("reproduce", "the report's path is a directory", "reproduce --out x --only clusters",
        "--out x: x/index.html is a directory; the report is written there",
        setup=lambda d, _: (d / "x" / "index.html").mkdir(parents=True)),
    # demo
    Row("demo", "--out is a file", "demo --out x", "--out x: exists and is not a directory", {"x": "a file"}),
    Row("demo", "--out below a file", "demo --out x/y", "--out x/y: x is not a directory", {"x": "a file"}),
    Row("demo", "--out not writable", f"demo --out {READ_ONLY}/demo",
        f"--out {READ_ONLY}/demo: directory {READ_ONLY} is not writable (..."),
    # any command
    Row("(any)", "unknown command", "fly", "argument COMMAND: invalid choice: 'fly' (choose from {commands}) (see "
        "apclab --help)"),
    Row("(any)", "unknown option", "collect --episodes 5 --length 3 --out d.npz --fast",
        "unrecognized arguments: --fast (see apclab --help)"),
]


def _row_id(row: Row) -> str:
    return f"{row.command}: {row.input}"


def table() -> str:
    """The markdown table of docs/errors.md (every row; `|` escaped)."""
    def cell(s: str) -> str:
        return s.replace("|", "\\|").replace("\n", "\\n")

    def code(s: str) -> str:
        return f"`` {cell(s)} ``" if "`" in s else f"`{cell(s)}`"

    lines = ["| command | bad input | example | message (after `apclab: error: `) |", "|---|---|---|---|"]
    for r in ROWS:
        lines.append(f"| {r.command} | {cell(r.input)} | {code('apclab ' + r.args)} | {code(r.message)} |")
    return "\n".join(lines) + "\n"


# --- the tests ------------------------------------------------------------------------------------------------


def snapshot(d: Path) -> dict[str, str]:
    """Every path under `d` with a hash of its content: what a command may not change."""
    return {str(p.relative_to(d)): (hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir")
            for p in sorted(d.rglob("*"))}


@pytest.mark.parametrize("row", ROWS, ids=_row_id)
def test_bad_input_refused_by_name(row: Row, tmp_path, monkeypatch, capsys, tiny_run):
    if str(READ_ONLY) in row.args and (not READ_ONLY.is_dir() or _writable(READ_ONLY)):
        pytest.skip(f"{READ_ONLY} is writable here")
    if row.skip() is not None:
        pytest.skip(row.skip())
    for name, content in row.files.items():
        (tmp_path / name).write_bytes(content if isinstance(content, bytes) else content.encode())
    if row.setup is not None:
        row.setup(tmp_path, tiny_run)
    monkeypatch.chdir(tmp_path)
    before = snapshot(tmp_path)
    capsys.readouterr()
    try:
        rc = main(shlex.split(row.args))
    except SystemExit as e:  # argparse's usage errors
        rc = e.code
    out, err = capsys.readouterr()
    assert rc == 2, (out, err)
    assert "Traceback" not in err
    lines = err.splitlines()
    assert len(lines) == 1, err
    expected = expected_message(row, tmp_path)
    line = lines[0].removeprefix("apclab: error: ")
    assert lines[0].startswith("apclab: error: ")
    if expected.endswith("..."):
        assert line.startswith(expected[:-3]), line
    else:
        assert line == expected
    assert out == ""
    assert snapshot(tmp_path) == before, "the command left output behind"


def _cuda() -> bool:
    import torch

    return torch.cuda.is_available()


def _writable(d: Path) -> bool:
    import tempfile

    try:
        with tempfile.TemporaryFile(dir=d):
            return True
    except OSError:
        return False


def test_every_message_names_what_is_wrong():
    """Each message carries one of its command line's own words (a file, a flag, a --set key, a name) or the
    config field at fault (`train.batch_size`)."""
    fields_ = {f"{s}.{k}" for s, cls in SECTIONS.items() for k in field_types(cls)}
    for row in ROWS:
        words = set()
        for arg in shlex.split(row.args):
            words.update({arg, arg.split("=")[0], Path(arg).name})
        words |= set(row.files) | _options(row.command) | fields_
        words = {w for w in words if len(w) > 2}
        words.discard(row.command)
        assert any(w in row.message for w in words), row


@functools.cache
def _options(command: str) -> frozenset[str]:
    """The flags a command accepts (a message may name the one missing)."""
    from apclab.cli import build_parser

    sub = build_parser()._subparsers._group_actions[0].choices  # noqa: SLF001
    return frozenset(sub[command]._option_string_actions if command in sub else ())  # noqa: SLF001


def test_experiment_parameters_are_counts_unless_their_default_is_zero():
    """`apply_params`: an int parameter is a count (>= 1), or >= 0 where it defaults to 0 (a seed, 0 = automatic)."""
    from dataclasses import dataclass as dc

    from apclab.config import ConfigError
    from apclab.experiments.common import apply_params

    @dc(frozen=True)
    class P:
        tau: int = 15
        seed: int = 0
        taus: str = "2,5"

    assert apply_params(P(), {"seed": 0, "tau": 1, "taus": 7}, "x") == P(1, 0, "7")
    for key, value, message in [("tau", 0, "--set exp.tau: must be in [1, 2^63 - 1], got 0"),
                                ("seed", -1, "--set exp.seed: must be in [0, 2^63 - 1], got -1"),
                                ("taus", "2,,5", "--set exp.taus: expected integers in [1, 2^63 - 1] separated by "
                                                 "commas like '2,5', got '2,,5'")]:
        with pytest.raises(ConfigError) as e:
            apply_params(P(), {key: value}, "x")
        assert str(e.value) == message


def test_rows_are_distinct():
    ids = [_row_id(r) for r in ROWS]
    assert len(ids) == len(set(ids))


def test_docs_table_lists_every_row():
    page = DOCS.read_text()
    assert table() in page, "regenerate the table of docs/errors.md: python tests/test_errors.py --write"


def write_docs() -> None:
    """Replace the table of docs/errors.md (from its header row to the next blank line) by `table()`."""
    lines = DOCS.read_text().split("\n")
    start = lines.index(table().split("\n")[0])
    end = lines.index("", start)
    DOCS.write_text("\n".join([*lines[:start], *table().rstrip("\n").split("\n"), *lines[end:]]))


if __name__ == "__main__":  # `python tests/test_errors.py`: print the table; with --write, put it in the docs
    write_docs() if "--write" in sys.argv else sys.stdout.write(table())

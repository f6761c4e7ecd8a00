"""Fixtures several test files share: the five inference rooms and a tiny trained run (built once a session)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

from apclab import collect, data
from apclab.config import parse_set, preset
from apclab.envs.layouts import INFERENCE_ROOMS, Room, load_rooms, select_rooms
from apclab.fileio import sha256_file


@dataclass(frozen=True)
class TinyRun:
    """A dataset of 20 walks of 4 steps in the five inference rooms and a debug-preset run trained on it: 2
    updates, a checkpoint after each (`run/checkpoints/step-0000000{1,2}`). Copy before changing anything."""

    data: Path
    run: Path


@pytest.fixture(scope="session")
def five_rooms() -> list[Room]:
    """The five built-in rooms of the inference experiments."""
    return select_rooms(load_rooms(), INFERENCE_ROOMS, "t")


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory, five_rooms) -> TinyRun:
    from apclab.training import train

    root = tmp_path_factory.mktemp("tiny_run")
    data.save(collect.rooms(five_rooms, 20, 4, seed=1), root / "d.npz")
    cfg = parse_set(["train.episodes=64", "train.checkpoint_every=1"], preset("debug"))
    train(data.load(root / "d.npz"), cfg, root / "run", data_hash=sha256_file(root / "d.npz"),
          data_path=str(root / "d.npz"))
    return TinyRun(root / "d.npz", root / "run")

"""Image datasets of egocentric episodes: a chunked on-disk format that training reads from without loading whole.

A frames dataset is a directory (docs/formats.md):

    dataset.json              format, counts, shapes, label names, the home file's text, seed, chunk hashes
    chunk-00000.rgb.npy       (n, T+1, S, S, 3) uint8    frames
    chunk-00000.depth.npy     (n, T+1, S, S) uint16      depth in millimetres
    chunk-00000.actions.npy   (n, T) int64
    chunk-00000.rooms.npy     (n, T+1) int64             the room the agent stands in at each step
    chunk-00000.pose.npy      (n, T+1, 3) float32        x, z, heading
    ...

Episode `i` lives in chunk `i // chunk_size`; its start room (its label) is `i % n_rooms`. `read(idx)` opens the
chunks it needs as memory maps, copies the requested episodes out and closes them again, so a process reading
minibatches holds one minibatch of frames, whatever the size of the dataset. The directory is written under a
temporary name and renamed into place: a directory with the final name is complete.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import apclab
from apclab.errors import ApclabError
from apclab.fileio import AtomicDir, sha256_file

FORMAT = "apclab-frames"
VERSION = 1
META = "dataset.json"
ARRAYS = {  # name -> (dtype, shape after (n,) given tau and image size S)
    "rgb": ("uint8", lambda t, s: (t + 1, s, s, 3)),
    "depth": ("uint16", lambda t, s: (t + 1, s, s)),
    "actions": ("int64", lambda t, s: (t,)),
    "rooms": ("int64", lambda t, s: (t + 1,)),
    "pose": ("float32", lambda t, s: (t + 1, 3)),
}
DEPTH_UNIT_M = 0.001  # depth is stored in millimetres


class FramesError(ApclabError):
    """A frames dataset directory that is missing, incomplete or inconsistent."""


def is_frames_dataset(path: str | Path) -> bool:
    return (Path(path) / META).is_file()


def chunk_name(c: int, array: str) -> str:
    return f"chunk-{c:05d}.{array}.npy"


@dataclass
class FramesDataset:
    """A frames dataset on disk: metadata in memory, frames read on demand (`read`)."""

    path: Path
    meta: dict[str, Any]
    # where each chunk file's array starts, (chunk index, array) -> byte offset, as `open_frames` found it
    offsets: dict[tuple[int, str], int] = field(default_factory=dict, repr=False)

    @property
    def n_episodes(self) -> int:
        return int(self.meta["n_episodes"])

    @property
    def tau(self) -> int:
        return int(self.meta["tau"])

    @property
    def size(self) -> int:
        return int(self.meta["size"])

    @property
    def n_actions(self) -> int:
        return int(self.meta["n_actions"])

    @property
    def label_names(self) -> list[str]:
        return list(self.meta["label_names"])

    @property
    def chunk_size(self) -> int:
        return int(self.meta["chunk_size"])

    @property
    def labels(self) -> np.ndarray:
        """(N,) the start room of each episode: episode i starts in room i % n_rooms."""
        return np.arange(self.n_episodes) % len(self.label_names)

    @property
    def nbytes(self) -> int:
        return sum((self.path / chunk_name(c["index"], a)).stat().st_size for c in self.meta["chunks"] for a in ARRAYS)

    def read(self, idx: np.ndarray, arrays: tuple[str, ...] = ("rgb", "depth", "actions", "rooms")) -> dict:
        """Episodes `idx` (in that order): {array: (len(idx), ...)}; only their rows are read.

        Each episode's rows are read from its chunk file straight into the batch (`os.preadv` at the offset
        `open_frames` found): nothing is mapped, so no pages of the chunk stay in the process, and no .npy
        header is parsed again: a minibatch of 16 episodes from 14 chunks in 2.4 ms against 16 ms when each
        chunk was mapped with np.load (docs/experiments/home-clusters.md, "Collection and memory")."""
        idx = np.asarray(idx, dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= self.n_episodes):
            raise FramesError(f"{self.path}: episode index out of range [0, {self.n_episodes})")
        out = {}
        chunk, row = idx // self.chunk_size, idx % self.chunk_size
        for a in arrays:
            dtype, shape = ARRAYS[a]
            buf = np.empty((len(idx), *shape(self.tau, self.size)), dtype=dtype)
            row_bytes = buf[0].nbytes if len(idx) else 0
            for c in np.unique(chunk):
                sel = np.nonzero(chunk == c)[0]
                f = self.path / chunk_name(int(c), a)
                start = self._offset(int(c), a, f)
                fd = os.open(f, os.O_RDONLY)
                try:
                    for i in sel:
                        got = os.preadv(fd, [buf[i]], start + int(row[i]) * row_bytes)
                        if got != row_bytes:
                            raise FramesError(f"{f}: episode {int(idx[i])} ends after {got} of its {row_bytes} "
                                              f"bytes (the file was truncated)")
                finally:
                    os.close(fd)
            out[a] = buf
        return out

    def _offset(self, c: int, a: str, f: Path) -> int:
        if (c, a) not in self.offsets:  # a dataset not made by open_frames (which finds every chunk's)
            self.offsets[c, a] = int(_chunk_array(f).offset)
        return self.offsets[c, a]


def _chunk_array(f: Path) -> np.memmap:
    """The .npy array of chunk file f, mapped (the caller checks its shape and unmaps it); refused if it cannot
    be read or is not in C order (an episode's rows not contiguous)."""
    try:
        mm = np.load(f, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError) as e:
        raise FramesError(f"{f}: not a readable .npy array ({e})") from None
    if not mm.flags.c_contiguous:
        raise FramesError(f"{f}: an array in Fortran order; frames datasets store C order")
    return mm


def _fail(path: Path, msg: str) -> FramesError:
    return FramesError(f"{path / META}: {msg}")


def _count(v: Any, low: int = 1) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= low


def _check_meta(p: Path, meta: dict) -> None:
    """dataset.json's fields of the right kinds (a hand-edited or damaged file is refused by field)."""
    for key in ("n_episodes", "tau", "size", "chunk_size", "n_actions"):
        if not _count(meta[key]):
            raise _fail(p, f"{key} must be an integer >= 1, got {meta[key]!r:.60}")
    names = meta["label_names"]
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise _fail(p, "label_names must be a non-empty list of strings")
    chunks = meta["chunks"]
    if not isinstance(chunks, list) or not chunks:
        raise _fail(p, f"chunks must be a non-empty list of objects, got {chunks!r:.60}")
    for i, c in enumerate(chunks):
        if not isinstance(c, dict) or not _count(c.get("index"), 0) or not _count(c.get("episodes")):
            raise _fail(p, f"chunks[{i}] must be an object with an integer index >= 0 and episodes >= 1, "
                           f"got {c!r:.80}")
        sha = c.get("sha256", {})
        if not isinstance(sha, dict) or not all(isinstance(v, str) for v in sha.values()):
            raise _fail(p, f"chunks[{i}].sha256 must be an object of hex strings")


def open_frames(path: str | Path, verify: bool = False) -> FramesDataset:
    """Open and check a frames dataset (metadata, every chunk's shape and dtype; `verify`: also sha256)."""
    p = Path(path)
    if p.is_file():
        raise FramesError(f"{p}: a file, not a frames dataset (a directory with {META}); the image model reads "
                          f"frames datasets (apclab collect --home), the gridworld model .npz files")
    if not p.is_dir():
        raise FramesError(f"{p}: no such dataset directory")
    if not (p / META).is_file():
        raise FramesError(f"{p}: not a frames dataset (no {META})")
    try:
        meta = json.loads((p / META).read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise _fail(p, f"not valid JSON ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise _fail(p, f"format is {meta.get('format') if isinstance(meta, dict) else None!r}, expected {FORMAT!r}")
    if meta.get("version") != VERSION:
        raise _fail(p, f"version {meta.get('version')!r}, this apclab reads version {VERSION}")
    for key in ("n_episodes", "tau", "size", "chunk_size", "n_actions", "label_names", "chunks"):
        if key not in meta:
            raise _fail(p, f"missing field {key!r}")
    _check_meta(p, meta)
    ds = FramesDataset(p, meta)
    counts = [int(c["episodes"]) for c in meta["chunks"]]
    if sum(counts) != ds.n_episodes or any(n != ds.chunk_size for n in counts[:-1]):
        raise _fail(p, f"chunks hold {counts} episodes, expected {ds.n_episodes} in chunks of {ds.chunk_size}")
    for c in meta["chunks"]:
        for a, (dtype, shape) in ARRAYS.items():
            f = p / chunk_name(c["index"], a)
            if not f.is_file():
                raise FramesError(f"{f}: missing (the dataset is incomplete)")
            mm = _chunk_array(f)
            want = (int(c["episodes"]), *shape(ds.tau, ds.size))
            if mm.shape != want or mm.dtype != np.dtype(dtype):
                raise FramesError(f"{f}: {mm.dtype} {mm.shape}, expected {dtype} {want}")
            ds.offsets[int(c["index"]), a] = int(mm.offset)
            del mm
            if verify and sha256_file(f) != c["sha256"][a]:
                raise FramesError(f"{f}: sha256 differs from {META} (the file was changed or damaged)")
    return ds


def frames_hash(path: str | Path) -> str:
    """The dataset's identity: sha256 of its dataset.json, which holds every chunk file's sha256."""
    return hashlib.sha256((Path(path) / META).read_bytes()).hexdigest()


class FramesWriter:
    """Writes chunks into a temporary directory beside `out` (`.tmp`); `commit(meta)` renames it into place."""

    def __init__(self, out: str | Path):
        self.out = Path(out)
        if self.out.exists() and not is_frames_dataset(self.out):
            kind = "directory" if self.out.is_dir() else "file"
            raise ApclabError(f"out {self.out}: exists and is a {kind} that is not a frames dataset; "
                              f"choose a new path")
        if not self.out.parent.is_dir():
            raise ApclabError(f"out {self.out}: directory {self.out.parent} does not exist")
        self._dir = AtomicDir(self.out, suffix=".tmp")
        self.tmp = self._dir.path

    def commit(self, meta: dict) -> None:
        (self.tmp / META).write_text(json.dumps(meta, indent=1))
        self._dir.commit()

    def abort(self) -> None:
        self._dir.abort()


def write_chunk(folder: Path, c: int, arrays: dict[str, np.ndarray]) -> dict[str, str]:
    """Save one chunk's arrays; returns their sha256 by array name."""
    hashes = {}
    for a, (dtype, _) in ARRAYS.items():
        f = folder / chunk_name(c, a)
        try:
            np.save(f, np.ascontiguousarray(arrays[a], dtype=dtype))
        except OSError as e:
            if e.errno is None:  # numpy's short write ("N requested and M written") on a full disk has no errno
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(f)) from None
            raise
        hashes[a] = sha256_file(f)
    return hashes


def base_meta(episodes: int, tau: int, size: int, chunk_size: int, label_names: list[str], **extra: Any) -> dict:
    return {"format": FORMAT, "version": VERSION, "n_episodes": episodes, "tau": tau, "size": size,
            "chunk_size": chunk_size, "label_names": label_names, "depth_unit_m": DEPTH_UNIT_M,
            "apclab_version": apclab.__version__, **extra}

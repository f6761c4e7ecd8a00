"""Files and directories that appear whole or not at all, and the sha256 of a file.

Everything apclab writes for a user to keep (datasets, checkpoints, frames datasets, experiment results, the
reproduce report) is written under a temporary name beside its final path, fsynced, and renamed into place: a
crash at any moment leaves the old version or none, never half of one.
"""

from __future__ import annotations

import glob
import hashlib
import json
import math
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from apclab.errors import ApclabError


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def fsync_file(path: str | Path) -> None:
    with open(path, "rb+") as f:
        os.fsync(f.fileno())


def atomic_write(path: str | Path, write: Callable[[str], None]) -> None:
    """Call `write(tmp_path)`, fsync, then rename over `path`: a crash leaves the old file or none.

    The temporary file is `.NAME.XXXX.tmp` beside `path`. A crash (SIGKILL) leaves it behind, partly written
    (the zip directory of an .npz comes last, so `data.load` refuses it); the next write to `path` removes it.
    One writer per `path` at a time.
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise ApclabError(f"{path}: directory {path.parent} does not exist")
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.fchmod(fd, 0o666 & ~_umask())  # the mode open() would give, not mkstemp's private 0600
        os.close(fd)
        write(tmp)
        fsync_file(tmp)
        os.replace(tmp, path)
        for stale in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):  # left by a killed writer
            stale.unlink(missing_ok=True)
    except OSError as e:
        raise ApclabError(f"{path}: cannot write ({e.strerror or e})") from None
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)


def strict_json(obj: Any, indent: int | None = None, default: Callable[[Any], Any] | None = None) -> str:
    """JSON a strict parser reads: a NaN or an infinity (a metric that could not be computed) becomes null.
    Every results file (metrics.json, the reproduce records) and every `--json` output is written through it."""

    def clean(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [clean(x) for x in v]
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v

    return json.dumps(clean(obj), indent=indent, allow_nan=False, default=default)


def atomic_write_text(path: str | Path, text: str) -> None:
    """`atomic_write` of a text file."""
    atomic_write(path, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


class AtomicDir:
    """A directory built under a temporary name beside `final` (`.NAME.XXXX<suffix>`), then renamed into place.

    Write into `.path`; `commit()` fsyncs every file in it and renames it to `final`, replacing an older
    directory of that name (moved aside first, then removed); `abort()` removes it. Used as a context manager,
    an exception aborts it: no temporary directory is left behind.
    """

    def __init__(self, final: str | Path, suffix: str = ""):
        self.final = Path(final)
        self.path = Path(tempfile.mkdtemp(prefix=f".{self.final.name}.", suffix=suffix, dir=self.final.parent))

    def commit(self) -> Path:
        for f in self.path.iterdir():
            if f.is_file():
                fsync_file(f)
        if self.final.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{self.final.name}.", suffix=".old", dir=self.final.parent))
            os.rename(self.final, old / "d")
            os.rename(self.path, self.final)
            shutil.rmtree(old)
        else:
            os.rename(self.path, self.final)
        return self.final

    def abort(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)

    def __enter__(self) -> AtomicDir:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None or self.path.exists():
            self.abort()

"""The records of `apclab reproduce`: what became of each experiment (`Outcome`), of one invocation
(`Reproduction`), the key that makes an experiment's results current, its stamp, and the machine.

An experiment's results in `OUT/<name>/` are *current* when `OUT/<name>/metrics.json` exists and its stamp
`OUT/<name>/stamp.json` says the run that wrote it finished (`status: ok`) with the same key: the preset, the
resolved model config, the experiment's parameters, and the code version (apclab's version and a hash of the
package's files: every `.py` file and every asset such as the built-in rooms, as installed). `OUT/reproduce.json`
records the last invocation as a whole.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import platform
import subprocess
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib import import_module
from pathlib import Path
from typing import Any

import apclab
from apclab.config import Config
from apclab.errors import ApclabError
from apclab.experiments import EXPERIMENTS, module_name
from apclab.fileio import atomic_write_text, strict_json

STAMP = "stamp.json"  # in OUT/<name>/: the key and outcome of the run that wrote the results
RUN_RECORD = "reproduce.json"  # in OUT/: the last invocation (preset, selection, outcomes, machine, time)
REPORT = "index.html"
MODELS = ".models"  # in OUT/: models (and collections) made once for every experiment that asks for the same one


@dataclass
class Outcome:
    """What became of one experiment in one invocation.

    status: `ok` (ran now and finished), `skipped` (its results were current; not run again), `failed` (ran now,
    or earlier with the same key, and raised), `not run` (not selected by `only`, and no current results).
    """

    name: str
    status: str
    seconds: float | None = None  # wall time of the run that made the results (now, or earlier for `skipped`)
    error: str = ""
    stamp: dict | None = None  # OUT/<name>/stamp.json as it stands after this invocation
    note: str = ""  # why it is `not run`


@dataclass
class Reproduction:
    """One invocation of `reproduce`: every experiment's outcome, in the order of `EXPERIMENTS`."""

    out: Path
    preset: str
    only: list[str]
    outcomes: list[Outcome]
    seconds: float
    machine: dict
    code: dict
    started: str
    report: Path | None = None
    interrupted: bool = False

    @property
    def failed(self) -> list[Outcome]:
        return [o for o in self.outcomes if o.status == "failed"]

    def to_dict(self) -> dict:
        return {"out": str(self.out), "preset": self.preset, "only": self.only, "started": self.started,
                "seconds": self.seconds, "interrupted": self.interrupted, "machine": self.machine,
                "code": self.code, "outcomes": [dataclasses.asdict(o) for o in self.outcomes]}


# --- what makes results current -------------------------------------------------------------------------------


def code_version() -> dict:
    """apclab's version and a SHA-256 over the package's files as installed (relative path + content of every
    `.py` file and asset, in sorted order; caches excluded)."""
    root = Path(apclab.__file__).parent
    h = hashlib.sha256()
    files = sorted(p for p in root.rglob("*") if p.is_file() and "__pycache__" not in p.parts
                   and p.suffix not in (".pyc", ".pyo"))
    for p in files:
        rel = p.relative_to(root).as_posix().encode()
        h.update(len(rel).to_bytes(4, "little") + rel)
        content = p.read_bytes()
        h.update(len(content).to_bytes(8, "little") + content)
    return {"apclab_version": apclab.__version__, "code_hash": h.hexdigest(), "files": len(files)}


def default_seeds(preset: str) -> int:
    """Training seeds per experiment when `--seeds` is not given: 3 (a mean and an interval for every headline
    metric), 1 for `debug`, whose numbers are not results."""
    return 1 if preset == "debug" else 3


def experiment_key(name: str, preset: str, cfg: Config, code: dict, seeds: int = 1) -> dict:
    """What a run of `name` depends on, as JSON (tuples as lists): two runs with equal keys give equal results."""
    module = import_module(module_name(name))
    key = {"experiment": name, "preset": preset, "seeds": seeds, "config": dataclasses.asdict(cfg),
           "params": dataclasses.asdict(module.params_for(preset)),
           "apclab_version": code["apclab_version"], "code_hash": code["code_hash"]}
    return json.loads(json.dumps(key))


def read_stamp(d: Path) -> dict | None:
    """The stamp in `d`, or None where there is none (or it is unreadable: then the results are not current)."""
    try:
        stamp = json.loads((d / STAMP).read_text())
    except (OSError, ValueError):
        return None
    return stamp if isinstance(stamp, dict) else None


def is_current(d: Path, key: dict) -> bool:
    stamp = read_stamp(d)
    return (stamp is not None and stamp.get("status") == "ok" and stamp.get("key") == key
            and (d / "metrics.json").is_file())


# --- the machine ----------------------------------------------------------------------------------------------


def machine() -> dict:
    """CPU model (lscpu), cores, memory, torch, python: what the times in the report were measured on."""
    import torch

    info: dict[str, Any] = {"cpu": _cpu_model(), "cores": os.cpu_count(),
                            "cores_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                            else os.cpu_count(),
                            "memory_gib": _memory_gib(), "torch": torch.__version__,
                            "torch_threads": torch.get_num_threads(), "python": platform.python_version(),
                            "platform": platform.platform()}
    if os.environ.get("OMP_NUM_THREADS"):
        info["OMP_NUM_THREADS"] = os.environ["OMP_NUM_THREADS"]
    return info


def _cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        out = ""
    for line in out.splitlines():
        if line.strip().startswith("Model name:"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def _memory_gib() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return None


# --- checks before anything is written ------------------------------------------------------------------------


def select(only: list[str] | None) -> list[str]:
    """The experiments to run, in the order of `EXPERIMENTS` (all when `only` is empty)."""
    for name in only or []:
        if name not in EXPERIMENTS:
            raise ApclabError(f"--only {name}: unknown experiment (apclab experiment --list: "
                              f"{', '.join(EXPERIMENTS)})")
    return [n for n in EXPERIMENTS if not only or n in only]


def check_counts(jobs: int, seeds: int | None) -> None:
    """--jobs and --seeds (None: the preset's default), by flag."""
    for flag, value in (("--jobs", jobs), ("--seeds", seeds)):
        if value is not None and value < 1:
            raise ApclabError(f"{flag}: must be >= 1, got {value}")


def check_out(out: Path, names: list[str]) -> None:
    """Refuse, before anything runs, an output directory reproduce could not write or would have to empty
    without knowing that it wrote it."""
    if (out / REPORT).is_dir():
        raise ApclabError(f"--out {out}: {out / REPORT} is a directory; the report is written there")
    if (out / RUN_RECORD).is_dir():
        raise ApclabError(f"--out {out}: {out / RUN_RECORD} is a directory; the run record is written there")
    for name in names:
        d = out / name
        if d.exists() and not d.is_dir():
            raise ApclabError(f"--out {out}: {d} exists and is not a directory")
        if d.is_dir() and any(d.iterdir()) and not (d / STAMP).is_file():
            raise ApclabError(f"--out {out}: {d} holds files not written by apclab reproduce (no {STAMP}); "
                              f"move them away or choose another --out")


def command(name: str, out: Path, preset: str, seeds: int = 1) -> str:
    """The command that regenerates one experiment's results on its own."""
    more = f" --seeds {seeds}" if seeds > 1 else ""
    return f"apclab experiment {name} --out {out / name} --preset {preset}{more}"


def one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def write_json(path: Path, obj: dict) -> None:
    atomic_write_text(path, strict_json(obj, indent=1, default=str))


"""`apclab reproduce`: every experiment of `apclab.experiments`, in order, into `OUT/<name>/`, then `OUT/index.html`.

An experiment whose results in OUT are *current* is skipped. Current means: `OUT/<name>/metrics.json` exists and
the stamp `OUT/<name>/reproduce.json` says the run that wrote it finished (`status: ok`) with the same key:
the preset, the resolved model config, the experiment's parameters, and the code version (apclab's version and a
hash of the package's files: every `.py` file and every asset such as the built-in rooms, as installed).

The stamp is written with `status: running` when an experiment starts and rewritten with `ok` or `failed`, its
wall time and the machine, only once it has finished. So a run killed half-way leaves `running`: the next run
with the same key continues in the same directory (training resumes from its checkpoints); a stamp of any other
key, or a failure, makes the next run start that experiment afresh in an emptied directory. A directory that
holds files but no stamp was not written by `reproduce`: it is refused, never emptied.

A failing experiment does not stop the others; it is recorded (error and traceback in its stamp) and shown as
failed in the report. Library code: no printing; the caller passes progress callbacks.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import platform
import shutil
import subprocess
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib import import_module
from pathlib import Path
from typing import Any

import apclab
from apclab.config import Config
from apclab.config import preset as preset_config
from apclab.data import atomic_write
from apclab.errors import ApclabError
from apclab.experiments import EXPERIMENTS, run_experiment

STAMP = "reproduce.json"  # in OUT/<name>/: the key and outcome of the run that wrote the results
RUN_RECORD = "reproduce.json"  # in OUT/: the last invocation (preset, selection, outcomes, machine, time)
REPORT = "index.html"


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
    stamp: dict | None = None  # OUT/<name>/reproduce.json as it stands after this invocation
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


def experiment_key(name: str, preset: str, cfg: Config, code: dict) -> dict:
    """What a run of `name` depends on, as JSON (tuples as lists): two runs with equal keys give equal results."""
    module = import_module(f"apclab.experiments.{EXPERIMENTS[name][0]}")
    key = {"experiment": name, "preset": preset, "config": dataclasses.asdict(cfg),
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


# --- the run --------------------------------------------------------------------------------------------------


def reproduce(out: str | Path, preset: str = "small", only: list[str] | None = None,
              progress_for: Callable[[str], Callable | None] = lambda name: None,
              done: Callable[[Outcome], None] = lambda outcome: None,
              log: Callable[[str], None] = lambda s: None, jobs: int = 1) -> Reproduction:
    """Run every experiment (or those in `only`) into `out/<name>/` unless current, then write `out/index.html`.

    `progress_for(name)` is called before an experiment runs and returns its progress callback (or None);
    `done(outcome)` after each selected experiment, run or skipped. Bad input (unknown names, an output
    directory that cannot be used) raises `ApclabError` before anything is written; a failing experiment
    does not: it is recorded and the next one runs. With `jobs` > 1, that many experiments run at once, each in
    a process of its own with one torch thread (no progress or log callbacks from those processes).
    """
    from apclab.report import write_report

    out = Path(out)
    if jobs < 1:
        raise ApclabError(f"--jobs: must be >= 1, got {jobs}")
    names = select(only)
    cfg = preset_config(preset)
    if out.exists() and not out.is_dir():
        raise ApclabError(f"--out {out}: exists and is not a directory")
    check_out(out, names)
    t0 = time.perf_counter()
    started = _now()
    code, host = code_version(), machine()
    outcomes: dict[str, Outcome] = {}
    out.mkdir(parents=True, exist_ok=True)
    interrupted = False
    try:
        if jobs > 1:
            _in_processes(out, names, preset, cfg, code, host, jobs, outcomes, done)
        for name in names:
            if name not in outcomes:
                outcomes[name] = _one(out, name, preset, cfg, code, host, progress_for, log)
                done(outcomes[name])
    except KeyboardInterrupt:  # the report still shows what finished; a rerun continues where this stopped
        interrupted = True
    for name in EXPERIMENTS:  # the unselected ones: their earlier results, where current, else `not run`
        if name not in outcomes:
            outcomes[name] = _earlier(out, name, preset, cfg, code, selected=name in names)
    result = Reproduction(out, preset, list(only or []), [outcomes[n] for n in EXPERIMENTS],
                          time.perf_counter() - t0, host, code, started, interrupted=interrupted)
    _write_json(out / RUN_RECORD, result.to_dict())
    result.report = write_report(result)
    if interrupted:
        raise KeyboardInterrupt
    return result


def _one(out: Path, name: str, preset: str, cfg: Config, code: dict, host: dict,
         progress_for: Callable[[str], Callable | None], log: Callable[[str], None]) -> Outcome:
    d = out / name
    try:
        key = experiment_key(name, preset, cfg, code)
    except Exception as e:  # noqa: BLE001 - an experiment that does not import is a failed experiment
        return Outcome(name, "failed", error=_one_line(e), stamp={"traceback": traceback.format_exc()})
    if is_current(d, key):
        stamp = read_stamp(d)
        return Outcome(name, "skipped", seconds=stamp.get("seconds"), stamp=stamp)
    stamp = read_stamp(d)
    if d.is_dir() and not (stamp and stamp.get("status") == "running" and stamp.get("key") == key):
        shutil.rmtree(d)  # results of another key, or a failure: start afresh (check_out made sure it is ours)
    d.mkdir(parents=True, exist_ok=True)
    resumed = (d / STAMP).is_file()
    _write_json(d / STAMP, {"status": "running", "key": key, "started": _now(), "machine": host})
    log(f"[reproduce] {name}: {'continuing' if resumed else 'running'} into {d}")
    t0 = time.perf_counter()
    try:
        run_experiment(name, d, cfg, preset, {}, progress=progress_for(name), log=log)
        status, error, tb = "ok", "", ""
    except Exception as e:  # noqa: BLE001 - recorded and shown as failed; the other experiments still run
        status, error, tb = "failed", _one_line(e), traceback.format_exc()
    seconds = time.perf_counter() - t0
    stamp = {"status": status, "key": key, "seconds": seconds, "finished": _now(), "machine": host,
             "resumed": resumed, "command": command(name, out, preset)}
    if status == "failed":
        stamp.update(error=error, traceback=tb)
    _write_json(d / STAMP, stamp)
    return Outcome(name, status, seconds=seconds, error=error, stamp=stamp)


def _one_thread() -> None:
    """Each process of `--jobs`: one torch thread, so that N processes share N cores without oversubscribing."""
    import torch

    os.environ["OMP_NUM_THREADS"] = "1"
    torch.set_num_threads(1)


def _no_progress(name: str) -> None:
    return None


def _quiet(s: str) -> None:
    return None


def _in_processes(out: Path, names: list[str], preset: str, cfg: Config, code: dict, host: dict, jobs: int,
                  outcomes: dict[str, Outcome], done: Callable[[Outcome], None]) -> None:
    """Run `names` in `jobs` worker processes (spawned: no forked torch state), recording each as it ends."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_one_thread)
    try:
        futures = {pool.submit(_one, out, n, preset, cfg, code, host, _no_progress, _quiet): n for n in names}
        for f in as_completed(futures):
            outcomes[futures[f]] = f.result()
            done(outcomes[futures[f]])
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _earlier(out: Path, name: str, preset: str, cfg: Config, code: dict, selected: bool) -> Outcome:
    """An experiment this invocation did not reach: shown with its earlier results where they are current."""
    d = out / name
    why = "interrupted before it ran" if selected else "not selected (--only)"
    try:
        key = experiment_key(name, preset, cfg, code)
    except Exception as e:  # noqa: BLE001
        return Outcome(name, "not run", error=_one_line(e), note=why)
    stamp = read_stamp(d)
    if is_current(d, key):
        return Outcome(name, "skipped", seconds=stamp.get("seconds"), stamp=stamp)
    if stamp and stamp.get("status") == "failed" and stamp.get("key") == key:
        return Outcome(name, "failed", seconds=stamp.get("seconds"), error=stamp.get("error", ""), stamp=stamp)
    if stamp and stamp.get("status") == "running" and stamp.get("key") == key:
        return Outcome(name, "not run", note="interrupted while it ran; the next run continues it in place")
    if stamp:
        why += f"; {d} holds results of another preset, config or code version"
    return Outcome(name, "not run", note=why)


def command(name: str, out: Path, preset: str) -> str:
    """The command that regenerates one experiment's results on its own."""
    return f"apclab experiment {name} --out {out / name} --preset {preset}"


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _write_json(path: Path, obj: dict) -> None:
    atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(obj, indent=1, default=str)))

"""`apclab reproduce`: every experiment of `apclab.experiments`, in order, into `OUT/<name>/`, then `OUT/index.html`.

An experiment whose results in OUT are *current* is skipped. Current means: `OUT/<name>/metrics.json` exists and
the stamp `OUT/<name>/stamp.json` says the run that wrote it finished (`status: ok`) with the same key:
the preset, the resolved model config, the experiment's parameters, and the code version (apclab's version and a
hash of the package's files: every `.py` file and every asset such as the built-in rooms, as installed).

The stamp is written with `status: running` when an experiment starts and rewritten with `ok` or `failed`, its
wall time and the machine, only once it has finished. So a run killed half-way leaves `running`: the next run
with the same key continues in the same directory (training resumes from its checkpoints); a stamp of any other
key, or a failure, makes the next run start that experiment afresh in an emptied directory. A directory that
holds files but no stamp was not written by `reproduce`: it is refused, never emptied.

Experiments that train the same gridworld model (the same rooms, walks, config and torch thread count) share one
training through `OUT/.models/<code>/` (experiments.common.train_rooms): the first trains it in its own `runs/`
and registers it there, the others link it into theirs, a process that asks while another trains it waits.
What earlier code made is removed.

A failing experiment does not stop the others; it is recorded (error and traceback in its stamp) and shown as
failed in the report. Library code: no printing; the caller passes progress callbacks.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import signal
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path

from apclab.config import Config
from apclab.config import preset as preset_config
from apclab.errors import ApclabError, Interrupted, Stopped
from apclab.experiments import EXPERIMENTS, run_experiment
from apclab.reproduce.records import (
    MODELS,
    RUN_RECORD,
    STAMP,
    Outcome,
    Reproduction,
    check_counts,
    check_out,
    code_version,
    command,
    default_seeds,
    experiment_key,
    is_current,
    machine,
    now,
    one_line,
    read_stamp,
    select,
    write_json,
)
from apclab.reproduce.report import write_report
from apclab.runloop import RunLock

# --- the run --------------------------------------------------------------------------------------------------


def reproduce(out: str | Path, preset: str = "small", only: list[str] | None = None,
              progress_for: Callable[[str], Callable | None] = lambda name: None,
              done: Callable[[Outcome], None] = lambda outcome: None,
              log: Callable[[str], None] = lambda s: None, jobs: int = 1, seeds: int | None = None) -> Reproduction:
    """Run every experiment (or those in `only`) into `out/<name>/` unless current, then write `out/index.html`.

    `progress_for(name)` is called before an experiment runs and returns its progress callback (or None);
    `done(outcome)` after each selected experiment, run or skipped. Bad input (unknown names, an output
    directory that cannot be used) raises `ApclabError` before anything is written; a failing experiment
    does not: it is recorded and the next one runs. With `jobs` > 1, that many experiments run at once, each in
    a process of its own with one torch thread (no progress or log callbacks from those processes). `seeds`
    training seeds per experiment (default: `default_seeds(preset)`).
    """
    out = Path(out)
    check_counts(jobs, seeds)
    seeds = default_seeds(preset) if seeds is None else seeds
    names = select(only)
    cfg = preset_config(preset)
    if out.exists() and not out.is_dir():
        raise ApclabError(f"--out {out}: exists and is not a directory")
    check_out(out, names)
    t0 = time.perf_counter()
    started = now()
    code, host = code_version(), machine()
    outcomes: dict[str, Outcome] = {}
    out.mkdir(parents=True, exist_ok=True)
    # one reproduce per OUT; SIGTERM stops it as Ctrl-C does
    with RunLock(out, "running reproduce into this directory"), _sigterm_interrupts():
        models = _shared_models(out, code)
        return _run(out, names, preset, cfg, code, host, only, progress_for, done, log, jobs, seeds, t0, started,
                    outcomes, models)


def _stop(signum, frame) -> None:
    raise Stopped(signum)  # SIGTERM as an interrupt that remembers its signal (the CLI exits 128 + signum)


@contextlib.contextmanager
def _sigterm_interrupts():
    """SIGTERM (a scheduler) raises KeyboardInterrupt in the main thread, as SIGINT does: the experiment running
    keeps its `running` stamp (and its checkpoints), the report is written, and the next run continues it."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    old = signal.signal(signal.SIGTERM, _stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _shared_models(out: Path, code: dict) -> Path:
    """`OUT/.models/<code>`: the models and collections experiments share (experiments.common.shared); what
    earlier code made is removed."""
    root = out / MODELS
    models = root / code["code_hash"][:16]
    if root.is_dir():
        for d in root.iterdir():
            if d != models:
                shutil.rmtree(d) if d.is_dir() else d.unlink()
    models.mkdir(parents=True, exist_ok=True)
    return models


def _run(out, names, preset, cfg, code, host, only, progress_for, done, log, jobs, seeds, t0, started, outcomes,
         models):
    interrupted: KeyboardInterrupt | None = None
    try:
        if jobs > 1:
            _in_processes(out, names, preset, cfg, code, host, jobs, outcomes, done, seeds, models)
        for name in names:
            if name not in outcomes:
                outcomes[name] = _one(out, name, preset, cfg, code, host, progress_for, log, seeds, models)
                done(outcomes[name])
    except KeyboardInterrupt as e:  # the report still shows what finished; a rerun continues where this stopped
        interrupted = e
    for name in EXPERIMENTS:  # the unselected ones: their earlier results, where current, else `not run`
        if name not in outcomes:
            outcomes[name] = _earlier(out, name, preset, cfg, code, selected=name in names, seeds=seeds)
    result = Reproduction(out, preset, list(only or []), [outcomes[n] for n in EXPERIMENTS],
                          time.perf_counter() - t0, host, code, started, interrupted=interrupted is not None)
    write_json(out / RUN_RECORD, result.to_dict())
    result.report = write_report(result)
    if interrupted is not None:
        raise interrupted
    return result


def _one(out: Path, name: str, preset: str, cfg: Config, code: dict, host: dict,
         progress_for: Callable[[str], Callable | None], log: Callable[[str], None], seeds: int = 1,
         models: Path | None = None) -> Outcome:
    d = out / name
    try:
        key = experiment_key(name, preset, cfg, code, seeds)
    except Exception as e:  # noqa: BLE001 - an experiment that does not import is a failed experiment
        return Outcome(name, "failed", error=one_line(e), stamp={"traceback": traceback.format_exc()})
    if is_current(d, key):
        stamp = read_stamp(d)
        return Outcome(name, "skipped", seconds=stamp.get("seconds"), stamp=stamp)
    stamp = read_stamp(d)
    if d.is_dir() and not (stamp and stamp.get("status") == "running" and stamp.get("key") == key):
        shutil.rmtree(d)  # results of another key, or a failure: start afresh (check_out made sure it is ours)
    d.mkdir(parents=True, exist_ok=True)
    resumed = (d / STAMP).is_file()
    write_json(d / STAMP, {"status": "running", "key": key, "started": now(), "machine": host})
    log(f"[reproduce] {name}: {'continuing' if resumed else 'running'} into {d}")
    t0 = time.perf_counter()
    try:
        run_experiment(name, d, cfg, preset, {}, progress=progress_for(name), log=log, seeds=seeds, models=models)
        status, error, tb = "ok", "", ""
    except Interrupted as e:  # training stopped by a signal, its checkpoint written: the stamp stays `running`
        raise Stopped(e.signum) from None
    except Exception as e:  # noqa: BLE001 - recorded and shown as failed; the other experiments still run
        if isinstance(e, OSError) and e.errno == errno.ENOSPC:  # not the experiment's failure: the stamp stays
            raise  # `running`, and a rerun with space continues it
        status, error, tb = "failed", one_line(e), traceback.format_exc()
    seconds = time.perf_counter() - t0
    stamp = {"status": status, "key": key, "seconds": seconds, "finished": now(), "machine": host,
             "resumed": resumed, "command": command(name, out, preset, seeds)}
    if status == "failed":
        stamp.update(error=error, traceback=tb)
    write_json(d / STAMP, stamp)
    return Outcome(name, status, seconds=seconds, error=error, stamp=stamp)


def _worker_init() -> None:
    """Each process of `--jobs`: one torch thread, so that N processes share N cores without oversubscribing; the
    SIGTERM the main process hands on stops it as in one process (training checkpoints, then the stamp stays
    `running`)."""
    import torch

    os.environ["OMP_NUM_THREADS"] = "1"
    torch.set_num_threads(1)
    signal.signal(signal.SIGTERM, _stop)


def _no_progress(name: str) -> None:
    return None


def _quiet(s: str) -> None:
    return None


def _in_processes(out: Path, names: list[str], preset: str, cfg: Config, code: dict, host: dict, jobs: int,
                  outcomes: dict[str, Outcome], done: Callable[[Outcome], None], seeds: int = 1,
                  models: Path | None = None) -> None:
    """Run `names` in `jobs` worker processes (spawned: no forked torch state), recording each as it ends."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_worker_init)
    try:
        futures = {pool.submit(_one, out, n, preset, cfg, code, host, _no_progress, _quiet, seeds, models): n
                   for n in names}
        for f in as_completed(futures):
            outcomes[futures[f]] = f.result()
            done(outcomes[futures[f]])
    except KeyboardInterrupt:  # hand the stop on: each worker checkpoints and ends, then the pool is shut down
        for p in multiprocessing.active_children():
            p.terminate()
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _earlier(out: Path, name: str, preset: str, cfg: Config, code: dict, selected: bool, seeds: int = 1) -> Outcome:
    """An experiment this invocation did not reach: shown with its earlier results where they are current."""
    d = out / name
    why = "interrupted before it ran" if selected else "not selected (--only)"
    try:
        key = experiment_key(name, preset, cfg, code, seeds)
    except Exception as e:  # noqa: BLE001
        return Outcome(name, "not run", error=one_line(e), note=why)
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


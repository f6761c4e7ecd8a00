"""The one run loop every trainer uses: resume, the metrics log, the progress callback, the non-finite and weight
checks, checkpoints and torch.distributed. A trainer (grid APC in training.py, the image model in
vision/training.py, the baselines' world models in experiments/baselines.py) supplies its model, its optimizer
and one update (`Trainer.step`); everything around the update is here, once.

The minibatch of update `k` is drawn by `batch_indices(seed, k, ...)`, a pure function of (seed, k), so a run
resumed from the checkpoint of update k draws exactly what the uninterrupted run would have drawn: resuming
loses nothing (tests/test_training.py, tests/test_reliability.py).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import shutil
import signal
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

import apclab
from apclab import distributed
from apclab.checkpoint import (
    CheckpointError,
    latest_checkpoint,
    latest_valid_checkpoint,
    list_checkpoints,
    load_optimizer,
    load_weights,
    read_state,
    save_checkpoint,
)
from apclab.config import Config, from_dict, to_toml
from apclab.errors import ApclabError, ApclabWarning, Interrupted
from apclab.fileio import strict_json

Progress = Callable[[int, int, dict], None]


class NumericalError(ApclabError):
    """A non-finite s2, loss or weight during training: the run stops before any checkpoint of it is written."""


def batch_indices(seed: int, step: int, n: int, batch: int) -> np.ndarray:
    """Episodes of update `step`: a pure function of (seed, step)."""
    return np.random.default_rng([seed, step]).choice(n, size=batch, replace=batch > n)


@dataclass
class StepResult:
    """What one update reports: its loss terms as floats (`loss` among them, the one that is checked and
    returned), and the s2 it inferred, if any, for the finiteness check."""

    values: dict[str, float]
    s2: torch.Tensor | None = None


class Trainer:
    """What a trainer supplies to `run`. Subclasses set the attributes and override `step`.

    kind: the dataset kind recorded in run.json and state.json (`episodes` for .npz datasets, `frames` for
    frames datasets); a checkpoint of another kind is refused on resume. `run_state` holds what a checkpoint
    must record to rebuild the model (sizes, label names, the dataset's hash and path).
    """

    kind: str = "episodes"
    model: torch.nn.Module
    opt: torch.optim.Optimizer
    cfg: Config
    updates: int  # updates of the whole run
    batch_size: int  # episodes per update (for the log's episode counts)
    data_hash: str = ""
    run_state: dict[str, Any]

    def step(self, step: int) -> StepResult:
        raise NotImplementedError

    def loaded(self) -> None:
        """Called once the weights are in place (a fresh or a resumed run), before the first update."""

    def finished(self) -> None:
        """Called after the last update of this call."""


def _step(line: str) -> float:
    """The step of a metrics.jsonl line; infinity (dropped on resume) for one a crash cut short or a hand
    damaged: the log is a record of the run, and the checkpoint, not the log, is what a run resumes from."""
    try:
        step = json.loads(line).get("step")
    except (ValueError, AttributeError):
        return math.inf
    return step if isinstance(step, int) and not isinstance(step, bool) else math.inf


class MetricsLog:
    """JSON lines on disk (the source of truth), TensorBoard optional; keys namespaced (`train/loss`)."""

    def __init__(self, path: Path, tensorboard: bool, resume_step: int):
        self.path = path
        if path.exists():  # drop lines past the checkpoint we resume from: no step logged twice
            keep = [ln for ln in path.read_text(errors="replace").splitlines() if _step(ln) <= resume_step]
            path.write_text("".join(ln + "\n" for ln in keep))
        self._tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(path.parent / "tensorboard"), purge_step=resume_step + 1)

    def log(self, step: int, values: dict[str, float]) -> None:
        with open(self.path, "a") as f:
            f.write(strict_json({"step": step, **values}) + "\n")
        if self._tb is not None:
            for k, v in values.items():
                self._tb.add_scalar(k, v, step)

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


@dataclass
class RunResult:
    model: torch.nn.Module
    step: int
    final_loss: float
    first_loss: float
    seconds: float
    extra: dict[str, Any] = field(default_factory=dict)


def check_resume(ckpt: Path | None, run_dir: Path, cfg: Config, resume: bool, data_hash: str = "",
                 kind: str = "episodes", state: dict | None = None) -> dict | None:
    """The state of the checkpoint `ckpt` that a run continues from (None: a fresh run). Refuses a run directory
    that holds a run without `resume`, and a checkpoint made with another config, dataset or kind of model."""
    if ckpt is None:
        return None
    if not resume:
        raise ApclabError(f"{run_dir}: already holds a run (checkpoint {ckpt.name}); pass --resume to continue "
                          f"it or choose another --out")
    state = read_state(ckpt) if state is None else state
    if state.get("dataset_kind", "episodes") != kind:
        raise CheckpointError(f"{ckpt / 'state.json'}: a run of the {_model_of(state.get('dataset_kind'))}, "
                              f"not of the {_model_of(kind)}")
    saved = from_dict(state["config"], source=str(ckpt / "state.json"))
    if saved != cfg:
        raise CheckpointError(f"{ckpt / 'state.json'}: the run was made with another config; resume with the "
                              f"same config (see {run_dir / 'config.toml'})")
    if state.get("dataset_hash") and data_hash and state["dataset_hash"] != data_hash:
        raise CheckpointError(f"{ckpt / 'state.json'}: the run was trained on another dataset "
                              f"(hash {state['dataset_hash'][:12]}, given {data_hash[:12]})")
    return state


def warn(message: str) -> None:
    """A warning the CLI prints as one line (`apclab: warning: ...`)."""
    warnings.warn(message, ApclabWarning, stacklevel=2)


def resume_point(run_dir: Path, cfg: Config, resume: bool, data_hash: str = "", kind: str = "episodes"
                 ) -> tuple[Path | None, dict | None]:
    """The newest valid checkpoint of `run_dir` to continue from and its state, or (None, None) for a fresh run.
    A damaged newer checkpoint (truncated weights, an edited state.json, a missing file) is passed over with a
    warning; a run directory whose checkpoints are all damaged is refused: nothing partial is ever loaded."""
    if not list_checkpoints(run_dir):
        return None, None
    if not resume:
        check_resume(latest_checkpoint(run_dir), run_dir, cfg, resume)
    found = latest_valid_checkpoint(run_dir, warn)
    ckpt, state = found if found is not None else (None, None)
    return ckpt, check_resume(ckpt, run_dir, cfg, resume, data_hash, kind, state)


def _model_of(kind: str | None) -> str:
    return "image model (frames dataset)" if kind == "frames" else "gridworld model (.npz dataset)"


def check_finite(step: int, loss: float, s2: torch.Tensor | None, run_dir: Path) -> None:
    """Stop at once on a non-finite s2 or loss of update `step`, naming it; the last good checkpoint stays."""
    if s2 is not None and not bool(torch.isfinite(s2).all()):
        bad = int((~torch.isfinite(s2).all(-1)).sum())
        _stop(f"s2 became non-finite (in {bad} of {len(s2)} episodes)", step, run_dir)
    if not math.isfinite(loss):
        _stop(f"loss became {loss}", step, run_dir)


def check_weights(step: int, model: torch.nn.Module, run_dir: Path) -> None:
    """Before a checkpoint: finite weights (an infinite gradient can spoil them while the loss was finite)."""
    bad = [n for n, p in model.named_parameters() if not bool(torch.isfinite(p).all())]
    if bad:
        _stop(f"weights became non-finite ({', '.join(bad)})", step, run_dir)


def _stop(fault: str, step: int, run_dir: Path) -> None:
    last = latest_checkpoint(run_dir)
    kept = f"last good checkpoint {last} kept" if last is not None else "no checkpoint was written yet"
    raise NumericalError(f"train: {fault} at update {step}; stopped, {kept}")


def _resume_point(run_dir: Path, cfg: Config, resume: bool, data_hash: str, kind: str,
                  ranks: distributed.Ranks | None) -> tuple[Path | None, dict | None]:
    """`resume_point`; under torch.distributed rank 0's choice, so that every rank loads the same checkpoint."""
    if ranks is None or ranks.world_size == 1:
        return resume_point(run_dir, cfg, resume, data_hash, kind)
    ckpt = resume_point(run_dir, cfg, resume, data_hash, kind)[0] if ranks.main else None
    step = torch.tensor([-1 if ckpt is None else int(ckpt.name.removeprefix("step-"))], device=ranks.device)
    dist.broadcast(step, src=0)
    if int(step) < 0:
        return None, None
    ckpt = run_dir / "checkpoints" / f"step-{int(step):08d}"
    return ckpt, check_resume(ckpt, run_dir, cfg, resume, data_hash, kind)


class RunLock:
    """One writer per run directory: an exclusive `flock` on `RUN/.lock`, which names the holder's pid. The
    kernel drops the lock when its process dies, so a lock left by a killed run never blocks a resume."""

    def __init__(self, run_dir: Path, doing: str = "training into this run directory", wait: bool = False):
        self.path = run_dir / ".lock"
        self.doing = doing
        self.wait = wait  # block until the holder ends instead of refusing
        self.fd: int | None = None

    def __enter__(self) -> RunLock:
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX if self.wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
                os.close(fd)
                raise ApclabError(f"{self.path.parent}: another apclab process (pid {holder}) is {self.doing}; "
                                  f"wait for it to end or choose another --out") from None
            try:  # the file may have been removed by its last holder between our open and our lock: retry
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self.fd = fd
        return self

    def __exit__(self, *exc) -> None:
        if self.fd is not None:
            self.path.unlink(missing_ok=True)
            os.close(self.fd)  # closing drops the lock
            self.fd = None


class _StopSignals:
    """SIGTERM and SIGINT (a scheduler, Ctrl-C) set a flag the loop reads between updates, in the main thread of a
    single process; the previous handlers come back at exit."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self, active: bool):
        self.active = active and threading.current_thread() is threading.main_thread()
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    def __enter__(self) -> _StopSignals:
        if self.active:
            for s in self.SIGNALS:
                self._old[s] = signal.signal(s, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        self.signum = signum

    def __exit__(self, *exc) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


def run(trainer: Trainer, run_dir: str | Path, *, resume: bool = False, progress: Progress | None = None,
        stop_after: int | None = None, ranks: distributed.Ranks | None = None) -> RunResult:
    """Train `trainer` into `run_dir`: from its newest valid checkpoint with `resume`, for at most `stop_after`
    updates of this call. `progress(step, total, {"loss": ...})` after every update (rank 0 only). Writes
    config.toml, run.json, metrics.jsonl and checkpoints/step-*/ (rank 0 only; every rank checks its weights),
    holding the run directory's lock. SIGTERM or SIGINT: a checkpoint at the update reached, then `Interrupted`.
    A resumed run that is already complete returns at once and writes nothing (`extra["already_complete"]`)."""
    run_dir = Path(run_dir)
    main = ranks is None or ranks.main
    made = main and not run_dir.exists()
    if main:
        run_dir.mkdir(parents=True, exist_ok=True)
    before = {p.name for p in run_dir.iterdir()} if main else set()
    lock = RunLock(run_dir) if main else contextlib.nullcontext()
    try:
        with lock:
            try:
                return _run(trainer, run_dir, resume, progress, stop_after, ranks, main)
            except BaseException:
                if main and not list_checkpoints(run_dir):  # stopped before its first checkpoint: nothing to
                    _remove_new(run_dir, before)  # resume from, so what this call wrote goes (config, log)
                raise
    finally:
        if made and run_dir.is_dir() and not any(run_dir.iterdir()):
            run_dir.rmdir()  # refused before anything was written: leave no empty directory behind


def _remove_new(run_dir: Path, before: set[str]) -> None:
    """Remove what is in `run_dir` but was not in `before` (its names), less the lock being held."""
    for p in run_dir.iterdir():
        if p.name not in before and p.name != ".lock":
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink(missing_ok=True)


def _run(trainer: Trainer, run_dir: Path, resume: bool, progress: Progress | None, stop_after: int | None,
         ranks: distributed.Ranks | None, main: bool) -> RunResult:
    cfg = trainer.cfg
    ckpt, state = _resume_point(run_dir, cfg, resume, trainer.data_hash, trainer.kind, ranks)
    start = 0
    total = trainer.updates
    if state is not None:
        start = int(state["step"])
        if start >= total:  # nothing to do: leave every file as it is
            load_weights(ckpt, trainer.model)
            trainer.model.eval()
            return RunResult(trainer.model, start, float("nan"), float("nan"), 0.0, {"already_complete": True})
        load_weights(ckpt, trainer.model)
        load_optimizer(ckpt, trainer.model, trainer.opt, state)
    trainer.loaded()
    processes = 1 if ranks is None else ranks.world_size
    run_state = {**trainer.run_state, "dataset_kind": trainer.kind}
    log = None
    if main:
        (run_dir / "config.toml").write_text(to_toml(cfg, trainer.kind))
        (run_dir / "run.json").write_text(json.dumps({**run_state, "apclab_version": apclab.__version__,
                                                      "processes": processes}, indent=1))
        log = MetricsLog(run_dir / "metrics.jsonl", cfg.train.tensorboard, start)
    end = total if stop_after is None else min(total, start + stop_after)
    b = trainer.batch_size
    t0 = tick = time.perf_counter()
    first, value = float("nan"), float("nan")
    # the log's current window (the loss terms summed since its last line): kept in a checkpoint that falls
    # inside a window, so a resumed run writes the lines an uninterrupted one does (but for episodes_per_s)
    window = (state or {}).get("log_window", {"n": 0, "sums": {}})
    sums, n_sum, n_here = dict(window["sums"]), int(window["n"]), 0

    def checkpoint(done: int) -> Path | None:
        check_weights(done, trainer.model, run_dir)  # on every rank: DDP keeps their weights equal
        if main:
            return save_checkpoint(run_dir, done, trainer.model, trainer.opt,
                                   {**run_state, "episodes": done * b, "processes": processes,
                                    "log_window": {"n": n_sum, "sums": sums}})
        return None

    try:
        with _StopSignals(active=ranks is None) as stop:
            for step in range(start, end):
                out = trainer.step(step)
                signum = stop.signum  # read once: a signal that comes later is seen after the next update
                value = out.values["loss"]
                done = step + 1
                check_finite(done, value, out.s2, run_dir)
                if step == start:
                    first = value
                for k, v in out.values.items():
                    sums[k] = sums.get(k, 0.0) + v
                n_sum += 1
                n_here += 1
                due = done % cfg.train.checkpoint_every == 0 or done == end
                if done % cfg.train.log_every == 0 or done == total:  # the same steps however often it stopped
                    now = time.perf_counter()
                    if log is not None:
                        log.log(done, {"episodes": done * b, **{f"train/{k}": v / n_sum for k, v in sums.items()},
                                       "train/episodes_per_s": n_here * b / max(now - tick, 1e-9)})
                    tick, sums, n_sum, n_here = now, {}, 0, 0
                kept = checkpoint(done) if due or signum else None
                if main and progress is not None:
                    progress(done, total, {"loss": value})
                if signum:
                    name = signal.Signals(signum).name
                    raise Interrupted(f"train: stopped by {name} at update {done} of {total}; checkpoint {kept} "
                                      f"kept; continue with the same command and --resume", signum)
        if ranks is not None:
            dist.barrier()  # on every rank, run returns once rank 0 has written the last checkpoint
    finally:
        if log is not None:
            log.close()
    trainer.finished()
    return RunResult(trainer.model, end, value, first, time.perf_counter() - t0)


def latest_run_state(run_dir: str | Path) -> tuple[Path, dict]:
    """A run directory's newest valid checkpoint and its recorded state; one error for a missing directory, none,
    or only damaged ones."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ApclabError(f"{run_dir}: no such run directory")
    found = latest_valid_checkpoint(run_dir, warn)  # a damaged newest one is passed over, with a warning
    if found is None:
        raise CheckpointError(f"{run_dir}: no checkpoint (checkpoints/step-*/) in this run directory")
    return found


def run_kind(run_dir: str | Path) -> str | None:
    """The dataset kind recorded in a run directory's run.json (None where there is none to read)."""
    try:
        return json.loads((Path(run_dir) / "run.json").read_text()).get("dataset_kind", "episodes")
    except (OSError, json.JSONDecodeError, AttributeError):
        return None


def load_model(run_dir: str | Path, kind: str, build: Callable[[Config, dict], torch.nn.Module]
               ) -> tuple[torch.nn.Module, Config, dict]:
    """The model of a run's latest checkpoint (`build(cfg, state)` makes it), its config and recorded state;
    a run of another kind, or a state.json without the fields `build` reads, is refused by name."""
    ckpt, state = latest_run_state(run_dir)
    if state.get("dataset_kind", "episodes") != kind:
        raise CheckpointError(f"{ckpt / 'state.json'}: a run of the {_model_of(state.get('dataset_kind'))}, "
                              f"not of the {_model_of(kind)}")
    try:
        cfg = from_dict(state["config"], source=str(ckpt / "state.json"))
        model = build(cfg, state)
    except KeyError as e:
        raise CheckpointError(f"{ckpt / 'state.json'}: missing field {e}") from None
    load_weights(ckpt, model)
    model.eval()
    return model, cfg, state




def training_dataset(run_dir: str | Path, state: dict, is_dataset: Callable[[Path], bool],
                     hash_of: Callable[[Path], str]) -> Path:
    """The dataset a run was trained on, as recorded in its state; refused by name if it is gone or has changed
    since (`evaluate` fits its room classifier on it)."""
    path = Path(state.get("dataset_path", ""))
    if not is_dataset(path):
        raise ApclabError(f"{run_dir}: its training dataset {path} is gone; room_accuracy needs it")
    if state.get("dataset_hash") and hash_of(path) != state["dataset_hash"]:
        raise ApclabError(f"{run_dir}: its training dataset {path} has changed since training "
                          f"(hash {hash_of(path)[:12]}, trained on {state['dataset_hash'][:12]})")
    return path

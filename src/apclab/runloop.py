"""The one run loop every trainer uses: resume, the metrics log, the progress callback, the non-finite and weight
checks, checkpoints and torch.distributed. A trainer (grid APC in training.py, the image model in
vision/training.py, the baselines' world models in experiments/baselines.py) supplies its model, its optimizer
and one update (`Trainer.step`); everything around the update is here, once.

The minibatch of update `k` is drawn by `batch_indices(seed, k, ...)`, a pure function of (seed, k), so a run
resumed from the checkpoint of update k draws exactly what the uninterrupted run would have drawn: resuming
loses nothing (tests/test_training.py, tests/test_reliability.py).
"""

from __future__ import annotations

import json
import math
import time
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
    load_optimizer,
    load_weights,
    read_state,
    save_checkpoint,
)
from apclab.config import Config, from_dict, to_toml
from apclab.errors import ApclabError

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


class MetricsLog:
    """JSON lines on disk (the source of truth), TensorBoard optional; keys namespaced (`train/loss`)."""

    def __init__(self, path: Path, tensorboard: bool, resume_step: int):
        self.path = path
        if path.exists():  # drop lines past the checkpoint we resume from: no step logged twice
            keep = [ln for ln in path.read_text().splitlines() if ln and json.loads(ln)["step"] <= resume_step]
            path.write_text("".join(ln + "\n" for ln in keep))
        self._tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(path.parent / "tensorboard"), purge_step=resume_step + 1)

    def log(self, step: int, values: dict[str, float]) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps({"step": step, **values}) + "\n")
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
                 kind: str = "episodes") -> dict | None:
    """The state of the checkpoint `ckpt` that a run continues from (None: a fresh run). Refuses a run directory
    that holds a run without `resume`, and a checkpoint made with another config, dataset or kind of model."""
    if ckpt is None:
        return None
    if not resume:
        raise ApclabError(f"{run_dir}: already holds a run (checkpoint {ckpt.name}); pass --resume to continue "
                          f"it or choose another --out")
    state = read_state(ckpt)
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


def _checkpoint_to_resume(run_dir: Path, ranks: distributed.Ranks | None) -> Path | None:
    """The latest checkpoint; under torch.distributed the one rank 0 sees, so that every rank loads the same."""
    ckpt = latest_checkpoint(run_dir)
    if ranks is None or ranks.world_size == 1:
        return ckpt
    step = torch.tensor([-1 if ckpt is None else int(ckpt.name.removeprefix("step-"))], device=ranks.device)
    dist.broadcast(step, src=0)
    return None if int(step) < 0 else run_dir / "checkpoints" / f"step-{int(step):08d}"


def run(trainer: Trainer, run_dir: str | Path, *, resume: bool = False, progress: Progress | None = None,
        stop_after: int | None = None, ranks: distributed.Ranks | None = None) -> RunResult:
    """Train `trainer` into `run_dir`: from its latest checkpoint with `resume`, for at most `stop_after` updates
    of this call. `progress(step, total, {"loss": ...})` after every update (rank 0 only). Writes config.toml,
    run.json, metrics.jsonl and checkpoints/step-*/ (rank 0 only; every rank checks its weights)."""
    run_dir = Path(run_dir)
    cfg = trainer.cfg
    main = ranks is None or ranks.main
    ckpt = _checkpoint_to_resume(run_dir, ranks)
    state = check_resume(ckpt, run_dir, cfg, resume, trainer.data_hash, trainer.kind)
    start = 0
    if state is not None:
        load_weights(ckpt, trainer.model)
        load_optimizer(ckpt, trainer.model, trainer.opt, state)
        start = int(state["step"])
    trainer.loaded()
    processes = 1 if ranks is None else ranks.world_size
    run_state = {**trainer.run_state, "dataset_kind": trainer.kind}
    log = None
    if main:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.toml").write_text(to_toml(cfg, trainer.kind))
        (run_dir / "run.json").write_text(json.dumps({**run_state, "apclab_version": apclab.__version__,
                                                      "processes": processes}, indent=1))
        log = MetricsLog(run_dir / "metrics.jsonl", cfg.train.tensorboard, start)
    total = trainer.updates
    end = total if stop_after is None else min(total, start + stop_after)
    b = trainer.batch_size
    t0 = tick = time.perf_counter()
    first, value, sums, n_sum = float("nan"), float("nan"), {}, 0
    try:
        for step in range(start, end):
            out = trainer.step(step)
            value = out.values["loss"]
            done = step + 1
            check_finite(done, value, out.s2, run_dir)
            if step == start:
                first = value
            for k, v in out.values.items():
                sums[k] = sums.get(k, 0.0) + v
            n_sum += 1
            if log is not None and (done % cfg.train.log_every == 0 or done == end):
                now = time.perf_counter()
                log.log(done, {"episodes": done * b, **{f"train/{k}": v / n_sum for k, v in sums.items()},
                               "train/episodes_per_s": n_sum * b / max(now - tick, 1e-9)})
                tick, sums, n_sum = now, {}, 0
            if done % cfg.train.checkpoint_every == 0 or done == end:
                check_weights(done, trainer.model, run_dir)  # on every rank: DDP keeps their weights equal
                if main:
                    save_checkpoint(run_dir, done, trainer.model, trainer.opt,
                                    {**run_state, "episodes": done * b, "processes": processes})
            if main and progress is not None:
                progress(done, total, {"loss": value})
        if ranks is not None:
            dist.barrier()  # on every rank, run returns once rank 0 has written the last checkpoint
    finally:
        if log is not None:
            log.close()
    trainer.finished()
    return RunResult(trainer.model, end, value, first, time.perf_counter() - t0)


def latest_run_state(run_dir: str | Path) -> tuple[Path, dict]:
    """A run directory's latest checkpoint and its recorded state; one error for a missing directory or none."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ApclabError(f"{run_dir}: no such run directory")
    ckpt = latest_checkpoint(run_dir)
    if ckpt is None:
        raise CheckpointError(f"{run_dir}: no checkpoint (checkpoints/step-*/) in this run directory")
    return ckpt, read_state(ckpt)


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

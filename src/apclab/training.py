"""Learning (eq. 3-4): infer s2 for a minibatch of episodes, freeze it, and train the hypernet and the
transition weights on the episodes' prediction errors with Adam.

    L_theta = sum_t ||s_hat_{t+1} - s_{t+1}||^2                                         (eq. 3)

The minibatch of update `k` is drawn by `np.random.default_rng([seed, k])`, so a run resumed from the
checkpoint of update k draws exactly what the uninterrupted run would have drawn: resuming loses nothing.
Under torch.distributed (distributed.py) every rank draws that same global minibatch and trains on its shard
of it through DistributedDataParallel; rank 0 alone writes files.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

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
from apclab.config import Config, from_dict, to_dict, to_toml
from apclab.data import Dataset
from apclab.errors import ApclabError
from apclab.inference import infer
from apclab.models.apc import APC


def to_tensors(ds: Dataset, idx: np.ndarray | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    obs = ds.obs if idx is None else ds.obs[idx]
    act = ds.actions if idx is None else ds.actions[idx]
    return torch.as_tensor(obs, dtype=torch.float32), torch.as_tensor(act, dtype=torch.int64)


def batch_indices(seed: int, step: int, n: int, batch: int) -> np.ndarray:
    """Episodes of update `step`: a pure function of (seed, step)."""
    return np.random.default_rng([seed, step]).choice(n, size=batch, replace=batch > n)


def episode_losses(model: APC, s2: torch.Tensor, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Eq. 3 with s2 frozen, one value per episode: (B,)."""
    pred, _ = model.predict(s2.detach(), obs[:, :-1], actions)
    return ((pred - obs[:, 1:]) ** 2).sum(-1).sum(-1)


def learning_loss(model: APC, s2: torch.Tensor, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Eq. 3 with s2 frozen, averaged over the episodes of the batch."""
    return episode_losses(model, s2, obs, actions).mean()


def train_step(model: APC, opt: torch.optim.Optimizer, cfg: Config, obs: torch.Tensor, actions: torch.Tensor):
    """One update: inference over the tau transitions (eq. 1-2), then learning (eq. 3-4). Returns the loss."""
    s2 = infer(model, obs, actions, cfg.inference)
    loss = learning_loss(model, s2, obs, actions)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return loss.detach(), s2


class _Learning(torch.nn.Module):
    """Eq. 3 as a module's forward: DistributedDataParallel syncs the gradients of what its forward computes
    (inference calls the model's methods directly and takes gradients for s2 only, which DDP never sees)."""

    def __init__(self, model: APC):
        super().__init__()
        self.model = model

    def forward(self, s2: torch.Tensor, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return episode_losses(self.model, s2, obs, actions)


def distributed_step(learner: DistributedDataParallel, model: APC, opt: torch.optim.Optimizer, cfg: Config,
                     obs: torch.Tensor, actions: torch.Tensor, ranks: distributed.Ranks, batch: int) -> torch.Tensor:
    """`train_step` on this rank's shard of a global batch of `batch` episodes; returns the global mean loss.

    DDP averages gradients over the N ranks, so each rank's loss is its episodes' sum times N / batch: the
    average is then the gradient of the mean over all `batch` episodes, whatever the shard sizes.
    """
    s2 = infer(model, obs, actions, cfg.inference)
    total = learner(s2, obs, actions).sum()
    opt.zero_grad(set_to_none=True)
    (total * (ranks.world_size / batch)).backward()
    opt.step()
    mean = total.detach() / batch
    dist.all_reduce(mean)  # sum of the shares: the mean over the global batch, the same on every rank
    return mean


def build(cfg: Config, obs_dim: int, n_actions: int) -> tuple[APC, torch.optim.Optimizer]:
    torch.manual_seed(cfg.train.seed)
    model = APC(cfg.model, obs_dim, n_actions)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.train.lr)
    return model, opt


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
class TrainResult:
    model: APC
    step: int
    final_loss: float
    first_loss: float
    seconds: float


def _run_state(cfg: Config, ds: Dataset, data_hash: str, data_path: str) -> dict:
    return {"config": to_dict(cfg), "dataset_hash": data_hash, "dataset_path": data_path,
            "obs_dim": ds.obs_dim, "n_actions": ds.n_actions, "tau": ds.tau, "label_names": ds.label_names}


def check_resume(ckpt: Path | None, run_dir: Path, cfg: Config, resume: bool, data_hash: str = "") -> dict | None:
    """The state of the checkpoint `ckpt` that a run continues from (None: a fresh run). Refuses a run directory
    that holds a run without `resume`, and a checkpoint made with another config or another dataset."""
    if ckpt is None:
        return None
    if not resume:
        raise ApclabError(f"{run_dir}: already holds a run (checkpoint {ckpt.name}); pass --resume to continue "
                          f"it or choose another --out")
    state = read_state(ckpt)
    saved = from_dict(state["config"], source=str(ckpt / "state.json"))
    if saved != cfg:
        raise CheckpointError(f"{ckpt / 'state.json'}: the run was made with another config; resume with the "
                              f"same config (see {run_dir / 'config.toml'})")
    if state.get("dataset_hash") and data_hash and state["dataset_hash"] != data_hash:
        raise CheckpointError(f"{ckpt / 'state.json'}: the run was trained on another dataset "
                              f"(hash {state['dataset_hash'][:12]}, given {data_hash[:12]})")
    return state


class NumericalError(ApclabError):
    """A non-finite s2, loss or weight during training: the run stops before any checkpoint of it is written."""


def check_finite(step: int, loss: float, s2: torch.Tensor | None, run_dir: Path) -> None:
    """Stop at once on a non-finite s2 or loss of update `step`, naming it; the last good checkpoint stays."""
    if s2 is not None and not bool(torch.isfinite(s2).all()):
        bad = int((~torch.isfinite(s2).all(-1)).sum())
        _stop(f"s2 became non-finite (in {bad} of {len(s2)} episodes)", step, run_dir)
    if not math.isfinite(loss):
        _stop(f"loss became {loss}", step, run_dir)


def check_weights(step: int, model: APC, run_dir: Path) -> None:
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


def train(
    ds: Dataset,
    cfg: Config,
    run_dir: str | Path,
    *,
    data_hash: str = "",
    data_path: str = "",
    resume: bool = False,
    progress: Callable[[int, int, dict], None] | None = None,
    stop_after: int | None = None,
    device: str | torch.device = "cpu",
) -> TrainResult:
    """Train on `ds` into `run_dir`; `progress(step, total, values)` is called after every update.

    In a process of an initialised torch.distributed group (`distributed.init`), this rank trains on its shard
    of every global batch through DDP on the group's device (`device` is then ignored); only rank 0 writes
    files and calls `progress`.
    """
    run_dir = Path(run_dir)
    ranks = distributed.current()
    main = ranks is None or ranks.main
    dev = ranks.device if ranks is not None else torch.device(device)
    if cfg.train.threads:
        torch.set_num_threads(cfg.train.threads)
    elif ranks is not None:
        torch.set_num_threads(distributed.threads_per_rank(ranks))
    ckpt = _checkpoint_to_resume(run_dir, ranks)
    state = check_resume(ckpt, run_dir, cfg, resume, data_hash)
    model, opt = build(cfg, ds.obs_dim, ds.n_actions)
    model.to(dev)
    start = 0
    if state is not None:
        load_weights(ckpt, model)
        load_optimizer(ckpt, model, opt, state)
        start = int(state["step"])
    learner = None
    if ranks is not None:  # built after loading: DDP starts every rank from rank 0's weights
        learner = DistributedDataParallel(_Learning(model), device_ids=[dev.index] if dev.type == "cuda" else None)
    processes = 1 if ranks is None else ranks.world_size
    run_state = _run_state(cfg, ds, data_hash, data_path)
    log = None
    if main:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.toml").write_text(to_toml(cfg))
        (run_dir / "run.json").write_text(json.dumps({**run_state, "apclab_version": apclab.__version__,
                                                      "processes": processes}, indent=1))
        log = MetricsLog(run_dir / "metrics.jsonl", cfg.train.tensorboard, start)
    total = cfg.train.updates
    end = total if stop_after is None else min(total, start + stop_after)
    b = cfg.train.batch_size
    t0 = time.perf_counter()
    tick, first_loss, loss_sum, n_sum = t0, float("nan"), 0.0, 0
    loss = torch.tensor(float("nan"))
    try:
        for step in range(start, end):
            idx = distributed.shard(batch_indices(cfg.train.seed, step, ds.n_episodes, b), ranks)
            obs, actions = (x.to(dev) for x in to_tensors(ds, idx))
            if learner is None:
                loss, s2 = train_step(model, opt, cfg, obs, actions)
            else:  # s2 stays on its rank; a non-finite s2 there shows in the all-reduced loss
                loss, s2 = distributed_step(learner, model, opt, cfg, obs, actions, ranks, b), None
            value = float(loss) / ds.tau  # per transition
            check_finite(step + 1, value, s2, run_dir)
            if step == start:
                first_loss = value
            loss_sum, n_sum = loss_sum + value, n_sum + 1
            done = step + 1
            if log is not None and (done % cfg.train.log_every == 0 or done == end):
                now = time.perf_counter()
                eps = n_sum * b / max(now - tick, 1e-9)
                log.log(done, {"episodes": done * b, "train/loss": loss_sum / n_sum, "train/episodes_per_s": eps})
                tick, loss_sum, n_sum = now, 0.0, 0
            if done % cfg.train.checkpoint_every == 0 or done == end:
                check_weights(done, model, run_dir)  # on every rank: DDP keeps their weights equal
                if main:
                    save_checkpoint(run_dir, done, model, opt, {**run_state, "episodes": done * b,
                                                                "processes": processes})
            if main and progress is not None:
                progress(done, total, {"loss": value})
        if ranks is not None:
            dist.barrier()  # on every rank, train returns once rank 0 has written the last checkpoint
    finally:
        if log is not None:
            log.close()
    return TrainResult(model, end, float(loss) / ds.tau, first_loss, time.perf_counter() - t0)


def latest_run_state(run_dir: str | Path) -> tuple[Path, dict]:
    """A run directory's latest checkpoint and its recorded state; one error for a missing directory or none."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ApclabError(f"{run_dir}: no such run directory")
    ckpt = latest_checkpoint(run_dir)
    if ckpt is None:
        raise CheckpointError(f"{run_dir}: no checkpoint (checkpoints/step-*/) in this run directory")
    return ckpt, read_state(ckpt)


def load_run(run_dir: str | Path) -> tuple[APC, Config, dict]:
    """The model of a run's latest checkpoint, its config and its recorded state."""
    ckpt, state = latest_run_state(run_dir)
    try:
        cfg = from_dict(state["config"], source=str(ckpt / "state.json"))
        model = APC(cfg.model, int(state["obs_dim"]), int(state["n_actions"]))
    except KeyError as e:
        raise CheckpointError(f"{ckpt / 'state.json'}: missing field {e}") from None
    load_weights(ckpt, model)
    model.eval()
    return model, cfg, state

"""Learning (eq. 3-4): infer s2 for a minibatch of episodes, freeze it, and train the hypernet and the
transition weights on the episodes' prediction errors with Adam.

    L_theta = sum_t ||s_hat_{t+1} - s_{t+1}||^2                                         (eq. 3)

`APCTrainer.step` is one such update; the run loop (runloop.py) does the rest: resume, logs, checkpoints, the
non-finite checks. Under torch.distributed (distributed.py) every rank draws the same global minibatch and trains
on its shard of it through DistributedDataParallel; rank 0 alone writes files.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from apclab import distributed
from apclab.collect import available_bytes
from apclab.config import Config, to_dict
from apclab.data import Dataset
from apclab.errors import ApclabError
from apclab.inference import infer
from apclab.models.apc import APC
from apclab.runloop import RunResult, StepResult, Trainer, batch_indices, load_model, run


def to_tensors(ds: Dataset, idx: np.ndarray | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    obs = ds.obs if idx is None else ds.obs[idx]
    act = ds.actions if idx is None else ds.actions[idx]
    return torch.as_tensor(obs, dtype=torch.float32), torch.as_tensor(act, dtype=torch.int64)


def episode_losses(model: APC, s2: torch.Tensor, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Eq. 3 with s2 frozen, one value per episode: (B,)."""
    pred, _ = model.predict(s2.detach(), obs[:, :-1], actions)
    return ((pred - obs[:, 1:]) ** 2).sum(-1).sum(-1)


def learning_loss(model: APC, s2: torch.Tensor, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Eq. 3 with s2 frozen, averaged over the episodes of the batch."""
    return episode_losses(model, s2, obs, actions).mean()


def train_step(model: APC, opt: torch.optim.Optimizer, cfg: Config, obs: torch.Tensor, actions: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """One update: inference over the tau transitions (eq. 1-2), then learning (eq. 3-4). Returns the loss
    (detached) and the inferred s2 (B, d)."""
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


def check_model_memory(cfg: Config, obs_dim: int, n_actions: int) -> None:
    """Refuse, before allocating it, a model whose basis of transition matrices (K x actions x n x n, with its
    gradient and Adam's two moments) would not fit in memory: a 200x200 room gives n = 40,000."""
    if cfg.model.variant != "basis":
        return
    need = 16 * cfg.model.n_basis * n_actions * obs_dim * obs_dim
    have = available_bytes()
    if need > have:
        raise ApclabError(f"model: the basis transition (model.n_basis {cfg.model.n_basis} x {n_actions} actions x "
                          f"{obs_dim} x {obs_dim} values per observation) needs about {need / 2**30:.1f} GiB with its "
                          f"gradient and Adam's moments, more than the {have / 2**30:.1f} GiB of memory available; "
                          f"use smaller rooms or fewer basis matrices")


def build(cfg: Config, obs_dim: int, n_actions: int) -> tuple[APC, torch.optim.Optimizer]:
    check_model_memory(cfg, obs_dim, n_actions)
    torch.manual_seed(cfg.train.seed)
    model = APC(cfg.model, obs_dim, n_actions)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.train.lr)
    return model, opt


class APCTrainer(Trainer):
    """Grid APC on a `Dataset`: each update infers s2 for `train.batch_size` episodes and learns (eq. 1-4)."""

    kind = "episodes"

    def __init__(self, ds: Dataset, cfg: Config, data_hash: str = "", data_path: str = "",
                 device: torch.device | None = None, ranks: distributed.Ranks | None = None):
        self.ds, self.cfg, self.data_hash, self.ranks = ds, cfg, data_hash, ranks
        self.device = device or torch.device("cpu")
        self.model, self.opt = build(cfg, ds.obs_dim, ds.n_actions)
        self.model.to(self.device)
        self.updates, self.batch_size = cfg.train.updates, cfg.train.batch_size
        self.run_state = {"config": to_dict(cfg), "dataset_hash": data_hash, "dataset_path": data_path,
                          "obs_dim": ds.obs_dim, "n_actions": ds.n_actions, "tau": ds.tau,
                          "label_names": ds.label_names}
        self.learner: DistributedDataParallel | None = None

    def loaded(self) -> None:
        if self.ranks is not None:  # built after loading: DDP starts every rank from rank 0's weights
            dev = self.device
            self.learner = DistributedDataParallel(_Learning(self.model),
                                                   device_ids=[dev.index] if dev.type == "cuda" else None)

    def step(self, step: int) -> StepResult:
        b = self.batch_size
        idx = distributed.shard(batch_indices(self.cfg.train.seed, step, self.ds.n_episodes, b), self.ranks)
        obs, actions = (x.to(self.device) for x in to_tensors(self.ds, idx))
        if self.learner is None:
            loss, s2 = train_step(self.model, self.opt, self.cfg, obs, actions)
        else:  # s2 stays on its rank; a non-finite s2 there shows in the all-reduced loss
            loss = distributed_step(self.learner, self.model, self.opt, self.cfg, obs, actions, self.ranks, b)
            s2 = None
        return StepResult({"loss": float(loss) / self.ds.tau}, s2)  # per transition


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
) -> RunResult:
    """Train on `ds` into `run_dir`; `progress(step, total, values)` is called after every update.

    In a process of an initialised torch.distributed group (`distributed.init`), this rank trains on its shard
    of every global batch through DDP on the group's device (`device` is then ignored); only rank 0 writes
    files and calls `progress`.
    """
    ranks = distributed.current()
    dev = ranks.device if ranks is not None else torch.device(device)
    if cfg.train.threads:
        torch.set_num_threads(cfg.train.threads)
    elif ranks is not None:
        torch.set_num_threads(distributed.threads_per_rank(ranks))
    trainer = APCTrainer(ds, cfg, data_hash, data_path, dev, ranks)
    return run(trainer, run_dir, resume=resume, progress=progress, stop_after=stop_after, ranks=ranks)


def load_run(run_dir: str | Path) -> tuple[APC, Config, dict]:
    """The model of a run's latest checkpoint, its config and its recorded state."""
    return load_model(run_dir, APCTrainer.kind,
                      lambda cfg, state: APC(cfg.model, int(state["obs_dim"]), int(state["n_actions"])))

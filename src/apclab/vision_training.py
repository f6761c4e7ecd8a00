"""Training the scaled APC image model (models/vision.py) on a frames dataset, single-step next-frame prediction.

Each update reads a minibatch of episodes from disk (frames.py streams them), infers s2 with the amortized
encoder from the episode's 24x24 frames, and descends

    L = mean_t ||x_hat_{t+1} - x_{t+1}||^2  +  lam ||s2||^2

(squared errors summed over each frame's pixels, averaged over frames and episodes: the first term is eq. 3 in
pixel space, through the decoder; the prior is eq. 1's, which keeps s2 near 0, where prediction-error
inference starts; with a per-pixel mean instead it would outweigh the errors and crush s2 to 0). Everything is
trained together by backpropagation: encoder, decoder, the s2 encoder, H and the RNN. The minibatch of update k
is drawn by `default_rng([seed, k])`, so a resumed run reads what the uninterrupted one would have read.
Checkpoints are the core's (checkpoint.py).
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

import apclab
from apclab.checkpoint import (
    CheckpointError,
    latest_checkpoint,
    load_optimizer,
    load_weights,
    save_checkpoint,
)
from apclab.config import Config, from_dict, to_dict, to_toml
from apclab.errors import ApclabError
from apclab.frames import FramesDataset
from apclab.models.vision import VisionAPC, frames_to_input
from apclab.training import MetricsLog, batch_indices, check_resume, latest_run_state

KIND = "frames"  # run.json's dataset kind: `apclab evaluate` dispatches on it


def device_of(name: str) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise ApclabError("--device cuda: no CUDA device is available to this torch build")
    if name not in ("cpu", "cuda"):
        raise ApclabError(f"--device: expected cpu or cuda, got {name!r}")
    return torch.device(name)


def load_batch(ds: FramesDataset, idx: np.ndarray, cfg: Config, device: torch.device):
    """Episodes idx from disk: x (B, T+1, 4, S, S) float in [0, 1], actions (B, T) int64, rooms (B, T+1)."""
    b = ds.read(idx)
    x = frames_to_input(torch.from_numpy(b["rgb"]), torch.from_numpy(b["depth"].astype(np.int32)),
                        cfg.vision.depth_max)
    return x.to(device), torch.from_numpy(b["actions"]).to(device), b["rooms"]


def losses(model: VisionAPC, cfg: Config, x: torch.Tensor, a: torch.Tensor) -> dict[str, torch.Tensor]:
    """The terms of the learning loss for a batch of episodes x (B, T+1, 4, S, S), a (B, T)."""
    s2 = model.infer_s2(x)  # (B, d), amortized
    pred = model.predict_frames(s2, x, a)  # (B, T, 4, S, S)
    out = {"pred": frame_sse(pred, x[:, 1:]).mean(), "prior": cfg.inference.lam * (s2**2).sum(-1).mean()}
    out["loss"] = out["pred"] + out["prior"]
    return out


def frame_sse(pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """||x_hat - x||^2 of each frame, summed over its 4 x S x S values as eq. 1 and 3 sum over the state:
    (..., 4, S, S) -> (...). Summed, not averaged, so that eq. 1's lam ||s2||^2 keeps the paper's weight."""
    return ((pred - true) ** 2).sum((-3, -2, -1))


def updates_for(cfg: Config, n_episodes: int) -> int:
    """Updates of a run: epochs x episodes / batch size, rounded up (a derived value, never a field)."""
    return max(1, math.ceil(cfg.vision.epochs * n_episodes / cfg.vision.batch_size))


@dataclass
class VisionTrainResult:
    model: VisionAPC
    step: int
    final_loss: float
    first_loss: float
    seconds: float


def build(cfg: Config, size: int, n_actions: int, device: torch.device):
    torch.manual_seed(cfg.train.seed)
    model = VisionAPC(cfg, size, n_actions).to(device)
    return model, torch.optim.Adam(model.parameters(), lr=cfg.train.lr)


def _run_state(cfg: Config, ds: FramesDataset, data_hash: str, data_path: str) -> dict:
    return {"config": to_dict(cfg), "dataset_kind": KIND, "dataset_hash": data_hash, "dataset_path": data_path,
            "size": ds.size, "n_actions": ds.n_actions, "tau": ds.tau, "label_names": ds.label_names}


def train_vision(
    ds: FramesDataset, cfg: Config, run_dir: str | Path, *, data_hash: str = "", data_path: str = "",
    resume: bool = False, device: str = "cpu", progress: Callable[[int, int, dict], None] | None = None,
    stop_after: int | None = None,
) -> VisionTrainResult:
    """Train the image model on `ds` into `run_dir`; `progress(step, total, values)` after every update."""
    run_dir = Path(run_dir)
    dev = device_of(device)
    if cfg.train.threads:
        torch.set_num_threads(cfg.train.threads)
    ckpt = latest_checkpoint(run_dir)
    state = check_resume(ckpt, run_dir, cfg, resume, data_hash)
    model, opt = build(cfg, ds.size, ds.n_actions, dev)
    start = 0
    if state is not None:
        if state.get("dataset_kind") != KIND:
            raise CheckpointError(f"{ckpt / 'state.json'}: not a run of the image model")
        load_weights(ckpt, model)
        load_optimizer(ckpt, model, opt, state)
        start = int(state["step"])
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.toml").write_text(to_toml(cfg))
    run_state = _run_state(cfg, ds, data_hash, data_path)
    (run_dir / "run.json").write_text(json.dumps({**run_state, "apclab_version": apclab.__version__}, indent=1))
    log = MetricsLog(run_dir / "metrics.jsonl", cfg.train.tensorboard, start)
    total = updates_for(cfg, ds.n_episodes)
    end = total if stop_after is None else min(total, start + stop_after)
    b = cfg.vision.batch_size
    t0 = tick = time.perf_counter()
    first, sums, n_sum, value = float("nan"), {}, 0, float("nan")
    model.train()
    try:
        for step in range(start, end):
            x, a, _ = load_batch(ds, batch_indices(cfg.train.seed, step, ds.n_episodes, b), cfg, dev)
            terms = losses(model, cfg, x, a)
            opt.zero_grad(set_to_none=True)
            terms["loss"].backward()
            opt.step()
            value = float(terms["loss"].detach())
            if not math.isfinite(value):
                raise ApclabError(f"train: loss became {value} at update {step + 1}; stopped, last good "
                                  f"checkpoint kept in {run_dir / 'checkpoints'}")
            if step == start:
                first = value
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
            n_sum += 1
            done = step + 1
            if done % cfg.train.log_every == 0 or done == end:
                now = time.perf_counter()
                log.log(done, {"episodes": done * b, **{f"train/{k}": v / n_sum for k, v in sums.items()},
                               "train/episodes_per_s": n_sum * b / max(now - tick, 1e-9)})
                tick, sums, n_sum = now, {}, 0
            if done % cfg.train.checkpoint_every == 0 or done == end:
                save_checkpoint(run_dir, done, model, opt, {**run_state, "episodes": done * b})
            if progress is not None:
                progress(done, total, {"loss": value})
    finally:
        log.close()
    model.eval()
    return VisionTrainResult(model, end, value, first, time.perf_counter() - t0)


def load_vision_run(run_dir: str | Path, device: str = "cpu") -> tuple[VisionAPC, Config, dict]:
    """The image model of a run's latest checkpoint, its config and its recorded state."""
    ckpt, state = latest_run_state(run_dir)
    if state.get("dataset_kind") != KIND:
        raise CheckpointError(f"{ckpt / 'state.json'}: not a run of the image model (trained on a .npz dataset)")
    try:
        cfg = from_dict(state["config"], source=str(ckpt / "state.json"))
        model = VisionAPC(cfg, int(state["size"]), int(state["n_actions"])).to(device_of(device))
    except KeyError as e:
        raise CheckpointError(f"{ckpt / 'state.json'}: missing field {e}") from None
    load_weights(ckpt, model)
    model.eval()
    return model, cfg, state


def is_vision_run(run_dir: str | Path) -> bool:
    p = Path(run_dir) / "run.json"
    try:
        return json.loads(p.read_text()).get("dataset_kind") == KIND
    except (OSError, json.JSONDecodeError):
        return False

"""Training the scaled APC image model (vision/model.py) on a frames dataset, single-step next-frame prediction.

Each update reads a minibatch of episodes from disk (frames.py streams them), infers s2 with the amortized
encoder from the episode's 24x24 frames (online with `vision.causal_s2`: s2_t from frames 0..t predicts
x_{t+1}), and descends

    L = mean_t ||x_hat_{t+1} - x_{t+1}||^2  +  lam ||s2||^2       (online: lam mean_t ||s2_t||^2)
        [+ w mean_t ||s_hat_{t+1} - sg(s_{t+1})||^2  with vision.latent_weight w > 0]
        [+ g c^2 mean_t ||grain_hat_{t+1} - grain(x_{t+1})||^2  with vision.grain_weight g > 0: the next frame's
           texture grain (`model.grain`, per cell of c x c pixels, c = vision.grain_cell) from [s_hat_{t+1}, e],
           c^2 so that each cell's error counts as the pixels it covers]
        [+ v VICReg(s2(x_0..x_{h-1}), s2(x_h..x_T)), h = (T+1) // 2,  with vision.vicreg_weight v > 0: the s2
           of the episode's two halves agree, and each dimension of it spreads over the batch (`vicreg`); with
           vision.vicreg_expander w > 0, on the two s2 through VICReg's expander (an MLP to w numbers) instead]
        [+ n VICReg(s2(x_0..x_T), s2(x'_0..x'_T))  with vision.neighbour_weight n > 0: x' a walk drawn from the
           vision.neighbours training walks whose colour histograms lie nearest x's (`colour_neighbours`: no model,
           no labels), so that walks that saw the same colours, not only the halves of one walk, share their s2]
        [+ c mean softmin_k ||s2(x_0..x_T) - mu_k||^2  with vision.cluster_weight c > 0: the whole walk's s2
           drawn to the nearest of K learned centres mu_k (`soft_kmeans`, K = vision.clusters, by default one per
           room), so that the walks of one room, not only the two halves of one walk, gather round one point]
        [+ r mean_t ||x_hat_{t+k} - x_{t+k}||^2  with vision.rollout_weight r > 0: x_hat_{t+k} imagined
           open-loop from frames 0..t under the taken actions, k = vision.rollout_steps, as `imagine` does]

(squared errors summed over each frame's pixels, averaged over frames and episodes: the first term is eq. 3 in
pixel space, through the decoder; the prior is eq. 1's, which keeps s2 near 0, where prediction-error
inference starts; with a per-pixel mean instead it would outweigh the errors and crush s2 to 0). Everything is
trained together by backpropagation: encoder, decoder, the s2 encoder, H and the RNN. The minibatch of update k
is drawn by `default_rng([seed, k])`, so a resumed run reads what the uninterrupted one would have read.
After the last update BatchNorm's running statistics are re-estimated with the final weights over
`vision.bn_batches` minibatches (`VisionTrainer.recalibrate`), and the last checkpoint holds them.
`VisionTrainer.step` is one update; the run loop (runloop.py) does the rest, as for grid APC.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from apclab.config import Config, ConfigError, to_dict
from apclab.errors import ApclabError
from apclab.runloop import RunResult, StepResult, Trainer, batch_indices, load_model, run, run_kind
from apclab.vision.frames import FramesDataset
from apclab.vision.model import VisionAPC, frames_to_input, grain, raw_features_of

KIND = "frames"  # run.json's dataset kind: `apclab evaluate` dispatches on it


def device_of(name: str) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise ApclabError("--device cuda: no CUDA device is available to this torch build")
    if name not in ("cpu", "cuda"):
        raise ApclabError(f"--device: expected cpu or cuda, got {name!r}")
    return torch.device(name)


def load_batch(ds: FramesDataset, idx: np.ndarray, cfg: Config, device: torch.device
               ) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
    """Episodes idx from disk: x (B, T+1, 4, S, S) float in [0, 1], actions (B, T) int64, rooms (B, T+1)."""
    b = ds.read(idx)
    x = frames_to_input(torch.from_numpy(b["rgb"]), torch.from_numpy(b["depth"]),
                        cfg.vision.depth_max)
    return x.to(device), torch.from_numpy(b["actions"]).to(device), b["rooms"]


def losses(model: VisionAPC, cfg: Config, x: torch.Tensor, a: torch.Tensor, near: torch.Tensor | None = None
           ) -> dict[str, torch.Tensor]:
    """The terms of the learning loss for a batch of episodes x (B, T+1, 4, S, S), a (B, T), and with
    `vision.neighbour_weight` a neighbour of each by colour, near (B, T+1, 4, S, S); in float32 when the
    forward pass ran under bf16 autocast."""
    w = cfg.vision.latent_weight
    s = model.encode(x if w else x[:, :-1])  # frame T's code only for the latent term's target
    causal, t = cfg.vision.causal_s2, a.shape[1]
    # each frame's context features once; frame T's only where they are read (by s2 of all frames, or the halves)
    whole = cfg.vision.vicreg_weight or cfg.vision.cluster_weight or cfg.vision.neighbour_weight or not causal
    f = model.context.features(model.context_input(x if whole else x[:, :t]))
    s2 = model.context.pooled_prefixes(f[:, :t]) if causal else model.context.pooled(f)  # (B, T, d) or (B, d)
    e = model.top_down(s2)
    hs = model.hidden(e, model.lower_inputs(s[:, : a.shape[1]], a))
    s_hat = torch.relu(model.W4(hs))
    pred, s2 = model.decode(s_hat, e).float(), s2.float()  # (B, T, 4, S, S)
    out = {"pred": frame_sse(pred, x[:, 1:]).mean(), "prior": cfg.inference.lam * (s2**2).sum(-1).mean()}
    out["loss"] = out["pred"] + out["prior"]
    if cfg.vision.grain_weight:
        out["grain"] = grain_error(model, cfg, s_hat, e, x[:, 1:]).mean()
        out["loss"] = out["loss"] + out["grain"]
    if cfg.vision.vicreg_weight:  # the s2 of frames 0..h-1 and of the rest: the room is what they share
        half = f.shape[1] // 2
        first, second = model.context.pooled(f[:, :half]), model.context.pooled(f[:, half:])
        if cfg.vision.vicreg_expander:  # each half through the expander, as VICReg's projector
            first, second = model.expander(first), model.expander(second)
        first, second = first.float(), second.float()
        out["vicreg"] = cfg.vision.vicreg_weight * vicreg(first, second)
        out["loss"] = out["loss"] + out["vicreg"]
    # the whole walk's s2, for the two terms that read it
    walk = model.context.pooled(f).float() if cfg.vision.neighbour_weight or cfg.vision.cluster_weight else None
    if cfg.vision.neighbour_weight and near is not None:  # a walk that saw the same colours: likely the same room
        other = model.context.pooled(model.context.features(model.context_input(near))).float()
        out["neighbour"] = cfg.vision.neighbour_weight * vicreg(walk, other)
        out["loss"] = out["loss"] + out["neighbour"]
    if cfg.vision.cluster_weight:  # the whole walk's s2 to its nearest centre: the rooms as round clusters
        out["cluster"] = cfg.vision.cluster_weight * soft_kmeans(walk, model.centres.float(),
                                                                 cfg.vision.cluster_temperature).mean()
        out["loss"] = out["loss"] + out["cluster"]
    if cfg.vision.rollout_weight:  # x_{t+k} imagined open-loop from frames 0..t, as `imagine` does
        k = cfg.vision.rollout_steps
        e_t = e if e.dim() == 3 else e[:, None].expand(-1, a.shape[1], -1)
        far = model.open_loop(e_t, s[:, : a.shape[1]], a, None if cfg.vision.rollout_reset else hs, (k,))[k]
        far = model.decode(far, e_t[:, : far.shape[1]]).float()
        out["rollout"] = cfg.vision.rollout_weight * frame_sse(far, x[:, k:]).mean()
        out["loss"] = out["loss"] + out["rollout"]
    if w:  # s_hat_{t+1} drawn to the code of the frame it predicts, so that a rollout can feed it back as s_t
        out["latent"] = w * ((s_hat.float() - s[:, 1:].detach().float()) ** 2).sum(-1).mean()
        out["loss"] = out["loss"] + out["latent"]
    return out


def grain_error(model: VisionAPC, cfg: Config, s_hat: torch.Tensor, e: torch.Tensor, x_next: torch.Tensor
                ) -> torch.Tensor:
    """g c^2 ||grain_hat - grain(x)||^2 of each predicted frame (B, T): the grain term of the loss and of eq. 1's
    error in prediction-error inference."""
    c = cfg.vision.grain_cell
    d = model.predict_grain(s_hat, e).float() - grain(x_next, c)
    return cfg.vision.grain_weight * c * c * (d * d).sum((-3, -2, -1))


def vicreg(a: torch.Tensor, b: torch.Tensor, gamma: float = 1.0, eps: float = 1e-4) -> torch.Tensor:
    """VICReg's loss (Bardes, Ponce, LeCun 2022, as its reference implementation computes it, coefficients
    25, 25, 1) on two views (B, d) of the same episodes: 25 x the mean squared difference (invariance),
    + 25 x the mean over views and dimensions of max(0, gamma - std over the batch) (each dimension spreads),
    + the squared off-diagonal covariances / d, summed over the views (dimensions uncorrelated). The last two
    keep s2 from using one or two of its dimensions."""
    d = a.shape[1]

    def spread(z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z = z - z.mean(0)
        c = (z.T @ z) / (z.shape[0] - 1)  # its diagonal: each dimension's variance
        variance = c.diagonal()
        return torch.relu(gamma - torch.sqrt(variance + eps)).mean(), (c.square().sum() - variance.square().sum()) / d

    (va, ca), (vb, cb) = spread(a), spread(b)
    return 25.0 * (a - b).square().mean() + 25.0 * (va + vb) / 2 + (ca + cb)


def soft_kmeans(z: torch.Tensor, centres: torch.Tensor, temperature: float) -> torch.Tensor:
    """Each point's soft minimum over the centres of its squared distance to them, (B, d), (K, d) -> (B,):
    -T log sum_k exp(-||z - mu_k||^2 / T) + T log K, which lies in [min_k ||z - mu_k||^2, that + T log K] and
    tends to k-means' distortion (what the evaluation's KMeans minimizes) as T -> 0. Its gradient draws each
    point to the centres in proportion to softmax_k(-||z - mu_k||^2 / T), and the centres to their points."""
    d2 = (z[:, None, :] - centres[None]).square().sum(-1)
    return temperature * (math.log(centres.shape[0]) - torch.logsumexp(-d2 / temperature, dim=1))


class _FrameSSE(torch.autograd.Function):
    """((pred - true)^2).sum over each frame, keeping only the difference for the backward pass (2 d g): three
    passes over the frames fewer than autograd's square, the same values and gradients bit for bit."""

    @staticmethod
    def forward(ctx, pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        d = pred - true
        ctx.save_for_backward(d)
        return (d * d).sum((-3, -2, -1))

    @staticmethod
    def backward(ctx, g: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None]:  # type: ignore[override]
        (d,) = ctx.saved_tensors
        grad = d * (2 * g)[..., None, None, None]
        return (grad if ctx.needs_input_grad[0] else None), (-grad if ctx.needs_input_grad[1] else None)


def frame_sse(pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """||x_hat - x||^2 of each frame, summed over its 4 x S x S values as eq. 1 and 3 sum over the state:
    (..., 4, S, S) -> (...). Summed, not averaged, so that eq. 1's lam ||s2||^2 keeps the paper's weight."""
    return _FrameSSE.apply(pred, true)


def updates_for(cfg: Config, n_episodes: int) -> int:
    """Updates of a run: epochs x episodes / batch size, rounded up (a derived value, never a field)."""
    return max(1, math.ceil(cfg.vision.epochs * n_episodes / cfg.vision.batch_size))


def build(cfg: Config, size: int, n_actions: int, device: torch.device) -> tuple[VisionAPC, torch.optim.Optimizer]:
    torch.manual_seed(cfg.train.seed)
    model = VisionAPC(cfg, size, n_actions).to(device)
    # fused: one kernel for all of the model's ~100 parameters instead of a dozen ops each (docs/performance.md)
    return model, torch.optim.Adam(model.parameters(), lr=cfg.train.lr, fused=device.type in ("cpu", "cuda"))


def raw_features(ds: FramesDataset, idx: np.ndarray, cfg: Config, chunk: int = 32) -> dict[str, np.ndarray]:
    """Two descriptions of episodes idx with no model in them, for the trivial baselines beside s2's scores:
    `first_frame`, frame 0's RGB area-averaged to `vision.low_res` (what the amortized encoder sees of it),
    (len(idx), 3 L L); `colours`, the histogram of the RGB colours of every pixel of every frame of the episode
    (`COLOUR_LEVELS` of vision/model.py a channel), each episode's summing to 1: what colours the walk saw, and
    how much of the view each filled, whatever the order and place, (len(idx), 512). `chunk` episodes a read."""
    parts = [raw_features_of(load_batch(ds, idx[i : i + chunk], cfg, torch.device("cpu"))[0], cfg.vision.low_res)
             for i in range(0, len(idx), chunk)]
    return {name: torch.cat([p[name] for p in parts]).numpy() for name in ("first_frame", "colours")}


def colour_neighbours(ds: FramesDataset, cfg: Config, k: int) -> np.ndarray:
    """For each episode of ds, the k others whose colour histograms (`raw_features`' `colours`: every pixel of
    every frame; no model, no labels) lie nearest by Euclidean distance, nearest first, ties by index: (N, k)."""
    n = ds.n_episodes
    if not 0 < k < n:
        raise ConfigError(f"vision.neighbours: {k} of a walk's {n - 1} others in {ds.path}; use 1 to {n - 1}")
    h = torch.from_numpy(raw_features(ds, np.arange(n), cfg)["colours"]).double()
    out = np.empty((n, k), np.int64)
    for i in range(0, n, 512):
        d = torch.cdist(h[i : i + 512], h)
        d[torch.arange(len(d)), torch.arange(i, i + len(d))] = math.inf  # not itself
        out[i : i + 512] = torch.sort(d, dim=1, stable=True).indices[:, :k].numpy()
    return out


class Minibatches(torch.utils.data.Dataset):
    """Minibatch k of a run as item k (x, a on the CPU; with a `colour_neighbours` table, also one neighbour of
    each episode, drawn by `default_rng([seed, k, 1])`), for a DataLoader whose workers read ahead."""

    def __init__(self, ds: FramesDataset, cfg: Config, batch_size: int, neighbours: np.ndarray | None = None):
        self.ds, self.cfg, self.batch_size, self.neighbours = ds, cfg, batch_size, neighbours

    def __len__(self) -> int:
        return updates_for(self.cfg, self.ds.n_episodes)

    def __getitem__(self, k: int) -> tuple[torch.Tensor, ...]:
        idx = batch_indices(self.cfg.train.seed, k, self.ds.n_episodes, self.batch_size)
        x, a, _ = load_batch(self.ds, idx, self.cfg, torch.device("cpu"))
        if self.neighbours is None:
            return x, a
        pick = np.random.default_rng([self.cfg.train.seed, k, 1]).integers(self.neighbours.shape[1], size=len(idx))
        return x, a, load_batch(self.ds, self.neighbours[idx, pick], self.cfg, torch.device("cpu"))[0]


class VisionTrainer(Trainer):
    """The image model on a `FramesDataset`: each update reads `vision.batch_size` episodes from disk (or
    takes them from `vision.loader_workers` DataLoader workers, which read the next ones meanwhile: the same
    minibatches, as update k's is a function of k) and descends the learning loss (`losses`), under bf16
    autocast with `vision.bf16`."""

    kind = KIND

    def __init__(self, ds: FramesDataset, cfg: Config, data_hash: str = "", data_path: str = "",
                 device: torch.device | None = None):
        if cfg.vision.rollout_weight and cfg.vision.rollout_steps > ds.tau:
            raise ConfigError(f"vision.rollout_steps: {cfg.vision.rollout_steps} is longer than the dataset's "
                              f"episodes ({ds.tau} transitions)")
        if cfg.vision.cluster_weight and not cfg.vision.clusters:  # one centre per room, as run.json records
            cfg = replace(cfg, vision=replace(cfg.vision, clusters=max(2, len(ds.label_names))))
        self.ds, self.cfg, self.data_hash = ds, cfg, data_hash
        self.device = device or torch.device("cpu")
        self.model, self.opt = build(cfg, ds.size, ds.n_actions, self.device)
        self.neighbours = colour_neighbours(ds, cfg, cfg.vision.neighbours) if cfg.vision.neighbour_weight else None
        self.updates, self.batch_size = updates_for(cfg, ds.n_episodes), cfg.vision.batch_size
        self.run_state = {"config": to_dict(cfg), "dataset_hash": data_hash, "dataset_path": data_path,
                          "size": ds.size, "n_actions": ds.n_actions, "tau": ds.tau, "label_names": ds.label_names}

    def loaded(self) -> None:
        self.model.train()
        self._batches, self._next = None, -1

    def finished(self) -> None:
        self.model.eval()
        self._batches = None  # the DataLoader's workers stop

    def _batch(self, step: int) -> tuple[torch.Tensor, ...]:
        workers = self.cfg.vision.loader_workers
        minibatches = Minibatches(self.ds, self.cfg, self.batch_size, self.neighbours)
        if not workers:
            batch = minibatches[step]
        else:
            if self._batches is None or self._next != step:  # first update of this call: workers from here on
                self._batches = iter(torch.utils.data.DataLoader(
                    minibatches, batch_size=None, num_workers=workers, sampler=range(step, self.updates),
                    pin_memory=self.device.type == "cuda"))
            batch = next(self._batches)
            self._next = step + 1
        return tuple(t.to(self.device, non_blocking=True) for t in batch)

    def step(self, step: int) -> StepResult:
        batch = self._batch(step)
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.cfg.vision.bf16):
            terms = losses(self.model, self.cfg, *batch)
        self.opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        self.opt.step()
        if step == self.updates - 1:  # in the last update, so that its checkpoint holds the statistics
            self.recalibrate()
        return StepResult({k: float(v.detach()) for k, v in terms.items()})

    def recalibrate(self) -> None:
        """BatchNorm's running statistics re-estimated with the final weights: reset, then the plain average of
        the batch statistics of `vision.bn_batches` minibatches (drawn as updates past the last would be),
        forward passes in training mode without gradients. Training's own running averages (momentum 0.1)
        weigh the last ten or so minibatches of 16 episodes, of weights still moving: noisy enough to move
        held-out PSNR by 1.3 dB between training seeds (docs/experiments/home-clusters.md)."""
        norms = [m for m in self.model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
        if not norms or not self.cfg.vision.bn_batches:
            return
        momenta = [m.momentum for m in norms]
        for m in norms:
            m.reset_running_stats()
            m.momentum = None  # a cumulative average: each minibatch weighs the same
        minibatches = Minibatches(self.ds, self.cfg, self.batch_size)
        try:
            with torch.no_grad(), torch.autocast(self.device.type, dtype=torch.bfloat16,
                                                 enabled=self.cfg.vision.bf16):
                for j in range(self.cfg.vision.bn_batches):
                    x, a = minibatches[self.updates + j]  # no neighbours: they feed no BatchNorm
                    losses(self.model, self.cfg, x.to(self.device), a.to(self.device))
        finally:
            for m, momentum in zip(norms, momenta, strict=True):
                m.momentum = momentum


def train_vision(
    ds: FramesDataset, cfg: Config, run_dir: str | Path, *, data_hash: str = "", data_path: str = "",
    resume: bool = False, device: str = "cpu", progress: Callable[[int, int, dict], None] | None = None,
    stop_after: int | None = None,
) -> RunResult:
    """Train the image model on `ds` into `run_dir`; `progress(step, total, values)` after every update."""
    dev = device_of(device)
    if cfg.train.threads:
        torch.set_num_threads(cfg.train.threads)
    trainer = VisionTrainer(ds, cfg, data_hash, data_path, dev)
    return run(trainer, run_dir, resume=resume, progress=progress, stop_after=stop_after)


def load_vision_run(run_dir: str | Path, device: str = "cpu") -> tuple[VisionAPC, Config, dict]:
    """The image model of a run's latest checkpoint, its config and its recorded state."""
    dev = device_of(device)
    return load_model(run_dir, KIND, lambda cfg, state: VisionAPC(cfg, int(state["size"]),
                                                                  int(state["n_actions"])).to(dev))


def is_vision_run(run_dir: str | Path) -> bool:
    return run_kind(run_dir) == KIND

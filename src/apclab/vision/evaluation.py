"""Metrics of a trained image model on held-out episodes: s2 by room, next-frame PSNR against copying the last frame,
and amortized inference of s2 against inference by prediction errors (eq. 1-2) on the same model.

PSNR is `10 log10(1 / MSE)` with the MSE pooled over every predicted frame and pixel of the episodes (frames in
[0, 1]); pooling keeps it finite when a frame does not change (the agent walking into a wall).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from apclab.analysis import cluster_scores, knn_accuracy
from apclab.config import Config
from apclab.errors import ApclabError
from apclab.vision.frames import FramesDataset
from apclab.vision.model import VisionAPC
from apclab.vision.training import frame_sse, load_batch

CHUNK = 32  # episodes evaluated at once: bounds memory


def infer_s2_by_errors(model: VisionAPC, cfg: Config, x: torch.Tensor, a: torch.Tensor, steps: int | None = None):
    """Eq. 1-2 on the image model: s2 from 0, `steps` Adam steps at rate eta on each episode's next-frame
    error (per frame summed over pixels, averaged over the transitions) + lam ||s2||^2, the model frozen.
    x (B, T+1, 4, S, S), a (B, T) -> s2 (B, d).

    The batch loss is the sum of the episodes' losses, Adam is elementwise and the model runs in eval mode, so
    each episode's s2 follows the path it would follow alone."""
    steps = cfg.vision.pe_steps if steps is None else steps
    was_training = model.training
    model.eval()  # BatchNorm's running statistics: each episode's s2 independent of the others in the batch
    with torch.no_grad():
        s = model.encode(x)
        u = model.lower_inputs(s[:, :-1], a)  # does not depend on s2: computed once
    s2 = torch.zeros(x.shape[0], model.d, device=x.device, requires_grad=True)
    ic = cfg.inference
    opt = torch.optim.Adam([s2], lr=ic.eta, betas=(ic.adam_beta1, ic.adam_beta2), eps=ic.adam_eps)
    for p in model.parameters():
        p.requires_grad_(False)
    try:
        for _ in range(steps):
            with torch.enable_grad():
                e = model.top_down(s2)
                pred = model.decode(model.unroll(e, u)[0], e)
                err = frame_sse(pred, x[:, 1:]).mean(1)  # (B,): eq. 1 over the episode's transitions
                loss = (err + ic.lam * (s2**2).sum(-1)).sum()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    finally:
        for p in model.parameters():
            p.requires_grad_(True)
        model.train(was_training)
    return s2.detach()


def psnr(mse: float) -> float:
    return float("inf") if mse <= 0 else 10.0 * math.log10(1.0 / mse)


class _Pool:
    """Sums of squared errors and counts, RGB and depth apart."""

    def __init__(self):
        self.sq = {"rgb": 0.0, "depth": 0.0}
        self.n = {"rgb": 0, "depth": 0}

    def add(self, pred: torch.Tensor, true: torch.Tensor) -> None:
        err = (pred - true) ** 2  # (..., 4, S, S)
        self.sq["rgb"] += float(err[..., :3, :, :].sum())
        self.n["rgb"] += err[..., :3, :, :].numel()
        self.sq["depth"] += float(err[..., 3, :, :].sum())
        self.n["depth"] += err[..., 3, :, :].numel()

    def psnr(self, part: str) -> float:
        return psnr(self.sq[part] / max(self.n[part], 1))


@torch.no_grad()
def amortized_s2(model: VisionAPC, cfg: Config, ds: FramesDataset, idx: np.ndarray, device: str = "cpu"):
    """s2 of episodes idx from the amortized encoder: (len(idx), d)."""
    out = []
    for i in range(0, len(idx), CHUNK):
        x, _, _ = load_batch(ds, idx[i : i + CHUNK], cfg, torch.device(device))
        out.append(model.infer_s2(x).cpu())
    return torch.cat(out).numpy()


def pe_s2(model: VisionAPC, cfg: Config, ds: FramesDataset, idx: np.ndarray, device: str = "cpu"):
    """s2 of episodes idx by prediction-error inference: (len(idx), d)."""
    out = []
    for i in range(0, len(idx), CHUNK):
        x, a, _ = load_batch(ds, idx[i : i + CHUNK], cfg, torch.device(device))
        out.append(infer_s2_by_errors(model, cfg, x, a).cpu())
    return torch.cat(out).numpy()


@torch.no_grad()
def predict_frames(model: VisionAPC, s2: torch.Tensor, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """x_hat_{t+1} for every transition, teacher-forced: (B, T, 4, S, S)."""
    return model.predict_frames(s2, x, a)


def evaluate_vision(model: VisionAPC, cfg: Config, train_ds: FramesDataset, ds: FramesDataset, *,
                    episodes: int | None = None, reference: int | None = None, prediction_errors: bool = True,
                    device: str = "cpu", s2_out: dict | None = None) -> dict[str, float]:
    """The metrics of docs/experiments/home-clusters.md on the first `episodes` episodes of `ds`, with the kNN
    room classifier fit on the first `reference` episodes of `train_ds`. `s2_out`, if given, receives the
    held-out episodes' s2 (`amortized`, and `pe` with `prediction_errors`)."""
    if ds.size != model.size or ds.n_actions != model.n_actions:
        raise ApclabError(f"{ds.path}: frames of {ds.size}x{ds.size} and {ds.n_actions} actions; the model was "
                          f"trained on {model.size}x{model.size} and {model.n_actions}")
    if ds.label_names != train_ds.label_names:
        raise ApclabError(f"{ds.path}: rooms {ds.label_names}, the model was trained on {train_ds.label_names}")
    n = ds.n_episodes if episodes is None else min(episodes, ds.n_episodes)
    r = min(cfg.eval.reference_episodes if reference is None else reference, train_ds.n_episodes)
    idx, ref = np.arange(n), np.arange(r)
    labels, ref_labels = ds.labels[idx], train_ds.labels[ref]
    dev = torch.device(device)
    model.eval()
    s2 = amortized_s2(model, cfg, ds, idx, device)
    pools = {k: _Pool() for k in ("model", "copy", "other", "pe")}
    s2_pe, left = [], 0
    for i in range(0, n, CHUNK):
        x, a, rooms = load_batch(ds, idx[i : i + CHUNK], cfg, dev)
        left += int((rooms != rooms[:, :1]).any(1).sum())
        z = torch.as_tensor(s2[i : i + CHUNK], device=dev)
        pools["model"].add(predict_frames(model, z, x, a), x[:, 1:])
        pools["copy"].add(x[:, :-1], x[:, 1:])
        if len(z) > 1:  # s2 of the next episode, which starts in another room (episode i starts in i % rooms)
            pools["other"].add(predict_frames(model, z.roll(-1, 0), x, a), x[:, 1:])
        if prediction_errors:
            zp = infer_s2_by_errors(model, cfg, x, a)
            s2_pe.append(zp.cpu().numpy())
            pools["pe"].add(predict_frames(model, zp, x, a), x[:, 1:])
    ref_s2 = amortized_s2(model, cfg, train_ds, ref, device)
    k = cfg.eval.knn_k
    m: dict[str, float] = {"n_episodes": n, "n_reference_episodes": r,
                           "room_accuracy": knn_accuracy(ref_s2, ref_labels, s2, labels, k)}
    m.update(cluster_scores(s2, labels))
    m.update({"psnr_model": pools["model"].psnr("rgb"), "psnr_copy_last_frame": pools["copy"].psnr("rgb"),
              "psnr_model_depth": pools["model"].psnr("depth"),
              "psnr_copy_last_frame_depth": pools["copy"].psnr("depth"),
              "psnr_model_other_room_s2": pools["other"].psnr("rgb"),
              "share_episodes_leaving_start_room": left / n})
    if s2_out is not None:
        s2_out["amortized"] = s2
    if prediction_errors:
        pe = np.concatenate(s2_pe)
        if s2_out is not None:
            s2_out["pe"] = pe
        ref_pe = pe_s2(model, cfg, train_ds, ref, device)
        pe_scores = cluster_scores(pe, labels)
        m.update({"room_accuracy_pe": knn_accuracy(ref_pe, ref_labels, pe, labels, k), "ari_pe": pe_scores["ari"],
                  "silhouette_pe": pe_scores["silhouette"], "psnr_model_pe": pools["pe"].psnr("rgb")})
    return m

"""`home-clusters` (paper Fig. 4, Sec. III-D): scaled APC on the egocentric 3D home.

Collects random-policy episodes in a home (MiniWorld, standing in for Habitat), trains the image model (residual
autoencoder, RNN with top-down embedding, amortized s2 encoder, s2 inferred online) on single-step next-frame
prediction, then on held-out episodes: predicted next frames beside the truth for two rooms (Fig. 4A), 2-D and
3-D PCA of s2 by room (Fig. 4B), ari / room_accuracy of s2 by room, psnr_causal (s2 from the frames seen so
far) and psnr_in_sample against psnr_copy_last_frame, open-loop rollouts of k steps against copying frame t,
and the same s2 metrics for inference by prediction errors (eq. 1-2) on the same model, from 0 and from the
amortized guess.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from apclab import collect
from apclab.envs.egocentric import TURN_DEGREES, check_turn
from apclab.experiments.common import Context, digest, shared, write_results
from apclab.vision.evaluation import evaluate_vision
from apclab.vision.frames import FramesDataset, is_frames_dataset, open_frames
from apclab.vision.training import load_batch, train_vision

NAME = "home-clusters"
MODEL_KIND = "frames"  # the image model: a --set key it never reads is refused (config.NOT_READ_BY)
CLAIM = ("Paper Fig. 4: trained on next-frame prediction alone, the scaled APC model's amortized s2 forms one "
         "cluster per room of an egocentric 3D home, and its predicted frames beat copying the last frame.")


@dataclass(frozen=True)
class Params:
    home: str = "builtin"  # a home file, or `builtin`
    tau: int = 10
    train_episodes: int = 5000  # 1.05 GiB of frames: more than is ever held in memory
    eval_episodes: int = 400  # held-out episodes (another seed)
    reference: int = 400  # training episodes whose s2 fit the kNN room classifier
    pe_episodes: int = 100  # held-out (and reference) episodes for prediction-error inference
    workers: int = 2
    seed: int = 0
    device: str = "cpu"  # where the image model trains and is evaluated: cpu or cuda
    turn_degrees: float = TURN_DEGREES  # how far a turn action turns (MiniWorld's step), in every episode collected

    def __post_init__(self):  # checked when `--set exp.turn_degrees=...` is applied, before anything is written
        check_turn(self.turn_degrees, "--set exp.turn_degrees")


def params_for(preset: str) -> Params:
    if preset == "debug":
        return Params(tau=4, train_episodes=40, eval_episodes=20, reference=20, pe_episodes=10, workers=1)
    return Params()


def _dataset(ctx: Context, name: str, p: Params, episodes: int, seed: int) -> FramesDataset:
    """Collect once; a later run of the experiment with the same parameters reuses the dataset. With
    `ctx.models` (reproduce), the seeds share one collection (common.shared)."""
    from apclab.envs.homes import load_home

    path = ctx.out / "data" / f"{name}.frames"
    home = None if p.home == "builtin" else p.home
    text = load_home(home).text

    def made(d: Path) -> bool:
        return _is_current(d, episodes, p.tau, seed, text, p.turn_degrees)

    what = {"frames": name, "home": text, "episodes": episodes, "tau": p.tau, "seed": seed}
    if p.turn_degrees != TURN_DEGREES:  # the default turn keeps the key the collections always had
        what["turn_degrees"] = p.turn_degrees
    key = digest(what)
    with shared(ctx.models, key, path, made):
        if not made(path):
            _collect(ctx, name, p, home, episodes, seed, path)
    return open_frames(path)


def _is_current(path: Path, episodes: int, tau: int, seed: int, home_text: str, turn_degrees: float) -> bool:
    if not is_frames_dataset(path):
        return False
    ds = open_frames(path)
    turned = ds.meta.get("turn_degrees", TURN_DEGREES)  # absent: the default turn
    return (ds.n_episodes, ds.tau, ds.meta.get("seed"), ds.meta.get("home"), turned) == \
        (episodes, tau, seed, home_text, turn_degrees)


def _collect(ctx: Context, name: str, p: Params, home: str | None, episodes: int, seed: int, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    ctx.log(f"[{NAME}] collecting {episodes} episodes of tau = {p.tau} in {p.home} ({p.workers} workers)")
    r = collect.home(home, episodes, p.tau, path, seed=seed, workers=p.workers, turn_degrees=p.turn_degrees)
    ctx.timings[f"collect_{name}_seconds"] = r.seconds
    ctx.timings[f"collect_{name}_frames_per_s"] = r.frames_per_s


def _figure_predictions(model, cfg, ev: FramesDataset, path: Path, steps: int = 6) -> None:
    """Fig. 4A: for two rooms, ground-truth next frames and the predicted ones (s2_t from frames 0..t), RGB and
    depth."""
    import matplotlib.pyplot as plt

    rooms = [0, 1]
    idx = np.array(rooms)  # episode i starts in room i % n_rooms
    x, a, _ = load_batch(ev, idx, cfg, torch.device("cpu"))
    with torch.no_grad():
        pred = model.predict_frames_causal(x, a)[0]
    steps = min(steps, ev.tau)
    fig, axes = plt.subplots(4 * len(rooms), steps, figsize=(1.3 * steps, 1.35 * 4 * len(rooms)))
    for r, ep in enumerate(idx):
        for t in range(steps):
            rows = [(x[ep, t + 1, :3], "truth"), (pred[ep, t, :3], "predicted"),
                    (x[ep, t + 1, 3:], "truth depth"), (pred[ep, t, 3:], "pred. depth")]
            for k, (img, label) in enumerate(rows):
                _show(axes[4 * r + k, t], img)
                if t == 0:
                    axes[4 * r + k, t].set_ylabel(f"{ev.label_names[rooms[r]]}\n{label}" if k == 0 else label,
                                                  fontsize=7)
                if r == 0 and k == 0:
                    axes[4 * r + k, t].set_title(f"t+1 = {t + 1}", fontsize=7)
    fig.suptitle("Next-frame predictions (s2_t from frames 0..t) beside the truth, two rooms", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _show(ax, img: torch.Tensor) -> None:
    if img.shape[0] == 3:
        ax.imshow(img.permute(1, 2, 0).clamp(0, 1).numpy())
    else:
        ax.imshow(img[0].numpy(), cmap="gray", vmin=0, vmax=1)
    ax.set_xticks([])
    ax.set_yticks([])


def _figure_rollouts(model, cfg, ev: FramesDataset, metrics: dict, path: Path) -> None:
    """Open-loop rollouts: PSNR and SSIM of the imagined x_{t+k} against copying frame t, by k (left), and
    for two episodes the truth beside what the model imagines from frame 0 alone (right)."""
    import matplotlib.pyplot as plt

    ks = [int(k) for k in metrics["rollout_psnr"]]
    x, a, _ = load_batch(ev, np.array([0, 1]), cfg, torch.device("cpu"))
    with torch.no_grad():
        imagined = model.imagine(x, a, tuple(ks))
    fig = plt.figure(figsize=(3.2 + 1.0 * len(ks), 4.6))
    grid = fig.add_gridspec(4, 2 + len(ks), width_ratios=[3.0, 0.2] + [1.0] * len(ks))
    ax = fig.add_subplot(grid[:2, 0])
    ax.plot(ks, [metrics["rollout_psnr"][str(k)] for k in ks], "o-", label="rollout")
    ax.plot(ks, [metrics["rollout_psnr_copy"][str(k)] for k in ks], "s--", label="copy frame t")
    ax.set_ylabel("PSNR of x_{t+k} (RGB, dB)", fontsize=8)
    ax.legend(fontsize=7)
    ax2 = fig.add_subplot(grid[2:, 0])
    ax2.plot(ks, [metrics["rollout_ssim"][str(k)] for k in ks], "o-")
    ax2.plot(ks, [metrics["rollout_ssim_copy"][str(k)] for k in ks], "s--")
    ax2.set_ylabel("SSIM (RGB)", fontsize=8)
    ax2.set_xlabel("k, steps imagined", fontsize=8)
    for e in range(2):
        for j, k in enumerate(ks):
            truth, guess = fig.add_subplot(grid[2 * e, 2 + j]), fig.add_subplot(grid[2 * e + 1, 2 + j])
            _show(truth, x[e, k, :3])
            _show(guess, imagined[k][e, 0, :3])
            if e == 0:
                truth.set_title(f"k = {k}", fontsize=7)
            if j == 0:
                truth.set_ylabel(f"{ev.label_names[int(ev.labels[e])]}\ntruth", fontsize=7)
                guess.set_ylabel("imagined", fontsize=7)
    fig.suptitle("Open-loop rollouts under the taken actions (right: imagined from frame 0 alone)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _figure_pca(s2: np.ndarray, s2_pe: np.ndarray, labels: np.ndarray, labels_pe: np.ndarray, names: list[str],
                path: Path) -> None:
    """Fig. 4B: 2-D and 3-D PCA of amortized s2 by room, and 2-D PCA of s2 refined by prediction errors."""
    import matplotlib.pyplot as plt

    from apclab.analysis import pca_2d

    fig = plt.figure(figsize=(15, 4.6))
    xy, pca2 = pca_2d(s2)
    xyz, pca3 = pca_2d(s2, n=3)
    xy_pe, pca_pe = pca_2d(s2_pe)
    ax1 = fig.add_subplot(1, 3, 1)
    ax2 = fig.add_subplot(1, 3, 2, projection="3d")
    ax3 = fig.add_subplot(1, 3, 3)
    for i, name in enumerate(names):
        m, mp = labels == i, labels_pe == i
        ax1.scatter(xy[m, 0], xy[m, 1], s=8, alpha=0.6, label=name)
        ax2.scatter(xyz[m, 0], xyz[m, 1], xyz[m, 2], s=6, alpha=0.6, label=name)
        ax3.scatter(xy_pe[mp, 0], xy_pe[mp, 1], s=10, alpha=0.7, label=name)
    ev2, ev3, evp = pca2.explained_variance_ratio_, pca3.explained_variance_ratio_, pca_pe.explained_variance_ratio_
    ax1.set_title(f"amortized s2, 2-D PCA ({ev2[:2].sum():.0%} of variance)", fontsize=9)
    ax2.set_title(f"amortized s2, 3-D PCA ({ev3[:3].sum():.0%})", fontsize=9)
    ax3.set_title(f"s2 refined by prediction errors (eq. 1-2), 2-D PCA ({evp[:2].sum():.0%})", fontsize=9)
    ax1.legend(markerscale=2, fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(ctx: Context) -> dict:
    p, cfg = ctx.params, ctx.cfg
    train_ds = _dataset(ctx, "train", p, p.train_episodes, p.seed)
    ev = _dataset(ctx, "heldout", p, p.eval_episodes, p.seed + 1)
    run_dir = ctx.out / "runs" / "model"
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    ctx.log(f"[{NAME}] training the image model on {train_ds.n_episodes} episodes")
    t0 = time.perf_counter()
    result = train_vision(train_ds, cfg, run_dir, data_path=str(train_ds.path.resolve()),
                          resume=(run_dir / "checkpoints").is_dir(), device=p.device, progress=ctx.progress)
    ctx.timings["train_seconds"] = time.perf_counter() - t0
    model = result.model
    ctx.log(f"[{NAME}] evaluating on {ev.n_episodes} held-out episodes")
    t0 = time.perf_counter()
    s2: dict = {}
    metrics = evaluate_vision(model, cfg, train_ds, ev, episodes=p.eval_episodes, reference=p.reference,
                              prediction_errors=False, device=p.device, s2_out=s2)
    n_pe = min(p.pe_episodes, ev.n_episodes)
    s2_few: dict = {}
    pe_metrics = evaluate_vision(model, cfg, train_ds, ev, episodes=n_pe, reference=p.pe_episodes, forecasts=False,
                                 device=p.device, s2_out=s2_few)
    model.cpu()  # the figures run on the CPU
    metrics.update({"pe_n_episodes": n_pe,
                    # the amortized encoder on the same few episodes, for a like-for-like comparison
                    "ari_amortized_same_episodes": pe_metrics["ari"],
                    "room_accuracy_amortized_same_episodes": pe_metrics["room_accuracy"],
                    "psnr_in_sample_amortized_same_episodes": pe_metrics["psnr_in_sample"],
                    "s2_dims_95_amortized_same_episodes": pe_metrics["s2_dims_95"]})
    metrics.update({k: v for k, v in pe_metrics.items() if k.endswith(("_pe", "_pe_refined"))})
    ctx.timings["evaluate_seconds"] = time.perf_counter() - t0
    _figure_predictions(model, cfg, ev, ctx.out / "home_predictions.png")
    _figure_rollouts(model, cfg, ev, metrics, ctx.out / "home_rollouts.png")
    _figure_pca(s2["amortized"], s2_few["pe_refined"], ev.labels[: len(s2["amortized"])], ev.labels[:n_pe],
                ev.label_names, ctx.out / "home_s2_pca.png")
    bars = {"ari": metrics["ari"] >= 0.8,
            "psnr_causal": metrics["psnr_causal"] >= metrics["psnr_copy_last_frame"] + 1.0,
            # episodes shorter than 5 steps show nothing at k = 5: the bar is not met
            "rollout_5": "5" in metrics["rollout_psnr"]
            and metrics["rollout_psnr"]["5"] > metrics["rollout_psnr_copy"]["5"]}
    metrics.update({"train_updates": result.step, "rooms": ev.label_names, "bars": bars,
                    "meets_bars": all(bars.values())})
    (ctx.out / "home.json").write_text(json.dumps({"home": p.home, "rooms": ev.label_names}))
    notes = ("PSNR pools the squared error over all predicted RGB frames (depth: `*_depth`). `psnr_causal`: "
             "x_{t+1} predicted with s2_t from frames 0..t; `psnr_in_sample`: one s2 from all the episode's "
             "frames, targets included. `*_other_room_s2`: predicted with the s2 of an episode from another "
             "room: the gap is what s2 contributes. `rollout_*`: x_{t+k} imagined from frame t and s2_t under "
             "the taken actions, against copying frame t (keyed by k). `*_pe`: s2 by prediction errors (eq. "
             "1-2) from 0; `*_pe_refined`: from the amortized guess. `s2_dims_95`: principal components "
             "holding 95% of s2's variance.")
    figures = ["home_predictions.png", "home_rollouts.png", "home_s2_pca.png"]
    return write_results(ctx, NAME, CLAIM, metrics, figures, notes)

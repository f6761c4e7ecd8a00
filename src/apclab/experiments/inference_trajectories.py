"""`inference-trajectories` (paper Fig. 2D): successive estimates of s2 during tau = 15 steps of inference.

Room accuracy after each step t (a 5-NN classifier fit on the training episodes' s2 after the same number
of steps) beside the exact Bayes ceiling after t steps: accurate estimates as evidence accumulates. Scored on test
walks (`TEST_SEED`) with a 95% binomial interval at each t; the validation walks the preset's inference settings
were chosen on (`VALIDATION_SEED`) beside them as `val_*`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from sklearn.manifold import TSNE

from apclab import plots  # noqa: F401  (selects the Agg backend)
from apclab.analysis import knn_accuracy, pca_2d, wilson_ci95
from apclab.data import Dataset
from apclab.envs.layouts import INFERENCE_ROOMS, load_rooms, select_rooms
from apclab.evaluation import bayes_ceiling, infer_dataset, seen_in_training
from apclab.experiments.common import Context, held_out, train_rooms, write_results

NAME = "inference-trajectories"
CLAIM = ("Paper Fig. 2D: as the agent explores a room for tau = 15 steps, inference moves s2 to the part of the "
         "latent space of that room; accuracy rises with the evidence.")


@dataclass(frozen=True)
class Params:
    tau: int = 15
    train_episodes: int = 192_000  # walks collected to train on; the budget is the preset's train.episodes
    eval_episodes: int = 2000
    reference_episodes: int = 4000
    paths_per_room: int = 6


def params_for(preset: str) -> Params:
    if preset == "debug":
        return Params(train_episodes=2000, eval_episodes=200, reference_episodes=400, paths_per_room=3)
    return Params()


def run(ctx: Context) -> dict:
    p = ctx.params
    rooms = select_rooms(load_rooms(), INFERENCE_ROOMS, "<builtin>")
    model, train_ds, _ = train_rooms(ctx, "tau15", rooms, p.tau, p.train_episodes)
    val, ev = held_out(rooms, p.eval_episodes, p.tau)
    ref = train_ds.subset(np.arange(min(p.reference_episodes, train_ds.n_episodes)))
    ref_paths = infer_dataset(model, ref, ctx.cfg, trajectory=True)  # (N, T+1, d)

    def curve(walks: Dataset) -> tuple[np.ndarray, list[float]]:
        paths = infer_dataset(model, walks, ctx.cfg, trajectory=True)
        return paths, [knn_accuracy(ref_paths[:, t], ref.labels, paths[:, t], walks.labels, ctx.cfg.eval.knn_k)
                       for t in range(1, p.tau + 1)]

    paths, acc = curve(ev)
    _, val_acc = curve(val)
    ceiling = bayes_ceiling(ev)[1:]
    band = [wilson_ci95(a, ev.n_episodes) for a in acc]
    names = ev.label_names
    figures = [_plot_curve(ctx.out, acc, band, ceiling.tolist(), f"95% binomial interval ({ev.n_episodes} walks)",
                           knn_k=ctx.cfg.eval.knn_k),
               *_plot_paths(ctx, paths, ev.labels, names, p.paths_per_room)]
    metrics = {
        "room_accuracy_by_t": acc, "room_accuracy_by_t_binomial_ci95": band,
        "bayes_room_accuracy_by_t": ceiling.tolist(),
        "room_accuracy": acc[-1], "bayes_room_accuracy": float(ceiling[-1]),
        "room_accuracy_ratio": acc[-1] / float(ceiling[-1]),
        "rises": rises(acc, ev.n_episodes),
        "within_ceiling": within_ceiling(band, ceiling.tolist()),
        "meets_bars": bool(acc[-1] >= 0.95 * float(ceiling[-1])),  # at t = tau within 5% of the exact ceiling
        "val_room_accuracy_by_t": val_acc, "val_room_accuracy": val_acc[-1],
        "val_bayes_room_accuracy": float(bayes_ceiling(val)[-1]),
        "test_walks_in_training_share": float(seen_in_training(train_ds, ev).mean()),  # tau = 15: walks rarely repeat
        "n_episodes": ev.n_episodes, "knn_k": ctx.cfg.eval.knn_k,
    }
    return write_results(ctx, NAME, CLAIM, metrics, figures)


def within_ceiling(band: list[list[float] | None], ceiling: list[float]) -> bool:
    """The model's curve sits at or below the exact ceiling at every t within its interval: the lower end of
    each t's 95% interval is not above the ceiling (the ceiling is the best any classifier can expect, so a curve
    above it beyond its noise means the score or the ceiling is wrong)."""
    return all(b is None or b[0] <= c + 1e-12 for b, c in zip(band, ceiling, strict=True))


def plot_seeds(out: Path, m: dict) -> list[str]:
    """The accuracy curve over the training seeds: their mean, each seed, and the 95% interval of the mean."""
    return [_plot_curve(out, m["room_accuracy_by_t"], m["room_accuracy_by_t_ci95"], m["bayes_room_accuracy_by_t"],
                        f"95% interval over {m['seeds']} training seeds", m["room_accuracy_by_t_seeds"],
                        knn_k=m.get("knn_k", 5))]


def rises(acc: list[float], n: int) -> bool:
    """The curve rises with the evidence: the mean accuracy over its last third exceeds that over its first third
    by more than three standard errors of their difference (binomial, `n` walks at each t). A model whose s2
    does not move with the walk gives a flat curve at chance, and so False but for 1 run in about 700."""
    k = max(1, len(acc) // 3)
    first, last = float(np.mean(acc[:k])), float(np.mean(acc[-k:]))
    se = np.sqrt((first * (1 - first) + last * (1 - last)) / (n * k))
    return bool(last - first > 3 * se)


def _plot_curve(out: Path, acc: list[float], band: list, ceiling: list[float], band_label: str,
                each: list[list[float]] | None = None, knn_k: int = 5) -> str:
    t = np.arange(1, len(acc) + 1)
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for k, seed_curve in enumerate(each or []):
        ax.plot(t, seed_curve, "-", color="C0", lw=0.7, alpha=0.4, label="each training seed" if k == 0 else None)
    ax.plot(t, acc, "o-", color="C0", label=f"APC: {knn_k}-NN on s2 after t steps" + (" (mean)" if each else ""))
    if any(b is not None for b in band):
        low = [b[0] if b else a for a, b in zip(acc, band, strict=True)]
        high = [b[1] if b else a for a, b in zip(acc, band, strict=True)]
        ax.fill_between(t, low, high, color="C0", alpha=0.2, label=band_label)
    ax.plot(t, ceiling, "k--", label="exact Bayes ceiling after t steps")
    ax.set_xlabel("inference step t (transitions observed)")
    ax.set_ylabel("room accuracy (test walks)")
    ax.set_ylim(0, 1.02)
    ax.set_title("Room inferred from prediction errors, 5 rooms", fontsize=10)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(out / "accuracy_by_step.png", dpi=120)
    plt.close(fig)
    return "accuracy_by_step.png"


def _plot_paths(ctx: Context, paths: np.ndarray, labels: np.ndarray, names: list[str], k: int) -> list[str]:
    chosen = np.concatenate([np.nonzero(labels == i)[0][:k] for i in range(len(names))])
    sub = paths[chosen]  # (M, T+1, d)
    n, t1, d = sub.shape
    flat = sub.reshape(-1, d)
    emb = {
        "t-SNE": TSNE(n_components=2, perplexity=min(30, max(5, len(flat) // 10)), random_state=0,
                      init="pca").fit_transform(flat),
        "PCA": pca_2d(flat, fit_on=paths[:, -1])[0],
    }
    files = []
    for method, xy in emb.items():
        xy = xy.reshape(n, t1, 2)
        fig, ax = plt.subplots(figsize=(6, 5))
        colors = plt.cm.tab10(np.arange(len(names)))
        for j, ep in enumerate(chosen):
            c = colors[labels[ep]]
            ax.plot(xy[j, :, 0], xy[j, :, 1], "-", color=c, alpha=0.5, lw=1)
            ax.scatter(xy[j, 1:, 0], xy[j, 1:, 1], color=c, s=np.linspace(4, 30, t1 - 1), alpha=0.8,
                       label=names[labels[ep]] if j == 0 or labels[chosen[j - 1]] != labels[ep] else None)
        ax.scatter(xy[0, 0, 0], xy[0, 0, 1], marker="*", s=150, color="k", label="prior s2 = 0")
        ax.set_xlabel(f"{method} 1")
        ax.set_ylabel(f"{method} 2")
        ax.set_title(f"s2 during inference, d = {d} ({method}); marker size grows with t", fontsize=10)
        ax.legend(fontsize=8)
        fig.tight_layout()
        name = f"paths_{method.lower().replace('-', '')}.png"
        fig.savefig(ctx.out / name, dpi=120)
        plt.close(fig)
        files.append(name)
    return files

"""`one-shot` (paper Fig. 9B): a model trained with tau = 5; inference on single new episodes, drawn over the
final s2 of 100 episodes per room. Scored: the share of single episodes whose s2 lies nearest its room's
centroid, beside the Bayes ceiling at tau = 5."""

from __future__ import annotations

from dataclasses import dataclass

import matplotlib.pyplot as plt
import numpy as np

from apclab import collect
from apclab.analysis import pca_2d
from apclab.envs.layouts import INFERENCE_ROOMS, load_rooms, select_rooms
from apclab.evaluation import OVERLAP_REPORTED, bayes_ceiling, infer_dataset, seen_in_training
from apclab.experiments.common import Context, train_rooms, write_results

NAME = "one-shot"
CLAIM = ("Paper Fig. 9B: with a model trained on episodes of tau = 5, inference on one new episode places s2 "
         "in the cluster of its room.")


@dataclass(frozen=True)
class Params:
    tau: int = 5
    train_episodes: int = 192_000  # walks collected to train on; the budget is the preset's train.episodes
    per_room: int = 100
    one_shot_trials: int = 200  # single episodes scored (the figure draws one per room)


def params_for(preset: str) -> Params:
    return Params(train_episodes=2000, per_room=40, one_shot_trials=40) if preset == "debug" else Params()


def run(ctx: Context) -> dict:
    p = ctx.params
    rooms = select_rooms(load_rooms(), INFERENCE_ROOMS, "<builtin>")
    model, train_ds, _ = train_rooms(ctx, "tau5", rooms, p.tau, p.train_episodes)
    background = collect.rooms(rooms, p.per_room * len(rooms), p.tau, seed=2)
    shots = collect.rooms(rooms, p.one_shot_trials, p.tau, seed=3)
    bg = infer_dataset(model, background, ctx.cfg)
    centroids = np.stack([bg[background.labels == i].mean(0) for i in range(len(rooms))])
    s2 = infer_dataset(model, shots, ctx.cfg)  # each episode inferred on its own (batching changes nothing)
    nearest = np.linalg.norm(s2[:, None] - centroids[None], axis=2).argmin(1)
    hits = nearest == shots.labels
    ceiling = float(bayes_ceiling(shots)[-1])
    figure = _plot(ctx, bg, background.labels, s2, shots.labels, hits, background.label_names)
    metrics = {"one_shot_accuracy": float(hits.mean()), "bayes_room_accuracy": ceiling,
               "one_shot_ratio": float(hits.mean()) / ceiling, "n_trials": int(len(hits))}
    seen = seen_in_training(train_ds, shots)  # short walks repeat: how many of the trials were trained on
    metrics["test_walks_in_training_share"] = float(seen.mean())
    if seen.mean() > OVERLAP_REPORTED and (~seen).any():
        metrics["unseen_one_shot_accuracy"] = float(hits[~seen].mean())
        metrics["unseen_bayes_room_accuracy"] = float(bayes_ceiling(shots.subset(np.flatnonzero(~seen)))[-1])
        metrics["unseen_n_trials"] = int((~seen).sum())
    return write_results(ctx, NAME, CLAIM, metrics, [figure])


def _plot(ctx, bg, bg_labels, s2, labels, hits, names) -> str:
    xy, pca = pca_2d(bg)
    shot_xy = pca.transform(s2)
    fig, ax = plt.subplots(figsize=(6, 5))
    colors = plt.cm.tab10(np.arange(len(names)))
    for i, name in enumerate(names):
        m = bg_labels == i
        ax.scatter(xy[m, 0], xy[m, 1], s=8, alpha=0.25, color=colors[i], label=f"{name} ({int(m.sum())} episodes)")
        first = np.nonzero(labels == i)[0][:1]
        for j in first:
            ax.scatter(shot_xy[j, 0], shot_xy[j, 1], s=180, marker="*" if hits[j] else "X", color=colors[i],
                       edgecolor="k", linewidth=1.2, label=f"one-shot {name}" + ("" if hits[j] else " (miss)"))
    ax.set_xlabel("PC 1")
    ax.set_ylabel("PC 2")
    ax.set_title(f"One-shot inference, tau = {ctx.params.tau}: one new episode per room (stars)", fontsize=10)
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(ctx.out / "one_shot_pca.png", dpi=120)
    plt.close(fig)
    return "one_shot_pca.png"

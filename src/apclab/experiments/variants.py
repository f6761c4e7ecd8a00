"""`variants` (paper Sec. VI-A): the basis-mixture transition (eq. 8-10) against the embedding RNN
(eq. 11-13) on the same data: accuracy, its ceiling, training time. Scored on test walks (`TEST_SEED`); room and
next-state accuracy on the validation walks (`VALIDATION_SEED`) beside them as `val_<variant>_*`."""

from __future__ import annotations

from dataclasses import dataclass, replace

import matplotlib.pyplot as plt
import numpy as np

from apclab.envs.layouts import INFERENCE_ROOMS, load_rooms, select_rooms
from apclab.evaluation import evaluate_held_out
from apclab.experiments.common import Context, held_out, train_rooms, write_results

NAME = "variants"
CLAIM = ("Paper Sec. VI-A: the embedding approach (an RNN fed H(s2)) with decoders gave results comparable to "
         "the mixture of basis matrices.")
KEYS = ("room_accuracy", "bayes_room_accuracy", "next_state_accuracy", "future_next_state_accuracy", "ari")


@dataclass(frozen=True)
class Params:
    tau: int = 15
    data_episodes: int = 20_000
    eval_episodes: int = 2000


def params_for(preset: str) -> Params:
    return Params(data_episodes=1000, eval_episodes=200) if preset == "debug" else Params()


def run(ctx: Context) -> dict:
    p = ctx.params
    rooms = select_rooms(load_rooms(), INFERENCE_ROOMS, "<builtin>")
    val, ev = held_out(rooms, p.eval_episodes, p.tau)
    metrics: dict = {}
    for variant in ("basis", "rnn"):
        cfg = replace(ctx.cfg, model=replace(ctx.cfg.model, variant=variant))
        model, train_ds, seconds = train_rooms(ctx, variant, rooms, p.tau, p.data_episodes, cfg=cfg)
        m, on_val = evaluate_held_out(model, cfg, train_ds, val, ev)
        metrics.update({f"{variant}_{k}": m[k] for k in KEYS})
        metrics.update({f"val_{variant}_{k}": on_val[k] for k in ("room_accuracy", "next_state_accuracy")})
        metrics[f"{variant}_params"] = sum(x.numel() for x in model.parameters())
        metrics[f"{variant}_train_seconds"] = seconds
    metrics.update({k: m[k] for k in ("copy_next_state_accuracy", "raw_walk_knn_room_accuracy")})  # no model
    return write_results(ctx, NAME, CLAIM, metrics, [_plot(ctx, metrics)])


def _plot(ctx: Context, m: dict) -> str:
    keys = [k for k in KEYS if k != "bayes_room_accuracy"]
    x = np.arange(len(keys))
    fig, ax = plt.subplots(figsize=(7, 3.8))
    for i, (variant, label) in enumerate((("basis", "basis mixture (eq. 8-10)"), ("rnn", "embedding RNN (eq. 11-13)"))):
        ax.bar(x + (i - 0.5) * 0.38, [m[f"{variant}_{k}"] for k in keys], 0.38, label=label)
    ax.axhline(m["basis_bayes_room_accuracy"], color="k", ls="--", lw=1, label="Bayes ceiling (room accuracy)")
    ax.set_xticks(x, keys, fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("held-out score")
    ax.set_title("Top-down modulation: basis mixture vs embedding RNN", fontsize=10)
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(ctx.out / "variants.png", dpi=120)
    plt.close(fig)
    return "variants.png"

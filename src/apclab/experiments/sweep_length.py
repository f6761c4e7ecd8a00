"""`sweep-length` (paper Sec. VII): episode length tau in {2, 5, 15, 25, 50}: room accuracy and its ceiling.

Each tau is trained on the same number of transitions (episodes = budget / tau). Scored on test walks
(`TEST_SEED`); `val_room_accuracy` on the validation walks (`VALIDATION_SEED`) the preset was chosen on. Short walks
in small rooms repeat: each row gives the share of its test walks seen verbatim in training, and above 10% the
room accuracy on the others (`unseen_*`)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from apclab.envs.layouts import INFERENCE_ROOMS, load_rooms, select_rooms
from apclab.evaluation import evaluate_held_out
from apclab.experiments.common import Context, held_out, train_rooms, write_results

NAME = "sweep-length"
CLAIM = "Paper Sec. VII: longer episodes perform better, since the data available about the room increases."
OVERLAP_KEYS = ("test_walks_in_training_share", "unseen_room_accuracy", "unseen_bayes_room_accuracy",
                "unseen_n_episodes")


@dataclass(frozen=True)
class Params:
    taus: str = "2,5,15,25,50"
    train_transitions: int = 1_000_000  # per tau: train.episodes = train_transitions / tau
    data_transitions: int = 300_000
    eval_episodes: int = 1000


def params_for(preset: str) -> Params:
    if preset == "debug":
        return Params(taus="2,5", train_transitions=4000, data_transitions=4000, eval_episodes=200)
    return Params()


def run(ctx: Context) -> dict:
    p = ctx.params
    rooms = select_rooms(load_rooms(), INFERENCE_ROOMS, "<builtin>")
    rows = []
    for tau in [int(x) for x in p.taus.split(",")]:
        cfg = replace(ctx.cfg, train=replace(ctx.cfg.train, episodes=max(1, p.train_transitions // tau)))
        model, train_ds, seconds = train_rooms(ctx, f"tau{tau}", rooms, tau, max(50, p.data_transitions // tau),
                                               cfg=cfg)
        val, ev = held_out(rooms, p.eval_episodes, tau)
        m, on_val = evaluate_held_out(model, cfg, train_ds, val, ev)
        rows.append({"tau": tau, **{k: m[k] for k in ("room_accuracy", "bayes_room_accuracy", "room_accuracy_ratio",
                                                     "next_state_accuracy", "future_next_state_accuracy", "ari",
                                                     "copy_next_state_accuracy", "raw_walk_knn_room_accuracy")},
                     **{k: m[k] for k in OVERLAP_KEYS if k in m},
                     "val_room_accuracy": on_val["room_accuracy"],
                     "val_bayes_room_accuracy": on_val["bayes_room_accuracy"], "train_seconds": seconds})
    figure = _plot(ctx.out, rows)
    return write_results(ctx, NAME, CLAIM, {"by_tau": rows}, [figure])


def plot_seeds(out: Path, m: dict) -> list[str]:
    """The sweep over the training seeds: each point their mean, with the 95% interval of the mean as error bars."""
    return [_plot(out, m["by_tau"], f"\n(mean of {m['seeds']} training seeds, error bars: 95% intervals)")]


def _plot(out: Path, rows: list[dict], over: str = "") -> str:
    t = [r["tau"] for r in rows]
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for key, style, label in (("room_accuracy", "o-", "APC room accuracy (5-NN on s2)"),
                              ("future_next_state_accuracy", "s:", "future next-state accuracy")):
        y = [r[key] for r in rows]
        bands = [r.get(f"{key}_ci95") for r in rows]
        err = None if None in bands else np.abs(np.array(bands).T - np.array(y))  # (2, n): below, above
        ax.errorbar(t, y, yerr=err, fmt=style, capsize=3, label=label)
    ax.plot(t, [r["bayes_room_accuracy"] for r in rows], "k--", label="exact Bayes ceiling")
    ax.set_xscale("log")
    ax.set_xticks(t, [str(x) for x in t])
    ax.minorticks_off()
    ax.set_xlabel("episode length tau")
    ax.set_ylabel("accuracy (test walks)")
    ax.set_ylim(0, 1.02)
    ax.set_title("Longer walks: more evidence about the room" + over, fontsize=9)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(out / "sweep_length.png", dpi=120)
    plt.close(fig)
    return "sweep_length.png"

"""`sweep-length` (paper Sec. VII): episode length tau in {2, 5, 15, 25, 50}: room accuracy and its ceiling.

Each tau is trained on the same number of transitions (episodes = budget / tau)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import matplotlib.pyplot as plt

from apclab import collect
from apclab.envs.layouts import INFERENCE_ROOMS, load_rooms, select_rooms
from apclab.evaluation import evaluate
from apclab.experiments.common import Context, train_rooms, write_results

NAME = "sweep-length"
CLAIM = "Paper Sec. VII: longer episodes perform better, since the data available about the room increases."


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
        ev = collect.rooms(rooms, p.eval_episodes, tau, seed=2)
        m = evaluate(model, cfg, train_ds, ev)
        rows.append({"tau": tau, **{k: m[k] for k in ("room_accuracy", "bayes_room_accuracy", "room_accuracy_ratio",
                                                     "next_state_accuracy", "future_next_state_accuracy", "ari")},
                     "train_seconds": seconds})
    figure = _plot(ctx, rows)
    return write_results(ctx, NAME, CLAIM, {"by_tau": rows}, [figure])


def _plot(ctx: Context, rows: list[dict]) -> str:
    t = [r["tau"] for r in rows]
    fig, ax = plt.subplots(figsize=(5.5, 4))
    ax.plot(t, [r["room_accuracy"] for r in rows], "o-", label="APC room accuracy (5-NN on s2)")
    ax.plot(t, [r["bayes_room_accuracy"] for r in rows], "k--", label="Bayes ceiling")
    ax.plot(t, [r["future_next_state_accuracy"] for r in rows], "s:", label="future next-state accuracy")
    ax.set_xscale("log")
    ax.set_xticks(t, [str(x) for x in t])
    ax.minorticks_off()
    ax.set_xlabel("episode length tau")
    ax.set_ylabel("accuracy")
    ax.set_ylim(0, 1.02)
    ax.set_title("Longer walks: more evidence about the room", fontsize=10)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(ctx.out / "sweep_length.png", dpi=120)
    plt.close(fig)
    return "sweep_length.png"

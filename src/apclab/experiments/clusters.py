"""`clusters` (paper Fig. 9A): tau = 10, final s2 of 100 held-out episodes per room, 2-D PCA by room.

Scored on test walks (`TEST_SEED`); the walks `final_steps` was chosen on (`VALIDATION_SEED`) are scored beside
them as `val_*`."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from apclab.envs.layouts import INFERENCE_ROOMS, load_rooms, select_rooms
from apclab.evaluation import evaluate_held_out, infer_dataset
from apclab.experiments.common import Context, held_out, train_rooms, write_results
from apclab.plots import scatter_by_label

NAME = "clusters"
CLAIM = ("Paper Fig. 9A: after tau = 10 steps of inference, the final s2 of episodes from five rooms form "
         "separate clusters, one per room, learnt without labels.")


VALIDATED = ("room_accuracy", "bayes_room_accuracy", "room_accuracy_ratio", "ari", "next_state_accuracy")


@dataclass(frozen=True)
class Params:
    tau: int = 10
    train_episodes: int = 192_000  # walks collected to train on; the budget is the preset's train.episodes
    per_room: int = 100
    final_steps: int = 100  # inference run on over the whole walk after its last step, for the scored s2


def params_for(preset: str) -> Params:
    return Params(train_episodes=2000, per_room=40) if preset == "debug" else Params()


def run(ctx: Context) -> dict:
    p = ctx.params
    rooms = select_rooms(load_rooms(), INFERENCE_ROOMS, "<builtin>")
    model, train_ds, _ = train_rooms(ctx, "tau10", rooms, p.tau, p.train_episodes)
    # final_steps was chosen on the validation walks; the metrics are those of the test walks, no choice saw them
    val, ev = held_out(rooms, p.per_room * len(rooms), p.tau)  # VALIDATION_SEED, TEST_SEED
    # Scored after `final_steps` more Adam steps on the whole walk: with inference stopped at the last step, s2
    # lies on a band from the prior outwards whose length is the evidence seen, and KMeans cuts bands poorly.
    cfg = replace(ctx.cfg, inference=replace(ctx.cfg.inference, final_steps=p.final_steps))
    metrics, on_val = evaluate_held_out(model, cfg, train_ds, val, ev)
    metrics.update({f"val_{k}": on_val[k] for k in VALIDATED if k in on_val})
    s2 = infer_dataset(model, ev, cfg)
    scatter_by_label(s2, ev.labels, ev.label_names, ctx.out / "clusters_pca.png",
                     title=f"Final s2 after tau = {p.tau} steps, {p.per_room} episodes per room (PCA)")
    metrics["s2_norm_mean"] = float(np.linalg.norm(s2, axis=1).mean())
    metrics["bars"] = bars(metrics)
    metrics["meets_bars"] = all(metrics["bars"].values())
    return write_results(ctx, NAME, CLAIM, metrics, ["clusters_pca.png"])


def bars(metrics: dict) -> dict[str, bool]:
    """The claim's bars on the test walks (docs/experiments/clusters.md): room accuracy within 5% of the exact
    ceiling and ARI >= 0.8 (a NaN, a score that could not be computed, fails)."""
    return {"room_accuracy_ratio": bool(metrics["room_accuracy_ratio"] >= 0.95), "ari": bool(metrics["ari"] >= 0.8)}

"""`sweep-dim` (paper Sec. VII): d in {4, 8, 16, 32, 64}: prediction error against cluster separability.

Latent collapse (the paper, after Dawid and LeCun): a transition function that ignores s_t and a_t and pushes
everything into s2. `state_action_dependence` measures how much predictions change when (s_t, a_t) is
replaced by another transition's, under the same s2: relative squared change, 0 for a fully collapsed model.
Scored on test walks (`TEST_SEED`); `best_d_by_ari_minus_mse` is chosen on the validation walks
(`VALIDATION_SEED`: `val_ari`, `val_prediction_mse` in each row), and its test scores reported beside it; over
seeds, on the seeds' mean validation scores (`choose_over_seeds`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import matplotlib.pyplot as plt
import numpy as np
import torch

from apclab.data import Dataset
from apclab.envs.layouts import INFERENCE_ROOMS, load_rooms, select_rooms
from apclab.evaluation import evaluate_held_out, infer_dataset
from apclab.experiments.common import Context, held_out, train_rooms, write_results
from apclab.models.apc import APC
from apclab.training import to_tensors

NAME = "sweep-dim"
CLAIM = ("Paper Sec. VII: the dimension d of s2 trades prediction error against neatly clustered latent codes; "
         "the paper chose d = 32.")


@dataclass(frozen=True)
class Params:
    dims: str = "4,8,16,32,64"
    tau: int = 15
    train_episodes: int = 96_000  # training budget per d (the small preset uses 192,000)
    data_episodes: int = 20_000
    eval_episodes: int = 1000


def params_for(preset: str) -> Params:
    if preset == "debug":
        return Params(dims="2,8", train_episodes=640, data_episodes=1000, eval_episodes=200)
    return Params()


@torch.no_grad()
def state_action_dependence(model: APC, ds: Dataset, s2: np.ndarray, seed: int = 0) -> float:
    obs, act = to_tensors(ds)
    z = torch.as_tensor(s2)
    pred, _ = model.predict(z, obs[:, :-1], act)
    perm = torch.as_tensor(np.random.default_rng(seed).permutation(ds.tau))
    other, _ = model.predict(z, obs[:, :-1][:, perm], act[:, perm])
    return float(((pred - other) ** 2).sum() / (pred**2).sum().clamp_min(1e-12))


def run(ctx: Context) -> dict:
    p = ctx.params
    rooms = select_rooms(load_rooms(), INFERENCE_ROOMS, "<builtin>")
    val, ev = held_out(rooms, p.eval_episodes, p.tau)
    rows = []
    for d in [int(x) for x in p.dims.split(",")]:
        cfg = replace(ctx.cfg, model=replace(ctx.cfg.model, d=d),
                      train=replace(ctx.cfg.train, episodes=p.train_episodes))
        model, train_ds, seconds = train_rooms(ctx, f"d{d}", rooms, p.tau, p.data_episodes, cfg=cfg)
        m, on_val = evaluate_held_out(model, cfg, train_ds, val, ev)
        s2 = infer_dataset(model, ev, cfg)
        rows.append({"d": d, **{k: m[k] for k in ("prediction_mse", "next_state_accuracy", "room_accuracy",
                                                 "ari", "silhouette", "bayes_room_accuracy",
                                                 "copy_next_state_accuracy", "raw_walk_knn_room_accuracy")},
                     "state_action_dependence": state_action_dependence(model, ev, s2),
                     "val_ari": on_val["ari"], "val_prediction_mse": on_val["prediction_mse"],
                     "train_seconds": seconds})
    figure = _plot(ctx, rows)
    return write_results(ctx, NAME, CLAIM, {"by_d": rows, **_best(rows)}, [figure])


def _best(rows: list[dict]) -> dict:
    """The d of the largest ARI minus MSE on the validation walks, and its test scores (with their seeds and
    intervals where `rows` are the seeds' aggregate)."""
    best = max(rows, key=lambda r: r["val_ari"] - r["val_prediction_mse"])
    out = {"best_d_by_ari_minus_mse": best["d"]}
    for key, name in (("ari", "best_d_test_ari"), ("prediction_mse", "best_d_test_prediction_mse")):
        out[name] = best[key]
        out.update({f"{name}{tail}": best[f"{key}{tail}"] for tail in ("_seeds", "_ci95") if f"{key}{tail}" in best})
    return out


def choose_over_seeds(m: dict) -> dict:
    """Over seeds, d is chosen once, on the seeds' mean validation scores (a mean of the seeds' own choices,
    8 and 16 -> 12, is no d of the sweep); each seed's own choice stays as `best_d_by_ari_minus_mse_seeds`."""
    m = {k: v for k, v in m.items() if not k.startswith("best_d_") or k == "best_d_by_ari_minus_mse_seeds"}
    return {**m, **_best(m["by_d"])}


def _plot(ctx: Context, rows: list[dict]) -> str:
    d = [r["d"] for r in rows]
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.6))
    ax[0].plot(d, [r["prediction_mse"] for r in rows], "o-", color="C3", label="prediction MSE")
    ax[0].set_ylabel("prediction MSE (held-out)")
    ax0 = ax[0].twinx()
    ax0.plot(d, [r["state_action_dependence"] for r in rows], "s--", color="C2", label="state/action dependence")
    ax0.set_ylabel("state/action dependence (0 = collapse)")
    ax0.set_ylim(0, 1.15 * max(max(r["state_action_dependence"] for r in rows), 1e-9))  # from 0: collapse shows
    ax[0].set_ylim(0, 1.15 * max(max(r["prediction_mse"] for r in rows), 1e-9))
    lines = ax[0].get_lines() + ax0.get_lines()
    ax[0].legend(lines, [line.get_label() for line in lines], loc="lower left", fontsize=8)
    for key, style in (("ari", "o-"), ("silhouette", "s-"), ("room_accuracy", "^-")):
        ax[1].plot(d, [r[key] for r in rows], style, label=key)
    ax[1].set_ylabel("cluster separability")
    for a in ax:
        a.set_xscale("log", base=2)
        a.set_xticks(d, [str(x) for x in d])
        a.minorticks_off()
        a.set_xlabel("d, dimension of s2")
    ax[1].legend(fontsize=8)
    fig.suptitle("Sweep of d: prediction error vs separable latent codes", fontsize=10)
    fig.tight_layout()
    fig.savefig(ctx.out / "sweep_dim.png", dpi=120)
    plt.close(fig)
    return "sweep_dim.png"

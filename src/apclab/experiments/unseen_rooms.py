"""`unseen-rooms` (not a paper figure; the promise of Sec. VII and Fig. 5): APC trained on K random rooms, judged
on rooms no trainer saw.

Rooms come from a generator (`layouts.random_room`: side `side`, each cell outside the door cells a wall with
probability `wall_share`, the free cells connected). Its layouts are split by a fixed hash of their walls
(`layouts.layout_split`): part 0 is the test part, part 1 the validation part, parts 2..9 the trainers' part. Each
training seed draws K distinct rooms of the trainers' part (the first K of one sequence, so the rooms of K = 5
are among those of K = 50), and APC, a GRU world model of the same parameter count, and a no-context table learn
from the same `train_episodes` walks of tau transitions in them, with the same updates and minibatches. They are
scored on walks in `eval_episodes` rooms drawn from the test part (independent draws of the generator restricted
to it: no trainer of any K or seed ever saw one), and, for every choice the experiment makes, on walks in rooms of
the validation part.

Every model predicts transition t of a walk from transitions 0..t-1 and the current cell (APC: s2 after t steps
of online inference, eq. 1-2; GRU: its hidden state; no context: the majority next cell of (cell, action) over the
training walks; copy: the current cell). For tau_obs transitions observed, the score is the accuracy over the next
`horizon` transitions, t = tau_obs..tau_obs + horizon - 1, every model reading the (teacher-forced) walk as it
goes. The Bayes ceiling is the exact posterior predictive over the generator's layouts of the test part
(`bayes.generator_predictive`): the best any predictor can do on these walks, in expectation.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, replace
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch

from apclab import (
    bayes,
    collect,
    plots,  # noqa: F401  (selects the Agg backend)
)
from apclab.config import Config, ConfigError
from apclab.data import Dataset
from apclab.envs.gridworld import N_ACTIONS
from apclab.envs.layouts import Room, layout_split, random_rooms, sampled_rooms
from apclab.experiments.baselines import apc_online, fit, full_walks, no_context_table, online_accuracy
from apclab.experiments.common import TEST_SEED, VALIDATION_SEED, Context, write_results
from apclab.experiments.seeds import interval
from apclab.models.apc import APC
from apclab.models.baselines import GRUWorldModel, gru_hidden_for_budget, n_params
from apclab.training import train

NAME = "unseen-rooms"
CLAIM = ("Not a paper figure: Sec. VII's continuous s2 space that generates dynamics for new environments. APC, a "
         "GRU world model of the same size, a no-context model and copying, trained on walks in K random rooms "
         "(K = 5..5000) and scored on rooms none of them saw: next-state accuracy over the rest of a walk after "
         "tau_obs transitions observed, beside the exact Bayes ceiling over the room generator.")

SEEDS_INSIDE = True  # each K's models train on `seeds` seeds here; `--seeds N` sets that number
MODELS = ("apc", "gru", "no_context", "copy")
LABELS = {"apc": "APC (s2 inferred online)", "gru": "GRU world model", "no_context": "no context (majority cell)",
          "copy": "copy the current cell", "bayes": "Bayes ceiling (exact)"}
COLORS = {"apc": "tab:blue", "gru": "tab:orange", "no_context": "tab:green", "copy": "tab:grey", "bayes": "k"}
TEST_PART, VALIDATION_PART = 0, 1
TRAIN_PARTS = tuple(range(2, 10))


@dataclass(frozen=True)
class Params:
    ks: str = "5,50,500"
    """numbers K of training rooms (the largest, 5000, by `--set exp.ks=5,50,500,5000`)"""
    side: int = 5
    """side of the random rooms (odd; the Bayes ceiling enumerates every layout, so at most 5)"""
    wall_share: float = 0.2
    """probability that a cell outside the door cells is a wall"""
    tau: int = 10
    """transitions per training walk"""
    train_episodes: int = 25_600
    """training walks for every K (updates = train_episodes / train.batch_size, the same for every model; 200 at
    the small preset, what fits the 10-minute budget; docs/experiments/unseen-rooms.md has 300 and 600)"""
    lr: float = 3e-3
    """learning rate of APC and the GRU here, in place of train.lr (chosen on the validation rooms among 1e-3,
    3e-3 and 5e-3 at 200 updates: docs/experiments/unseen-rooms.md)"""
    tau_obs: tuple[int, ...] = (2, 5, 10)
    """transitions observed before the scored ones"""
    horizon: int = 10
    """transitions scored after the tau_obs observed"""
    eval_episodes: int = 1000
    """walks per evaluation set (test, validation), each in a room of its own draw"""
    seeds: int = 3
    """training seeds per K (rooms, walks and initialisation)"""
    workers: int = 2
    """processes that train the (K, seed) models at once, one torch thread each"""
    pairs: int = 20
    """pairs of test rooms whose s2 are interpolated (seed 0's model of each K; Fig. 5)"""
    pair_walks: int = 20
    """walks of 2 tau transitions per room of a pair, whose mean final s2 is the room's point"""
    line_points: int = 11
    """points on each line between a pair's s2, ends included"""


def params_for(preset: str) -> Params:
    if preset == "debug":
        return Params(ks="2,8", train_episodes=320, eval_episodes=60, seeds=2, pairs=3, pair_walks=4, line_points=5)
    return Params()


def ks_of(p: Params) -> list[int]:
    return [int(k) for k in p.ks.replace(" ", "").split(",")]


def eval_walks(p: Params, part: int, seed: int) -> Dataset:
    """`eval_episodes` walks, one in each of as many independent draws of the generator's layouts of `part`,
    long enough for the largest tau_obs and the horizon."""
    rooms = sampled_rooms(p.side, p.eval_episodes, seed, p.wall_share, parts=(part,), prefix=f"p{part}-")
    return collect.rooms(rooms, p.eval_episodes, _eval_length(p), seed=seed)


def _eval_length(p: Params) -> int:
    return -(-(max(p.tau_obs) + p.horizon) // 2)  # collect.rooms walks 2 x length transitions


def training_rooms(p: Params, k: int, seed_index: int) -> list[Room]:
    return list(random_rooms(p.side, k, 1000 + seed_index, p.wall_share, parts=TRAIN_PARTS).values())


def cells_of(ds: Dataset) -> tuple[np.ndarray, np.ndarray]:
    """Each whole walk (walk and continuation) as flat cells (N, 2T+1) and actions (N, 2T)."""
    obs, actions = full_walks(ds)
    return obs.argmax(-1).numpy(), actions.numpy()


def by_t(p: Params, acc_t: np.ndarray) -> dict[int, float]:
    """Per-transition accuracy (2T,) -> mean over t = tau_obs..tau_obs + horizon - 1 for each tau_obs."""
    return {k: float(acc_t[k : k + p.horizon].mean()) for k in p.tau_obs}


def train_and_score(cfg: Config, p: Params, k: int, seed_index: int, run: Path, model: str, threads: int = 1
                    ) -> dict:
    """Train `model` (`apc`, or `gru` with the no-context table beside it) on walks in the first k training
    rooms of seed `seed_index` into `run/<model>` (resumed where a checkpoint is), and score it on the
    validation and test walks: -> {"params": n, "val" / "test": {model: {tau_obs: accuracy}}}."""
    torch.set_num_threads(threads)
    cfg = replace(cfg, train=replace(cfg.train, episodes=p.train_episodes, lr=p.lr, seed=cfg.train.seed + seed_index))
    ds = collect.rooms(training_rooms(p, k, seed_index), p.train_episodes, p.tau, seed=100 + seed_index)
    n = p.side * p.side
    (run / model).parent.mkdir(parents=True, exist_ok=True)
    if model == "apc":
        net = train(ds, cfg, run / "apc", resume=(run / "apc" / "checkpoints").is_dir()).model
        predict = apc_online(net, cfg)
    else:  # the GRU of APC's parameter count, initialised under the same seed
        budget = n_params(APC(cfg.model, n, N_ACTIONS))
        torch.manual_seed(cfg.train.seed)
        net = GRUWorldModel(n, N_ACTIONS, gru_hidden_for_budget(budget, n, N_ACTIONS))
        fit(net, ds, cfg, run / "gru")
        net.eval()
        predict = torch.no_grad()(net.predict_online)
        table = no_context_table(ds, (p.side, p.side))
    scores: dict = {"params": n_params(net)}
    for split, part, seed in (("val", VALIDATION_PART, VALIDATION_SEED), ("test", TEST_PART, TEST_SEED)):
        ev = eval_walks(p, part, seed)
        curves = {model: online_accuracy(predict, ev)}
        if model == "gru":
            cells, actions = cells_of(ev)
            curves |= {"no_context": (table[cells[:, :-1], actions] == cells[:, 1:]).mean(0),
                       "copy": (cells[:, 1:] == cells[:, :-1]).mean(0)}
        scores[split] = {m: by_t(p, np.asarray(c)) for m, c in curves.items()}
    if model == "apc" and seed_index == 0:
        scores["interpolation"] = interpolation(net, cfg, p)
    return scores


def interpolation(model: APC, cfg: Config, p: Params) -> dict:
    """Fig. 5 on a model trained on K rooms: s2 of walks in `pairs` pairs of test rooms (each room's mean final
    s2 over its walks), the rooms that the points of the line between them generate (zero_shot_transfer.
    reconstruct), and how many of those are rooms the generator can draw (connected, door cells free).
    -> {"valid_share", "distinct_rooms_per_line", "endpoint_accuracy" (cells read right at the ends),
    "endpoint_exact_share", "open_room_accuracy" (the same for a reading of every cell as free)}."""
    from apclab.envs.layouts import connected_all, kept_cells
    from apclab.evaluation import infer_dataset
    from apclab.experiments.zero_shot_transfer import reconstruct

    rooms = sampled_rooms(p.side, 2 * p.pairs, TEST_SEED + 1, p.wall_share, parts=(TEST_PART,), prefix="i-")
    ev = collect.rooms(rooms, 2 * p.pairs * p.pair_walks, 2 * p.tau, seed=TEST_SEED + 1)
    s2 = infer_dataset(model, ev, cfg)
    centres = np.stack([s2[ev.labels == i].mean(0) for i in range(len(rooms))])
    alphas = np.linspace(0.0, 1.0, p.line_points)
    a, b = centres[0::2], centres[1::2]  # (pairs, d)
    line = (a[:, None] + alphas[None, :, None] * (b - a)[:, None]).reshape(-1, a.shape[1])
    grids = reconstruct(model, line, (p.side, p.side)).reshape(p.pairs, p.line_points, p.side, p.side)
    keep = tuple(np.array(sorted(kept_cells(p.side))).T)
    flat = grids.reshape(-1, p.side, p.side)
    valid = flat.any(axis=(1, 2)) & connected_all(flat) & flat[:, keep[0], keep[1]].all(axis=1)
    ends = np.concatenate([grids[:, 0], grids[:, -1]])  # rooms 0, 2, 4, ... then 1, 3, 5, ...
    truth = np.stack([r.free for r in rooms[0::2]] + [r.free for r in rooms[1::2]])
    distinct = [len({g.tobytes() for g in row}) for row in grids]
    return {"valid_share": float(np.mean(valid)), "distinct_rooms_per_line": float(np.mean(distinct)),
            "endpoint_accuracy": float((ends == truth).mean()),
            "endpoint_exact_share": float((ends == truth).all(axis=(1, 2)).mean()),
            "open_room_accuracy": float(truth.mean())}  # reading every cell as free


def ceilings(p: Params) -> dict[str, dict[int, float]]:
    """The exact Bayes ceiling on the validation and test walks for each tau_obs (the prior: the generator's
    layouts of the split's part, the part every room of the split is drawn from)."""
    free, prior = bayes.generator_layouts(p.side, p.wall_share)
    out = {}
    for split, part, seed in (("val", VALIDATION_PART, VALIDATION_SEED), ("test", TEST_PART, TEST_SEED)):
        mine = layout_split(free) == part
        cells, actions = cells_of(eval_walks(p, part, seed))
        acc = bayes.generator_predictive(free[mine], prior[mine] / prior[mine].sum(), cells, actions)
        out[split] = by_t(p, acc.mean(0))
    return out


def run(ctx: Context) -> dict:
    p, cfg = ctx.params, ctx.cfg
    _check(p, cfg)
    ks = ks_of(p)
    runs = [(k, s) for k in ks for s in range(p.seeds)]
    # the APC runs first (the longest), then the GRUs and the ceiling: the workers stay busy to the end
    jobs = [(m, k, s) for m in ("apc", "gru") for k, s in runs] + [("bayes", 0, 0)]
    calls = [functools.partial(train_and_score, cfg, p, k, s, ctx.out / "runs" / f"k{k}-seed{s}", m)
             if m != "bayes" else functools.partial(ceilings, p) for m, k, s in jobs]
    ctx.log(f"[{NAME}] {len(runs)} (K, seed) runs of APC and of a GRU on {p.train_episodes} walks each, "
            f"{p.workers} at a time")
    t0 = time.perf_counter()
    results: dict[tuple[str, int, int], dict] = {}
    for i, scores in collect.in_workers(calls, p.workers):
        results[jobs[i]] = scores
        m, k, s = jobs[i]  # a line per finished job (the jobs run in other processes: no update bar)
        done = f"{len(results)}/{len(jobs)} done, {time.perf_counter() - t0:.0f} s"
        ctx.log(f"[{NAME}] {m}, K = {k}, seed {s}: test {scores['test'][m][max(p.tau_obs)]:.3f} at tau_obs = "
                f"{max(p.tau_obs)} ({done})" if m != "bayes" else f"[{NAME}] Bayes ceilings ({done})")
    ctx.timings["train_and_score_seconds"] = time.perf_counter() - t0
    bayes_by = results[("bayes", 0, 0)]

    def per_seed(split: str, k: int) -> list[dict]:
        return [results[("apc", k, s)][split] | results[("gru", k, s)][split] for s in range(p.seeds)]

    metrics: dict = {"apc_params": results[("apc", ks[0], 0)]["params"],
                     "gru_params": results[("gru", ks[0], 0)]["params"], "n_seeds": p.seeds}
    for split, key in (("test", "by_k"), ("val", "val_by_k")):
        metrics[key] = [_row(k, t, per_seed(split, k), bayes_by[split][t]) for k in ks for t in p.tau_obs]
    top = [r for r in metrics["by_k"] if r["k"] == max(ks) and r["tau_obs"] == max(p.tau_obs)][0]
    metrics |= {"largest_k": max(ks), "apc_at_largest_k": top["apc"], "gru_at_largest_k": top["gru"],
                "no_context_at_largest_k": top["no_context"], "bayes_at_largest_k": top["bayes"],
                # the issue's goal, on the means and on the intervals' ends
                "apc_above_no_context": top["apc"] > top["no_context"],
                "apc_at_least_gru": top["apc"] >= top["gru"],
                "apc_above_no_context_beyond_interval": _beyond(top["apc_ci95"], top["no_context_ci95"])}
    metrics["meets_bars"] = metrics["apc_above_no_context"] and metrics["apc_at_least_gru"]
    metrics["interpolation_by_k"] = [{"k": k, **results[("apc", k, 0)]["interpolation"]} for k in ks]
    figures = [_plot(ctx, p, metrics["by_k"], "unseen_rooms_by_k.png", "test rooms"),
               _plot(ctx, p, metrics["val_by_k"], "unseen_rooms_by_k_val.png", "validation rooms")]
    return write_results(ctx, NAME, CLAIM, metrics, figures, notes=_table(p, metrics["by_k"]))


def _row(k: int, t: int, per_seed: list[dict], bayes_value: float) -> dict:
    row: dict = {"k": k, "tau_obs": t}
    for m in MODELS:
        values = [s[m][t] for s in per_seed]
        row |= {m: float(np.mean(values)), f"{m}_seeds": values, f"{m}_ci95": interval(values)}
    row["bayes"] = bayes_value
    return row


def _beyond(a: list[float] | None, b: list[float] | None) -> bool | None:
    """a's interval lies wholly above b's (None with one seed)."""
    return None if a is None or b is None else a[0] > b[1]


def _check(p: Params, cfg: Config) -> None:
    if cfg.model.variant != "basis":  # baselines.apc_online predicts each transition alone, from s2 after t steps
        raise ConfigError(f"unseen-rooms: model.variant must be 'basis' (the online scores predict each "
                          f"transition from s2 alone; the rnn variant's state h would need threading through the "
                          f"walk), got {cfg.model.variant!r}")
    if p.side < 3 or p.side % 2 == 0 or p.side > 5:
        raise ConfigError(f"exp.side: must be 3 or 5 (odd, and small enough to enumerate every layout for the "
                          f"Bayes ceiling), got {p.side}")
    if not p.lr > 0:
        raise ConfigError(f"exp.lr: must be > 0, got {p.lr}")
    if not 0 <= p.wall_share < 0.6:
        raise ConfigError(f"exp.wall_share: must be in [0, 0.6), got {p.wall_share}")
    if not p.tau_obs or any(not isinstance(t, int) or t < 1 for t in p.tau_obs):
        raise ConfigError(f"exp.tau_obs: must be integers >= 1, got {p.tau_obs!r}")


def _table(p: Params, rows: list[dict]) -> str:
    head = ("| K | tau_obs | APC | GRU | no context | copy | Bayes ceiling |\n|---|---|---|---|---|---|---|\n")

    def cell(row: dict, m: str) -> str:
        ci = row[f"{m}_ci95"]
        return f"{row[m]:.3f}" + (f" ± {(ci[1] - ci[0]) / 2:.3f}" if ci else "")

    body = "".join(f"| {r['k']} | {r['tau_obs']} | " + " | ".join(cell(r, m) for m in MODELS)
                   + f" | {r['bayes']:.3f} |\n" for r in rows)
    return (f"## Test rooms: next-state accuracy over the {p.horizon} transitions after tau_obs observed\n\n"
            f"Mean ± half-width of the 95% interval over {p.seeds} training seeds.\n\n{head}{body}")


def _plot(ctx: Context, p: Params, rows: list[dict], name: str, title: str) -> str:
    ks = sorted({r["k"] for r in rows})
    fig, axes = plt.subplots(1, len(p.tau_obs), figsize=(4 * len(p.tau_obs), 3.8), sharey=True, squeeze=False)
    lines = ("apc", "gru", "no_context")  # copy (about 0.3: the agent rarely bumps) is named in each title
    low = min(min(r[m] if r[f"{m}_ci95"] is None else r[f"{m}_ci95"][0] for m in lines) for r in rows)
    for ax, t in zip(axes[0], p.tau_obs, strict=True):
        mine = sorted((r for r in rows if r["tau_obs"] == t), key=lambda r: r["k"])
        for m in lines:
            mean = np.array([r[m] for r in mine])
            ci = [r[f"{m}_ci95"] for r in mine]
            err = None if None in ci else np.abs(np.array(ci).T - mean)
            ax.errorbar(ks, mean, yerr=err, fmt="o-", color=COLORS[m], label=LABELS[m], capsize=3, ms=4)
        ax.plot(ks, [r["bayes"] for r in mine], "--", color=COLORS["bayes"], label=LABELS["bayes"], lw=1)
        ax.set_xscale("log")
        ax.set_xticks(ks, [str(k) for k in ks])
        ax.set_ylim(max(0.0, low - 0.02), 1.0)
        ax.set_xlabel("K, rooms in training")
        ax.set_title(f"tau_obs = {t} (copying the current cell: {mine[0]['copy']:.2f})", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel(f"next-state accuracy, next {p.horizon} transitions")
    axes[0][-1].legend(fontsize=7, loc="lower right")
    fig.suptitle(f"Rooms never seen in training ({title}); error bars: 95% interval over {p.seeds} seeds",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(ctx.out / name, dpi=120)
    plt.close(fig)
    return name

"""`baselines` (not a paper figure): APC against a monolithic GRU world model and an amortized context encoder.

All three models learn from the same walks of tau = 15 in the five built-in rooms, with the same number of
updates, batch size, learning rate and minibatches (`runloop.batch_indices`), and about the same number of
parameters. Each is scored by `future_next_state_accuracy`: the context from the first k transitions of a
held-out walk, then teacher-forced predictions of the next tau transitions of the same walk, on

- `seen`: new walks in the five training rooms, and
- `unseen`: walks in five office rooms never seen in training (examples/office.rooms, shipped as the asset
  `office.rooms`).

The context is, per model: APC, s2 inferred by gradient steps on the k transitions' prediction errors (eq. 1-2);
GRU, its hidden state after reading them; encoder, the mean-pooled code of the k transitions. For k = tau the
score is `future_next_state_accuracy` of `apclab evaluate`. "Episodes needed to adapt" is the smallest k of
`ks` at which a model reaches `adapt_fraction` of its own k = tau accuracy.

That protocol is not symmetric: APC's s2 and the encoder's c are frozen after the k context transitions, while
the GRU keeps reading the (teacher-forced) continuation, so its context grows as it predicts. The `online`
scores remove the asymmetry: every model predicts transition t of the whole walk (2 tau transitions) from all
of transitions 0..t-1 (APC: s2 after t steps of inference; encoder: c pooled over the t transitions; GRU: as
before). `*_online_future_*` averages them over t = tau..2 tau - 1, the transitions of `*_future_*`.

A reference without context is drawn too: per (cell, action), the next cell seen most often in the training
walks, pooled over the five rooms (what a model that ignores the room can do at best on the seen rooms).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch

from apclab import (
    collect,
    plots,  # noqa: F401  (selects the Agg backend)
)
from apclab.analysis import state_matches
from apclab.config import Config, ConfigError, to_dict
from apclab.data import Dataset
from apclab.envs.gridworld import MOVES, N_ACTIONS
from apclab.envs.layouts import INFERENCE_ROOMS, load_rooms, select_rooms
from apclab.evaluation import infer_dataset, prediction_scores, seen_in_training
from apclab.experiments.common import TEST_SEED, Context, train_rooms, write_results
from apclab.inference import infer
from apclab.models.apc import APC
from apclab.models.baselines import ContextEncoderModel, GRUWorldModel, gru_hidden_for_budget, n_params
from apclab.runloop import StepResult, Trainer, batch_indices
from apclab.runloop import run as run_loop
from apclab.training import to_tensors

NAME = "baselines"
CLAIM = ("Not a paper figure: APC's hierarchy (s2 generating the transition function, inferred by prediction "
         "errors) against a monolithic GRU world model and an amortized context encoder of about the same size, "
         "trained on the same walks; next-state accuracy on the continuation of held-out walks, in the training "
         "rooms and in five rooms never seen, as a function of the transitions observed first.")

MODELS = ("apc", "gru", "encoder")
LABELS = {"apc": "APC (s2 by gradient inference)", "gru": "GRU world model (monolithic)",
          "encoder": "context encoder (amortized c)"}
COLORS = {"apc": "tab:blue", "gru": "tab:orange", "encoder": "tab:green"}


@dataclass(frozen=True)
class Params:
    tau: int = 15
    """transitions per training walk, and the length of the predicted continuation"""
    eval_episodes: int = 2000
    """held-out walks per evaluation set (seen rooms, unseen rooms)"""
    ks: tuple[int, ...] = (1, 2, 3, 5, 10, 15)
    """context lengths k (transitions observed before predicting) of the adaptation curves; each in 1..tau"""
    encoder_hidden: int = 128
    """width of the context encoder's two hidden layers"""
    adapt_fraction: float = 0.9
    """adapt_k: the smallest k whose accuracy reaches this fraction of the model's own k = tau accuracy"""
    param_band: float = 0.2
    """each baseline's parameter count must lie within this fraction of APC's"""


def params_for(preset: str) -> Params:
    return Params(eval_episodes=200, encoder_hidden=16) if preset == "debug" else Params()


# A model's prediction of a continuation (s (B, T, n), a (B, T)) after a context (obs (B, k+1, n), act (B, k)).
Predictor = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


def apc_predictor(model: APC, cfg: Config) -> Predictor:
    def predict(ctx_obs, ctx_actions, s, a):
        s2 = infer(model, ctx_obs, ctx_actions, cfg.inference)  # eq. 1-2 over the k context transitions
        with torch.no_grad():
            return model.predict(s2, s, a)[0]

    return predict


def full_walks(ds: Dataset) -> tuple[torch.Tensor, torch.Tensor]:
    """Each walk and its continuation as one: obs (N, 2T+1, n), actions (N, 2T)."""
    obs = np.concatenate([ds.obs, ds.future_obs], axis=1)
    actions = np.concatenate([ds.actions, ds.future_actions], axis=1)
    return torch.as_tensor(obs, dtype=torch.float32), torch.as_tensor(actions, dtype=torch.int64)


def future_accuracy(predict: Predictor, ds: Dataset, k: int, chunk: int = 4096) -> float:
    """Context = transitions 0..k-1 of each walk; accuracy of the predictions of transitions k..k+tau-1."""
    obs, actions = full_walks(ds)
    tau = ds.tau
    hits = []
    for i in range(0, len(obs), chunk):
        o, a = obs[i : i + chunk], actions[i : i + chunk]
        pred = predict(o[:, : k + 1], a[:, :k], o[:, k : k + tau], a[:, k : k + tau])
        hits.append(state_matches(pred, o[:, k + 1 : k + tau + 1], ds.spec).float())
    return float(torch.cat(hits).mean())


def online_accuracy(predict: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], ds: Dataset,
                    chunk: int = 4096) -> np.ndarray:
    """Accuracy of the prediction of each transition t of the whole walk from transitions 0..t-1: (2T,)."""
    obs, actions = full_walks(ds)
    hits = [state_matches(predict(obs[i : i + chunk], actions[i : i + chunk]), obs[i : i + chunk, 1:], ds.spec)
            for i in range(0, len(obs), chunk)]
    return torch.cat(hits).float().mean(0).numpy()


def apc_online(model: APC, cfg: Config) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    def predict(obs, actions):
        path = infer(model, obs, actions, cfg.inference, trajectory=True)  # (B, T+1, d): s2 after t transitions
        b, t = actions.shape
        with torch.no_grad():
            pred, _ = model.predict(path[:, :-1].reshape(b * t, -1), obs[:, :-1].reshape(b * t, 1, -1),
                                    actions.reshape(b * t, 1))
        return pred.view(b, t, -1)

    return predict


def adapt_k(curve: list[float], ks: tuple[int, ...], full: float, fraction: float) -> int | None:
    """The smallest k whose accuracy is at least `fraction` of `full` (None if no k reaches it)."""
    return next((k for k, acc in zip(ks, curve, strict=True) if acc >= fraction * full), None)


class WorldModelTrainer(Trainer):
    """A baseline world model on a `Dataset`: Adam at train.lr on the model's own loss, over APC's minibatches
    (`runloop.batch_indices`), for as many updates as APC gets."""

    kind = "baseline"

    def __init__(self, model: torch.nn.Module, ds: Dataset, cfg: Config):
        self.model, self.ds, self.cfg = model, ds, cfg
        self.opt = torch.optim.Adam(model.parameters(), lr=cfg.train.lr)
        self.updates, self.batch_size = cfg.train.updates, cfg.train.batch_size
        self.run_state = {"config": to_dict(cfg), "model": type(model).__name__, "tau": ds.tau,
                          "label_names": ds.label_names}

    def step(self, step: int) -> StepResult:
        t = self.cfg.train
        obs, actions = to_tensors(self.ds, batch_indices(t.seed, step, self.ds.n_episodes, t.batch_size))
        loss = self.model.loss(obs, actions)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        return StepResult({"loss": loss.item() / self.ds.tau})


def fit(model: torch.nn.Module, ds: Dataset, cfg: Config, run: Path) -> tuple[float, float]:
    """Train `model` into the run directory `run` (metrics.jsonl, checkpoints; resumed where it holds one);
    -> (seconds, final loss per transition)."""
    result = run_loop(WorldModelTrainer(model, ds, cfg), run, resume=(run / "checkpoints").is_dir())
    return result.seconds, result.final_loss


def no_context_accuracy(train_ds: Dataset, ev: Dataset, shape: tuple[int, int]) -> float:
    """Future accuracy of `no_context_table` on the continuations of `ev`."""
    table = no_context_table(train_ds, shape)
    obs = np.concatenate([ev.obs[:, -1:], ev.future_obs], axis=1).argmax(-1)  # (N, T+1) cells
    return float((table[obs[:, :-1], ev.future_actions] == obs[:, 1:]).mean())


def no_context_table(train_ds: Dataset, shape: tuple[int, int]) -> np.ndarray:
    """(cells, actions) the majority next cell per (cell, action) over the training walks' transitions; ties
    and pairs never seen go to the move's target in an open room (clipped at the edges)."""
    h, w = shape
    n = h * w
    cell, nxt = train_ds.obs[:, :-1].argmax(-1).ravel(), train_ds.obs[:, 1:].argmax(-1).ravel()
    counts = np.zeros((n, len(MOVES), n))
    np.add.at(counts, (cell, train_ds.actions.ravel(), nxt), 1.0)
    r, c = np.divmod(np.arange(n), w)
    for a, (dr, dc) in enumerate(MOVES):
        counts[np.arange(n), a, np.clip(r + dr, 0, h - 1) * w + np.clip(c + dc, 0, w - 1)] += 0.5
    return counts.argmax(-1)


def run(ctx: Context) -> dict:
    p, cfg = ctx.params, ctx.cfg
    _check(p, cfg)
    if cfg.train.threads:
        torch.set_num_threads(cfg.train.threads)
    rooms = select_rooms(load_rooms(), INFERENCE_ROOMS, "<builtin>")
    office = list(load_rooms(None, builtin="office.rooms").values())
    n, n_act = rooms[0].shape[0] * rooms[0].shape[1], N_ACTIONS  # one-hot positions, four moves
    counts = {"apc": n_params(APC(cfg.model, n, n_act))}  # checked before anything is trained

    gru_hidden = gru_hidden_for_budget(counts["apc"], n, n_act)
    torch.manual_seed(cfg.train.seed)
    gru = GRUWorldModel(n, n_act, gru_hidden)
    torch.manual_seed(cfg.train.seed)
    encoder = ContextEncoderModel(cfg.model, n, n_act, p.encoder_hidden)
    counts |= {"gru": n_params(gru), "encoder": n_params(encoder)}
    for m in ("gru", "encoder"):
        ratio = counts[m] / counts["apc"]
        if abs(ratio - 1) > p.param_band:
            hint = " (change exp.encoder_hidden)" if m == "encoder" else ""
            raise ConfigError(f"baselines: the {m} model has {counts[m]} parameters, {ratio:.2f} x APC's "
                              f"{counts['apc']}, outside exp.param_band = {p.param_band}{hint}")
    apc, train_ds, _ = train_rooms(ctx, "apc", rooms, p.tau, cfg.train.episodes)
    final_loss = {}
    for tag, model in (("gru", gru), ("encoder", encoder)):
        ctx.log(f"[{tag}] training {counts[tag]} parameters for {cfg.train.updates} updates of "
                f"{cfg.train.batch_size} walks")
        seconds, final_loss[tag] = fit(model, train_ds, cfg, ctx.out / "runs" / tag)
        ctx.timings[f"train_{tag}_seconds"] = seconds
        model.eval()

    t0 = time.perf_counter()
    sets = {"seen": collect.rooms(rooms, p.eval_episodes, p.tau, seed=TEST_SEED),  # walks no choice was made on
            "unseen": collect.rooms(office, p.eval_episodes, p.tau, seed=TEST_SEED)}
    gru_predict, enc_predict = _no_grad(gru.predict_after), _no_grad(encoder.predict_after)
    predictors = {"apc": apc_predictor(apc, cfg), "gru": gru_predict, "encoder": enc_predict}
    online = {"apc": apc_online(apc, cfg), "gru": _no_grad(gru.predict_online),
              "encoder": _no_grad(encoder.predict_online)}
    metrics: dict = {f"{m}_params": counts[m] for m in MODELS}
    metrics |= {"gru_hidden": gru_hidden, "encoder_hidden": p.encoder_hidden,
                "gru_params_ratio": counts["gru"] / counts["apc"],
                "encoder_params_ratio": counts["encoder"] / counts["apc"],
                "gru_final_loss": final_loss["gru"], "encoder_final_loss": final_loss["encoder"]}
    curves: dict[str, list[float]] = {}
    for split, ev in sets.items():
        m_split, c_split = _score(split, ev, apc, cfg, predictors, online, p)
        metrics |= m_split | {f"no_context_future_{split}": no_context_accuracy(train_ds, ev, rooms[0].shape),
                              f"test_walks_in_training_share_{split}": float(seen_in_training(train_ds, ev).mean())}
        curves |= c_split
    metrics["ks"] = list(p.ks)
    metrics |= {f"{key}_curve": curve for key, curve in curves.items()}
    ctx.timings["evaluate_seconds"] = time.perf_counter() - t0
    figures = [_plot(ctx, p.ks, curves, metrics), _plot_online(ctx, p.tau, curves, metrics)]
    return write_results(ctx, NAME, CLAIM, metrics, figures, notes=_table(ctx, p, metrics, curves))


def _score(split: str, ev: Dataset, apc: APC, cfg: Config, predictors: dict[str, Predictor],
           online: dict[str, Callable], p: Params) -> tuple[dict, dict[str, list[float]]]:
    """Future accuracy at k = tau, the curve over `ks`, adapt_k and the online scores of every model on `ev`."""
    metrics = {f"apc_future_{split}": prediction_scores(apc, ev, infer_dataset(apc, ev, cfg))
               ["future_next_state_accuracy"]}
    curves = {}
    for m in MODELS:
        if m != "apc":
            metrics[f"{m}_future_{split}"] = future_accuracy(predictors[m], ev, p.tau)
        curves[f"{m}_{split}"] = [future_accuracy(predictors[m], ev, k) for k in p.ks]
        metrics[f"{m}_adapt_k_{split}"] = adapt_k(curves[f"{m}_{split}"], p.ks, metrics[f"{m}_future_{split}"],
                                                  p.adapt_fraction)
        by_t = online_accuracy(online[m], ev)  # (2 tau,)
        curves[f"{m}_online_{split}"] = by_t[1:].tolist()  # t = 1..2 tau - 1: at least one transition seen
        metrics[f"{m}_online_future_{split}"] = float(by_t[p.tau :].mean())
    return metrics, curves


def _no_grad(f: Predictor) -> Predictor:
    return torch.no_grad()(f)


def _check(p: Params, cfg: Config) -> None:
    if cfg.model.variant != "basis":
        raise ConfigError(f"baselines: model.variant must be 'basis' (the encoder reuses its basis transition), "
                          f"got {cfg.model.variant!r}")
    if p.tau < 1:
        raise ConfigError(f"exp.tau: must be >= 1, got {p.tau}")
    if not p.ks or any(not isinstance(k, int) or not 1 <= k <= p.tau for k in p.ks):
        raise ConfigError(f"exp.ks: must be integers in 1..tau = {p.tau}, got {p.ks!r}")
    if not 0 < p.adapt_fraction <= 1:
        raise ConfigError(f"exp.adapt_fraction: must be in (0, 1], got {p.adapt_fraction}")


def _table(ctx: Context, p: Params, metrics: dict, curves: dict[str, list[float]]) -> str:
    head = ("| model | parameters | train s | future acc. seen | future acc. unseen | adapt k seen | "
            "adapt k unseen | online future seen | online future unseen |\n|---|---|---|---|---|---|---|---|---|\n")
    rows = "".join(
        f"| {LABELS[m]} | {metrics[f'{m}_params']} | {ctx.timings.get(f'train_{m}_seconds', float('nan')):.0f} | "
        f"{metrics[f'{m}_future_seen']:.3f} | {metrics[f'{m}_future_unseen']:.3f} | "
        f"{metrics[f'{m}_adapt_k_seen']} | {metrics[f'{m}_adapt_k_unseen']} | "
        f"{metrics[f'{m}_online_future_seen']:.3f} | {metrics[f'{m}_online_future_unseen']:.3f} |\n"
        for m in MODELS)
    rows += (f"| no context (majority next cell) | - | - | {metrics['no_context_future_seen']:.3f} | "
             f"{metrics['no_context_future_unseen']:.3f} | - | - | {metrics['no_context_future_seen']:.3f} | "
             f"{metrics['no_context_future_unseen']:.3f} |\n")
    ks = " | ".join(f"k = {k}" for k in p.ks)
    curve_head = f"| model, rooms | {ks} |\n|---|{'---|' * len(p.ks)}\n"
    curve_rows = "".join(f"| {m}, {split} | " + " | ".join(f"{v:.3f}" for v in curves[f'{m}_{split}']) + " |\n"
                         for m in MODELS for split in ("seen", "unseen"))
    return (f"## Comparison\n\n{head}{rows}\nadapt k: smallest k reaching {p.adapt_fraction:.0%} of the model's "
            f"own k = tau = {p.tau} accuracy.\n\n## Future accuracy after k observed transitions\n\n"
            f"{curve_head}{curve_rows}\nonline: every model predicts transition t of the walk from transitions "
            f"0..t-1 (the GRU's protocol for all three), averaged over t = {p.tau}..{2 * p.tau - 1}.\n")


def _plot(ctx: Context, ks: tuple[int, ...], curves: dict[str, list[float]], metrics: dict) -> str:
    fig, ax = plt.subplots(figsize=(9, 4.5))
    for m in MODELS:
        ax.plot(ks, curves[f"{m}_seen"], "o-", color=COLORS[m], label=f"{LABELS[m]}, seen rooms")
        ax.plot(ks, curves[f"{m}_unseen"], "s--", color=COLORS[m], label=f"{LABELS[m]}, unseen rooms")
    ax.axhline(metrics["no_context_future_seen"], color="grey", ls="-", lw=1, label="no context, seen rooms")
    ax.axhline(metrics["no_context_future_unseen"], color="grey", ls="--", lw=1, label="no context, unseen rooms")
    ax.set_xlabel("k, transitions observed before predicting")
    ax.set_ylabel("next-state accuracy on the next tau transitions")
    ax.set_xticks(list(ks))
    low = min(min(curves[f"{m}_{s}"]) for m in MODELS for s in ("seen", "unseen")) - 0.05
    ax.set_ylim(max(0.0, np.floor(low * 10) / 10), 1.01)  # chance is 1/25; the curves live far above it
    ax.set_title("Future next-state accuracy vs context length (solid: training rooms, dashed: unseen)",
                 fontsize=9)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    fig.savefig(ctx.out / "future_accuracy_by_k.png", dpi=120)
    plt.close(fig)
    return "future_accuracy_by_k.png"


def _plot_online(ctx: Context, tau: int, curves: dict[str, list[float]], metrics: dict) -> str:
    t = np.arange(1, 2 * tau)
    fig, ax = plt.subplots(figsize=(9, 4.5))
    for m in MODELS:
        ax.plot(t, curves[f"{m}_online_seen"], "-", color=COLORS[m], label=f"{LABELS[m]}, seen rooms")
        ax.plot(t, curves[f"{m}_online_unseen"], "--", color=COLORS[m], label=f"{LABELS[m]}, unseen rooms")
    ax.axhline(metrics["no_context_future_seen"], color="grey", ls="-", lw=1, label="no context, seen rooms")
    ax.axhline(metrics["no_context_future_unseen"], color="grey", ls="--", lw=1, label="no context, unseen rooms")
    ax.axvline(tau - 0.5, color="k", lw=0.5, ls=":")
    low = min(min(curves[f"{m}_online_{s}"]) for m in MODELS for s in ("seen", "unseen")) - 0.05
    ax.set_ylim(max(0.0, np.floor(low * 10) / 10), 1.01)
    ax.set_xlabel("t, transitions observed before predicting transition t")
    ax.text(tau - 0.2, 1.0, "continuation ->", fontsize=7, va="top")
    ax.set_ylabel("next-state accuracy of transition t")
    ax.set_title("Online: every model uses all transitions so far (solid: training rooms, dashed: unseen)",
                 fontsize=9)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    fig.savefig(ctx.out / "online_accuracy_by_t.png", dpi=120)
    plt.close(fig)
    return "online_accuracy_by_t.png"

"""`apclab evaluate`: the metrics of a trained model (docs/core.md) on a dataset of episodes."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from apclab.analysis import cluster_scores, knn_accuracy, knn_accuracy_with_ties, state_matches
from apclab.bayes import predictive_ceiling, room_ceiling, room_posterior
from apclab.config import Config
from apclab.data import Dataset
from apclab.envs.gridworld import Layout
from apclab.envs.layouts import parse_rooms
from apclab.errors import ApclabError
from apclab.inference import infer
from apclab.models.apc import APC
from apclab.runloop import warn
from apclab.training import to_tensors

CHUNK = 4096  # episodes inferred at once: bounds memory on big datasets


def infer_dataset(model: APC, ds: Dataset, cfg: Config, trajectory: bool = False,
                  progress: Callable[[int], None] | None = None) -> np.ndarray:
    """Final s2 (N, d) of every episode, or the whole path (N, T+1, d). `progress(k)` after each chunk of k
    episodes."""
    out = []
    for i in range(0, ds.n_episodes, CHUNK):
        obs, act = to_tensors(ds, np.arange(i, min(i + CHUNK, ds.n_episodes)))
        out.append(infer(model, obs, act, cfg.inference, trajectory=trajectory).numpy())
        if progress is not None:
            progress(len(obs))
    return np.concatenate(out)


@torch.no_grad()
def prediction_scores(model: APC, ds: Dataset, s2: np.ndarray) -> dict[str, float]:
    """Next-state accuracy and MSE under each episode's final s2, and on the walk's continuation."""
    spec = ds.spec
    hits, sq, fut = [], [], []
    for i in range(0, ds.n_episodes, CHUNK):
        idx = np.arange(i, min(i + CHUNK, ds.n_episodes))
        obs, act = to_tensors(ds, idx)
        z = torch.as_tensor(s2[idx])
        pred, h = model.predict(z, obs[:, :-1], act)
        hits.append(state_matches(pred, obs[:, 1:], spec).float().mean(1))
        sq.append(((pred - obs[:, 1:]) ** 2).sum(-1).mean(1))
        if ds.future_obs is not None:
            # s2 from the first tau transitions, then the next tau of the same walk (h carried on for the RNN).
            fo = torch.as_tensor(ds.future_obs[idx], dtype=torch.float32)
            fa = torch.as_tensor(ds.future_actions[idx], dtype=torch.int64)
            inputs = torch.cat([obs[:, -1:], fo[:, :-1]], dim=1)
            fpred, _ = model.predict(z, inputs, fa, h if model.recurrent else None)
            fut.append(state_matches(fpred, fo, spec).float().mean(1))
    out = {"next_state_accuracy": float(torch.cat(hits).mean()), "prediction_mse": float(torch.cat(sq).mean())}
    if fut:
        out["future_next_state_accuracy"] = float(torch.cat(fut).mean())
    return out


def _room_layout(ds: Dataset) -> Layout | None:
    if ds.meta.get("generator") != "rooms":
        return None
    rooms = parse_rooms(ds.meta["rooms"], "dataset meta")
    return Layout.from_rooms([rooms[n] for n in ds.label_names])


def bayes_ceiling(ds: Dataset) -> np.ndarray | None:
    """The exact room-accuracy ceiling after each step (T+1,), E[max posterior] (bayes.py), for gridworld room
    data; None for other data."""
    layout = _room_layout(ds)
    if layout is None:
        return None
    post = room_posterior(layout, ds.obs, ds.actions, ds.meta["obs_mode"], int(ds.meta.get("patch", 3)))
    return room_ceiling(post)


def bayes_future_ceiling(ds: Dataset) -> float | None:
    """The ceiling of `future_next_state_accuracy`: the posterior predictive's accuracy on the walk's
    continuation, each next observation given every observation before it (bayes.py); None where the data has
    no continuation or is not gridworld room data."""
    layout = _room_layout(ds)
    if layout is None or ds.future_obs is None:
        return None
    obs = np.concatenate([ds.obs, ds.future_obs], axis=1)
    actions = np.concatenate([ds.actions, ds.future_actions], axis=1)
    curve = predictive_ceiling(layout, obs, actions, ds.meta["obs_mode"], int(ds.meta.get("patch", 3)),
                               first=ds.tau)
    return float(curve.mean())


def trivial_baselines(train_ds: Dataset, ds: Dataset, labels: np.ndarray, k: int, reference: int) -> dict:
    """What needs no model, beside every score: next-state accuracy of copying the last observation (on the walk
    and on its continuation), and room accuracy of a k-NN on the raw observations (the first one alone, and the
    whole walk flattened), fit on the same reference episodes as the s2 classifier."""
    spec = ds.spec
    obs = torch.as_tensor(ds.obs, dtype=torch.float32)
    out = {"copy_next_state_accuracy": float(state_matches(obs[:, :-1], obs[:, 1:], spec).float().mean())}
    if ds.future_obs is not None:
        fo = torch.as_tensor(ds.future_obs, dtype=torch.float32)
        before = torch.cat([obs[:, -1:], fo[:, :-1]], dim=1)
        out["copy_future_next_state_accuracy"] = float(state_matches(before, fo, spec).float().mean())
    ref = train_ds.subset(np.arange(min(reference, train_ds.n_episodes)))
    known = labels >= 0
    if known.any() and ref.obs.shape[1:] == ds.obs.shape[1:]:
        # raw observations tie everywhere (every walk from the same cell is as near as any other): the vote
        # takes all the ties, so the baseline does not depend on the reference walks' order
        out["raw_first_knn_room_accuracy"] = knn_accuracy_with_ties(ref.obs[:, 0], ref.labels, ds.obs[known, 0],
                                                                    labels[known], k)
        out["raw_walk_knn_room_accuracy"] = knn_accuracy_with_ties(
            ref.obs.reshape(ref.n_episodes, -1), ref.labels, ds.obs[known].reshape(int(known.sum()), -1),
            labels[known], k)
    return out


def _rows(x: np.ndarray) -> np.ndarray:
    """Each episode's array as one opaque value (a void scalar of its bytes), for exact comparison."""
    x = np.ascontiguousarray(x.reshape(x.shape[0], -1))
    return x.view(np.dtype((np.void, x.dtype.itemsize * x.shape[1])))[:, 0]


def seen_in_training(train_ds: Dataset, ds: Dataset) -> np.ndarray:
    """(N,) bool: episode n of `ds` occurs verbatim among the training walks (same observations, same actions).
    Short walks in small rooms repeat by chance; a score on them partly measures memory."""
    if train_ds.obs.shape[1:] != ds.obs.shape[1:]:  # _walk_rows compares values (float64), not stored types
        return np.zeros(ds.n_episodes, dtype=bool)
    return np.isin(_walk_rows(ds), _walk_rows(train_ds))


def _walk_rows(d: Dataset) -> np.ndarray:
    return _rows(np.concatenate([d.obs.reshape(d.n_episodes, -1).astype(np.float64),
                                 d.actions.astype(np.float64)], axis=1))


OVERLAP_REPORTED = 0.10  # above this share of test walks seen in training, scores on the unseen ones are added


def map_labels(train_names: list[str], ds: Dataset) -> np.ndarray:
    """The dataset's labels as indices into the training label names (-1 where the name is unknown)."""
    lookup = {n: i for i, n in enumerate(train_names)}
    table = np.array([lookup.get(n, -1) for n in ds.label_names])
    return table[ds.labels]


def reference_s2(model: APC, cfg: Config, train_ds: Dataset,
                 progress: Callable[[int], None] | None = None) -> np.ndarray:
    """The final s2 of the reference episodes the room classifier is fit on (`train_ds`'s first ones)."""
    n_ref = min(cfg.eval.reference_episodes, train_ds.n_episodes)
    return infer_dataset(model, train_ds.subset(np.arange(n_ref)), cfg, progress=progress)


def evaluate(model: APC, cfg: Config, train_ds: Dataset, ds: Dataset, overlap: bool = True,
             ref_s2: np.ndarray | None = None,
             progress: Callable[[int, int, dict | None], None] | None = None) -> dict[str, float]:
    """Every metric of `apclab evaluate` on `ds`, the kNN room classifier fit on `train_ds`'s first episodes
    (their s2 `ref_s2`, inferred here unless given: `reference_s2`). `progress(done, total, None)` counts the
    episodes whose s2 is inferred (those of `ds`, then the reference ones), the bulk of the time.
    `test_walks_in_training_share` is the share of `ds`'s walks that occur verbatim in `train_ds`; above
    OVERLAP_REPORTED, the scores on the other walks follow as `unseen_*`."""
    if ds.obs_dim != model.obs_dim:
        raise ApclabError(f"evaluate: the dataset has {ds.obs_dim} values per observation, the model was "
                          f"trained on {model.obs_dim}")
    if int(ds.actions.max(initial=0)) >= model.n_actions:
        raise ApclabError(f"evaluate: the dataset has actions up to {int(ds.actions.max())}, the model knows "
                          f"{model.n_actions}")
    n_ref = min(cfg.eval.reference_episodes, train_ds.n_episodes)
    if cfg.eval.knn_k > n_ref:
        raise ApclabError(f"eval.knn_k = {cfg.eval.knn_k}: more neighbours than the {n_ref} reference episodes the "
                          f"room classifier is fit on; lower it or raise eval.reference_episodes")
    unknown = sorted(set(ds.label_names) - set(train_ds.label_names))
    if unknown and set(map_labels(train_ds.label_names, ds)) == {-1}:
        warn(f"evaluate: none of the dataset's contexts ({', '.join(unknown)}) was trained on; room_accuracy is "
             f"null (the other metrics hold)")
    total = ds.n_episodes + (n_ref if ref_s2 is None else 0)
    done = [0]

    def count(k: int) -> None:
        done[0] += k
        if progress is not None:
            progress(done[0], total, None)

    s2 = infer_dataset(model, ds, cfg, progress=count)
    ref = train_ds.subset(np.arange(n_ref))
    ref_s2 = reference_s2(model, cfg, train_ds, progress=count) if ref_s2 is None else ref_s2
    labels = map_labels(train_ds.label_names, ds)
    known = labels >= 0
    metrics: dict[str, float] = {"n_episodes": int(ds.n_episodes)}
    metrics["room_accuracy"] = (knn_accuracy(ref_s2, ref.labels, s2[known], labels[known], cfg.eval.knn_k)
                                if known.any() else float("nan"))
    metrics.update(cluster_scores(s2, ds.labels))
    metrics.update(prediction_scores(model, ds, s2))
    ceiling = bayes_ceiling(ds)
    if ceiling is not None:
        metrics["bayes_room_accuracy"] = float(ceiling[-1])
        metrics["room_accuracy_ratio"] = metrics["room_accuracy"] / float(ceiling[-1])
    metrics.update(trivial_baselines(train_ds, ds, labels, cfg.eval.knn_k, cfg.eval.reference_episodes))
    future = bayes_future_ceiling(ds)
    if future is not None:
        metrics["bayes_future_next_state_accuracy"] = future
    if overlap:
        seen = seen_in_training(train_ds, ds)
        metrics["test_walks_in_training_share"] = float(seen.mean())
        if seen.mean() > OVERLAP_REPORTED and (~seen).any():  # the same s2, on the walks never trained on
            keep = np.flatnonzero(~seen)
            sub, sub_known = ds.subset(keep), known[keep]
            metrics["unseen_n_episodes"] = int(len(keep))
            metrics["unseen_room_accuracy"] = (
                knn_accuracy(ref_s2, ref.labels, s2[keep][sub_known], labels[keep][sub_known], cfg.eval.knn_k)
                if sub_known.any() else float("nan"))
            if ceiling is not None:
                metrics["unseen_bayes_room_accuracy"] = float(bayes_ceiling(sub)[-1])
            scores = prediction_scores(model, sub, s2[keep])
            metrics.update({f"unseen_{k}": scores[k] for k in ("next_state_accuracy", "future_next_state_accuracy")
                            if k in scores})
    return metrics


def evaluate_held_out(model: APC, cfg: Config, train_ds: Dataset, val: Dataset, test: Dataset,
                      progress: Callable[[int, int, dict | None], None] | None = None) -> tuple[dict, dict]:
    """`evaluate` on the test walks and on the validation walks (their overlap with training not counted), with one
    inference of the reference walks for both. `progress` counts the test walks' episodes."""
    ref_s2 = reference_s2(model, cfg, train_ds)
    return (evaluate(model, cfg, train_ds, test, ref_s2=ref_s2, progress=progress),
            evaluate(model, cfg, train_ds, val, overlap=False, ref_s2=ref_s2))

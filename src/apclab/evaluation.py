"""`apclab evaluate`: the metrics of a trained model (docs/core.md) on a dataset of episodes."""

from __future__ import annotations

import numpy as np
import torch

from apclab.analysis import cluster_scores, knn_accuracy, state_matches
from apclab.bayes import predictive_ceiling, room_ceiling, room_posterior
from apclab.config import Config
from apclab.data import Dataset
from apclab.envs.gridworld import Layout
from apclab.envs.layouts import parse_rooms
from apclab.errors import ApclabError
from apclab.inference import infer
from apclab.models.apc import APC
from apclab.training import to_tensors

CHUNK = 4096  # episodes inferred at once: bounds memory on big datasets


def infer_dataset(model: APC, ds: Dataset, cfg: Config, trajectory: bool = False) -> np.ndarray:
    """Final s2 (N, d) of every episode, or the whole path (N, T+1, d)."""
    out = []
    for i in range(0, ds.n_episodes, CHUNK):
        obs, act = to_tensors(ds, np.arange(i, min(i + CHUNK, ds.n_episodes)))
        out.append(infer(model, obs, act, cfg.inference, trajectory=trajectory).numpy())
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


def map_labels(train_names: list[str], ds: Dataset) -> np.ndarray:
    """The dataset's labels as indices into the training label names (-1 where the name is unknown)."""
    lookup = {n: i for i, n in enumerate(train_names)}
    table = np.array([lookup.get(n, -1) for n in ds.label_names])
    return table[ds.labels]


def evaluate(model: APC, cfg: Config, train_ds: Dataset, ds: Dataset) -> dict[str, float]:
    if ds.obs_dim != model.obs_dim:
        raise ApclabError(f"evaluate: the dataset has {ds.obs_dim} values per observation, the model was "
                          f"trained on {model.obs_dim}")
    if int(ds.actions.max(initial=0)) >= model.n_actions:
        raise ApclabError(f"evaluate: the dataset has actions up to {int(ds.actions.max())}, the model knows "
                          f"{model.n_actions}")
    s2 = infer_dataset(model, ds, cfg)
    ref = train_ds.subset(np.arange(min(cfg.eval.reference_episodes, train_ds.n_episodes)))
    ref_s2 = infer_dataset(model, ref, cfg)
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
    future = bayes_future_ceiling(ds)
    if future is not None:
        metrics["bayes_future_next_state_accuracy"] = future
    return metrics



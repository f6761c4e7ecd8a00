"""Metrics on inferred abstract states and predicted observations (`evaluate --json`, docs/core.md)."""

from __future__ import annotations

import numpy as np
import torch
from sklearn.cluster import KMeans
from sklearn.decomposition import PCA
from sklearn.metrics import adjusted_rand_score, silhouette_score
from sklearn.neighbors import KNeighborsClassifier


def state_matches(pred: torch.Tensor, true: torch.Tensor, spec: list[dict]) -> torch.Tensor:
    """(...) bool: the predicted observation equals the true one, segment by segment of `spec`:
    `onehot` by argmax, `binary` by threshold 0.5, `integer` by rounding, `real` within 0.5."""
    ok = torch.ones(pred.shape[:-1], dtype=torch.bool, device=pred.device)
    start = 0
    for seg in spec:
        p, t = pred[..., start : start + seg["size"]], true[..., start : start + seg["size"]]
        start += seg["size"]
        if seg["kind"] == "onehot":
            ok &= p.argmax(-1) == t.argmax(-1)
        elif seg["kind"] == "binary":
            ok &= ((p > 0.5) == (t > 0.5)).all(-1)
        elif seg["kind"] == "integer":
            ok &= (p.round() == t).all(-1)
        else:
            ok &= ((p - t).abs() < 0.5).all(-1)
    return ok


def wilson_ci95(share: float, n: int) -> list[float]:
    """The 95% Wilson score interval of a share observed on `n` independent trials (a binomial proportion)."""
    z = 1.959963984540054
    centre = (share + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * np.sqrt(share * (1 - share) / n + z * z / (4 * n * n))
    return [float(centre - half), float(centre + half)]


def knn_accuracy(ref_s2: np.ndarray, ref_labels: np.ndarray, s2: np.ndarray, labels: np.ndarray, k: int) -> float:
    """Room accuracy: a k-NN classifier fit on reference s2 (the training episodes), scored on `s2`."""
    knn = KNeighborsClassifier(n_neighbors=min(k, len(ref_s2)))
    knn.fit(ref_s2, ref_labels)
    return float(knn.score(s2, labels))


def cluster_scores(s2: np.ndarray, labels: np.ndarray, seed: int = 0) -> dict[str, float]:
    """`ari`: KMeans with one cluster per label vs the labels; `silhouette` of the true labelling."""
    k = len(np.unique(labels))
    if k < 2 or len(s2) <= k:
        return {"ari": float("nan"), "silhouette": float("nan")}
    pred = KMeans(n_clusters=k, n_init=10, random_state=seed).fit_predict(s2)
    return {"ari": float(adjusted_rand_score(labels, pred)), "silhouette": float(silhouette_score(s2, labels))}


def pca_2d(s2: np.ndarray, fit_on: np.ndarray | None = None, n: int = 2) -> tuple[np.ndarray, PCA]:
    pca = PCA(n_components=n, random_state=0).fit(s2 if fit_on is None else fit_on)
    return pca.transform(s2), pca

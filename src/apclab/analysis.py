"""Metrics on inferred abstract states and predicted observations (`evaluate --json`, docs/core.md)."""

from __future__ import annotations

import warnings

import numpy as np
import torch
from sklearn.cluster import KMeans, SpectralClustering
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


def knn_accuracy_with_ties(ref: np.ndarray, ref_labels: np.ndarray, x: np.ndarray, labels: np.ndarray, k: int,
                           chunk: int = 512) -> float:
    """Room accuracy of a k-NN vote that does not depend on the order of the reference set: every reference
    point as near as the k-th nearest votes (R's `class::knn` convention), and where labels tie for the most
    votes a query scores 1/m for m tied labels, its true one among them (the expected accuracy of a random
    tie-break). For raw observations, where distances are square roots of whole numbers and ties are the rule
    (the first cell of a walk ties with every walk that starts there); `knn_accuracy` is scikit-learn's, whose
    ties go to the earlier reference point. ref (R, D), x (N, D): compared in float64."""
    ref = np.asarray(ref, dtype=np.float64).reshape(len(ref), -1)
    x = np.asarray(x, dtype=np.float64).reshape(len(x), -1)
    names, ref_ids = np.unique(ref_labels, return_inverse=True)
    truth = np.minimum(np.searchsorted(names, labels), len(names) - 1)
    known = names[truth] == labels  # a label no reference point has is a miss
    k = min(k, len(ref))
    ref_sq = (ref * ref).sum(1)
    score = 0.0
    for lo in range(0, len(x), chunk):
        q = x[lo:lo + chunk]
        d = np.maximum((q * q).sum(1)[:, None] + ref_sq[None, :] - 2.0 * q @ ref.T, 0.0)  # squared distances
        kth = np.partition(d, k - 1, axis=1)[:, k - 1:k]
        near = d <= kth * (1 + 1e-9) + 1e-9  # every point as near as the k-th (rounding of equal distances)
        votes = np.stack([(near & (ref_ids == c)[None, :]).sum(1) for c in range(len(names))], axis=1)
        top = votes == votes.max(1, keepdims=True)
        hit = top[np.arange(len(q)), truth[lo:lo + chunk]] & known[lo:lo + chunk]
        score += float((hit / top.sum(1)).sum())
    return score / len(x)


def cluster_scores(s2: np.ndarray, labels: np.ndarray, seed: int = 0) -> dict[str, float]:
    """`ari`: KMeans with one cluster per label vs the labels; `silhouette` of the true labelling."""
    k = len(np.unique(labels))
    if k < 2 or len(s2) <= k:
        return {"ari": float("nan"), "silhouette": float("nan")}
    pred = KMeans(n_clusters=k, n_init=10, random_state=seed).fit_predict(s2)
    return {"ari": float(adjusted_rand_score(labels, pred)), "silhouette": float(silhouette_score(s2, labels))}


def spectral_ari(x: np.ndarray, labels: np.ndarray, neighbours: int = 10, seed: int = 0) -> float:
    """ARI of spectral clustering (one cluster per label) on the symmetrized `neighbours`-NN graph of x, the
    labels assigned by KMeans in the embedding (scikit-learn's `SpectralClustering`): a clusterer that follows
    chains of near neighbours, where KMeans asks for round clusters. 10 neighbours, scikit-learn's default, is
    also the best of 5 / 10 / 20 on the image model's validation homes (docs/experiments/home-clusters.md)."""
    k = len(np.unique(labels))
    if k < 2 or len(x) <= k:
        return float("nan")
    with warnings.catch_warnings():  # "Graph is not fully connected": the embedding is still computed
        warnings.simplefilter("ignore", UserWarning)
        pred = SpectralClustering(k, affinity="nearest_neighbors", n_neighbors=min(neighbours, len(x) - 1),
                                  assign_labels="kmeans", random_state=seed).fit_predict(x)
    return float(adjusted_rand_score(labels, pred))


def pca_2d(s2: np.ndarray, fit_on: np.ndarray | None = None, n: int = 2) -> tuple[np.ndarray, PCA]:
    pca = PCA(n_components=n, random_state=0).fit(s2 if fit_on is None else fit_on)
    return pca.transform(s2), pca

"""How much of a trained image model's amortized `s2` is the room, and how much is where the episode stood and
looked: shares of s2's variance between groups of held-out episodes.

    python scripts/home_s2_views.py RUN_DIR [RUN_DIR ...] [--episodes 400]

RUN_DIR: a `home-clusters` output folder (its runs/model and data/heldout.frames). For each, the share of the
total variance of `s2` (sum over dimensions) that lies between the means of: the start rooms; the rooms split
by the quadrant of the episode's mean heading; by the 1.5 m cell of its mean position; by both. Beside each
split, its control: the same groups' sizes with the room's episodes dealt among them at random (more groups
take more variance by chance alone). A split above its control is variance that where the walk looked (or
stood) explains within a room: what makes one room several clusters for KMeans. Then `ari_pooled`: the same
KMeans as `ari` on the `s2` of m held-out episodes of one room pooled together (the encoder's max over their
frames' features, as over one longer walk's), m = 1, 2, 4, 8, the room's episodes dealt at random into groups of
m: what `s2` would cluster like if a walk saw m times as much of its room (a diagnostic that uses the labels to
group; no score of the experiment does). Prints one JSON object a run.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from apclab.analysis import cluster_scores
from apclab.vision.evaluation import CHUNK, heading_spans
from apclab.vision.frames import open_frames
from apclab.vision.training import load_batch, load_vision_run

CELL = 1.5  # metres: the side of the position cells


def between_share(z: np.ndarray, groups: np.ndarray) -> float:
    """The share of z's total variance (N, d) between the means of its groups (N,)."""
    centred = z - z.mean(0)
    _, inverse, counts = np.unique(groups, return_inverse=True, return_counts=True)
    means = np.zeros((len(counts), z.shape[1]))
    np.add.at(means, inverse, centred)
    means /= counts[:, None]
    return float((counts[:, None] * means**2).sum() / (centred**2).sum())


def dealt_within(groups: np.ndarray, rooms: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """groups with each room's episodes permuted among that room's group labels (sizes kept)."""
    out = groups.copy()
    for r in np.unique(rooms):
        here = np.nonzero(rooms == r)[0]
        out[here] = groups[rng.permutation(here)]
    return out


@torch.no_grad()
def context_features(model, cfg, ds, idx: np.ndarray) -> torch.Tensor:
    """The amortized encoder's per-frame features of episodes idx, (N, T+1, F): `pooled` of a row is its s2."""
    return torch.cat([model.context.features(model.context_input(load_batch(ds, idx[i : i + CHUNK], cfg,
                                                                            torch.device("cpu"))[0]))
                      for i in range(0, len(idx), CHUNK)])


@torch.no_grad()
def pooled_aris(model, f: torch.Tensor, rooms: np.ndarray, rng: np.random.Generator,
                sizes: tuple[int, ...] = (1, 2, 4, 8)) -> dict[str, float]:
    """KMeans ARI of the s2 of groups of m same-room episodes, their frames' features f pooled as one walk's."""
    out = {}
    for m in sizes:
        groups, labels = [], []
        for r in np.unique(rooms):
            here = rng.permutation(np.nonzero(rooms == r)[0])
            groups += [here[j : j + m] for j in range(0, len(here) - m + 1, m)]
            labels += [r] * (len(here) // m)
        z = model.context.pooled(torch.stack([f[g].flatten(0, 1) for g in groups])).numpy()
        out[str(m)] = cluster_scores(z, np.array(labels))["ari"]
    return out


def views(run: Path, episodes: int) -> dict:
    model, cfg, _ = load_vision_run(run / "runs" / "model")
    model.eval()
    ds = open_frames(run / "data" / "heldout.frames")
    idx = np.arange(min(episodes, ds.n_episodes))
    f = context_features(model, cfg, ds, idx)  # read once: s2 and the pooled walks both come from it
    with torch.no_grad():
        z = model.context.pooled(f).numpy()  # amortized_s2: all the episode's frames
    rooms = ds.labels[idx].astype(np.int64)
    pose = ds.read(idx, ("pose",))["pose"].astype(np.float64)
    heading = np.angle(np.exp(1j * pose[..., 2]).mean(1))  # the episode's mean heading, in (-pi, pi]
    quadrant = np.floor((heading + np.pi) / (np.pi / 2)).astype(np.int64) % 4
    cell = np.floor(pose[:, :, 0].mean(1) / CELL).astype(np.int64) * 1000 + np.floor(
        pose[:, :, 1].mean(1) / CELL).astype(np.int64)
    splits = {"heading quadrant": rooms * 4 + quadrant, "position cell": rooms * 10**6 + cell,
              "both": (rooms * 10**6 + cell) * 4 + quadrant}
    rng = np.random.default_rng(0)
    spans = heading_spans(ds, idx)
    return {"run": str(run), "episodes": len(idx), "heading_span_deg_median": float(np.median(spans)),
            "rooms": between_share(z, rooms),
            "splits": {name: {"groups": int(len(np.unique(g))), "share": between_share(z, g),
                              "control": between_share(z, dealt_within(g, rooms, rng))}
                       for name, g in splits.items()},
            "ari_pooled": pooled_aris(model, f, rooms, rng)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--episodes", type=int, default=400)
    args = ap.parse_args()
    rows = [views(run, args.episodes) for run in args.runs]
    for r in rows:
        print(json.dumps(r))
    print("\n| run | rooms | rooms x heading quadrant (control) | x position cell (control) | x both (control) "
          "| ari_pooled m = 1 / 2 / 4 / 8 |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        s = r["splits"]
        print(f"| {r['run']} | {r['rooms']:.2f} | " + " | ".join(
            f"{s[k]['share']:.2f} ({s[k]['control']:.2f})" for k in ("heading quadrant", "position cell", "both"))
            + " | " + " / ".join(f"{v:.3f}" for v in r["ari_pooled"].values()) + " |")


if __name__ == "__main__":
    main()

"""Where a trained image model's amortized encoder loses the room: the same 5-NN and KMeans as `s2`'s scores on
each stage between the frames and `s2`.

    python scripts/home_s2_layers.py RUN_DIR [--episodes 400] [--reference 400]

RUN_DIR: a `home-clusters` output folder (its runs/model and data/). Stages, for the held-out episodes (the
kNN fit on the first `--reference` training episodes, as the experiment fits it): the raw baselines
(`vision.evaluation.raw_features`), the encoder's convolution features pooled over positions and frames (what
the MLP reads), each hidden layer of the MLP, and `s2`; and the same stages of an encoder at its initialisation
(the run's config and seed: the weights its training started from): what random convolutions pooled the same
way keep. Prints one JSON object and a table.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from apclab.vision.evaluation import CHUNK, raw_features, room_scores
from apclab.vision.frames import open_frames
from apclab.vision.model import VisionAPC
from apclab.vision.training import load_batch, load_vision_run


@torch.no_grad()
def stages(model: VisionAPC, ds, idx: np.ndarray, cfg) -> dict[str, np.ndarray]:
    """The encoder's pooled features, each hidden layer of its MLP and s2, for episodes idx: name -> (N, D)."""
    enc = model.context
    if enc.pool != "max":
        raise SystemExit(f"this script reads the `max` pooling of the preset, not {enc.pool!r}")
    out: dict[str, list] = {}
    for i in range(0, len(idx), CHUNK):
        x, _, _ = load_batch(ds, idx[i : i + CHUNK], cfg, torch.device("cpu"))
        h = enc.features(model.context_input(x)).amax(1)
        out.setdefault("pooled features", []).append(h)
        layers = list(enc.mix)
        for j, layer in enumerate(layers):
            h = layer(h)
            if isinstance(layer, torch.nn.ReLU):
                out.setdefault(f"MLP hidden {j // 2 + 1}", []).append(h)
        out.setdefault("s2", []).append(h)
    return {k: torch.cat(v).numpy() for k, v in out.items()}


def scores(fit: dict, got: dict, ref_labels, labels, k: int) -> dict[str, dict[str, float]]:
    """`room_scores` of each stage, and how many numbers it has."""
    return {name: {**row, "dims": int(got[name].shape[1])}
            for name, row in room_scores(fit, got, ref_labels, labels, k).items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("--episodes", type=int, default=400)
    ap.add_argument("--reference", type=int, default=400)
    args = ap.parse_args()
    model, cfg, _ = load_vision_run(args.run / "runs" / "model")
    model.eval()
    train, held = open_frames(args.run / "data" / "train.frames"), open_frames(args.run / "data" / "heldout.frames")
    idx, ref = np.arange(min(args.episodes, held.n_episodes)), np.arange(min(args.reference, train.n_episodes))
    labels, ref_labels, k = held.labels[idx], train.labels[ref], cfg.eval.knn_k
    rows = {f"raw {n}": v for n, v in scores(raw_features(train, ref, cfg), raw_features(held, idx, cfg),
                                             ref_labels, labels, k).items()}
    rows |= {f"trained: {n}": v for n, v in scores(stages(model, train, ref, cfg), stages(model, held, idx, cfg),
                                                   ref_labels, labels, k).items()}
    torch.manual_seed(cfg.train.seed)  # the run's initialisation
    fresh = VisionAPC(cfg, model.size, model.n_actions).eval()
    rows |= {f"untrained: {n}": v for n, v in scores(stages(fresh, train, ref, cfg), stages(fresh, held, idx, cfg),
                                                     ref_labels, labels, k).items()}
    print(json.dumps({"run": str(args.run), "rooms": held.label_names, "episodes": len(idx),
                      "reference": len(ref), "stages": rows}))
    print("\n| stage | numbers | room_accuracy (5-NN) | ari (KMeans) |\n|---|---|---|---|")
    for name, r in rows.items():
        print(f"| {name} | {r['dims']} | {r['room_accuracy']:.3f} | {r['ari']:.3f} |")


if __name__ == "__main__":
    main()

"""How well `s2` could tell a home's rooms apart if it were told them: the amortized encoder trained on room labels.

    python scripts/home_supervised.py RUN_DIR [RUN_DIR ...] [--epochs 60] [--val-share 0.1] [--seed 0] [--json]

RUN_DIR: a `home-clusters` output folder (runs/model for its config, data/ for its episodes). For each, a fresh
amortized encoder of the run's config (the same x^(2) input, widths, pooling and s2 size d) with one linear
layer from s2 to the rooms is trained by cross-entropy on the room of each training episode, the labels the
experiment's model never sees. The last `--val-share` of the training episodes are kept apart and choose the
epoch (best validation accuracy); the held-out episodes the experiment scores are touched once, at the end.
On them, the experiment's own two scores of this supervised `s2` (the 5-NN room accuracy fit on the first
`reference` training episodes, KMeans' ARI), beside the run's unsupervised `s2` (its metrics.json) and, with no
network, a multinomial logistic regression on the walk's raw colour histogram (`vision.model.raw_features_of`)
fit on the same training episodes.

This is a reference, not a ceiling: a classifier given the labels bounds from below what the walks carry about
their room. Where even it stays under ARI 0.8, what one walk of the experiment sees, through this encoder, does
not hold the room well enough for the bar; where it clears the bar by far, the labels-free objective is what
falls short. One torch thread unless OMP_NUM_THREADS says otherwise. Prints a table (or one JSON object).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from sklearn.linear_model import LogisticRegression
from sklearn.metrics import adjusted_rand_score

from apclab.analysis import cluster_scores, knn_accuracy
from apclab.vision.evaluation import CHUNK
from apclab.vision.frames import FramesDataset, open_frames
from apclab.vision.model import VisionAPC, raw_features_of
from apclab.vision.training import load_batch, load_vision_run


@torch.no_grad()
def read(model: VisionAPC, ds: FramesDataset, idx: np.ndarray, cfg) -> tuple[torch.Tensor, np.ndarray]:
    """Episodes idx read from disk once: x^(2), what the amortized encoder reads, (len(idx), T+1, C, L, L), and
    the walk's colour histogram (`vision.model.raw_features_of`), (len(idx), 512)."""
    low, colours = [], []
    for i in range(0, len(idx), CHUNK):
        x = load_batch(ds, idx[i : i + CHUNK], cfg, torch.device("cpu"))[0]
        low.append(model.context_input(x))
        colours.append(raw_features_of(x, cfg.vision.low_res)["colours"])
    return torch.cat(low), torch.cat(colours).numpy()


@torch.no_grad()
def outputs(net: torch.nn.Module, low: torch.Tensor) -> torch.Tensor:
    """net on x^(2) of many episodes, 256 at a time."""
    return torch.cat([net(low[i : i + 256]) for i in range(0, len(low), 256)])


def accuracy(net: torch.nn.Module, low: torch.Tensor, y: torch.Tensor) -> float:
    return float((outputs(net, low).argmax(1) == y).float().mean())


def supervised(run: Path, epochs: int, val_share: float, seed: int) -> dict:
    own = json.loads((run / "metrics.json").read_text())
    p = own["params"]  # the run's own: how many reference and held-out episodes it scored
    trained, cfg, _ = load_vision_run(run / "runs" / "model")
    train, held = open_frames(run / "data" / "train.frames"), open_frames(run / "data" / "heldout.frames")
    names = train.label_names
    n_val = max(1, int(round(val_share * train.n_episodes)))
    fit_idx, val_idx = np.arange(train.n_episodes - n_val), np.arange(train.n_episodes - n_val, train.n_episodes)
    ref_idx = np.arange(min(p["reference"], len(fit_idx)))  # the experiment's kNN reference: the first episodes
    test_idx = np.arange(min(p["eval_episodes"], held.n_episodes))
    t0 = time.perf_counter()
    low, colours = {}, {}
    for k, ds, i in (("fit", train, fit_idx), ("val", train, val_idx), ("test", held, test_idx)):
        low[k], colours[k] = read(trained, ds, i, cfg)
    y = {"fit": torch.as_tensor(train.labels[fit_idx]), "val": torch.as_tensor(train.labels[val_idx]),
         "test": torch.as_tensor(held.labels[test_idx])}
    torch.manual_seed(seed)
    encoder = VisionAPC(cfg, trained.size, trained.n_actions).context  # a fresh one: the run's architecture
    head = torch.nn.Linear(encoder.mix[-1].out_features, len(names))  # s2 -> the rooms
    net = torch.nn.Sequential(encoder, head)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(seed)
    best, best_state, curve = -1.0, None, []
    for _ in range(epochs):
        net.train()
        for batch in torch.randperm(len(fit_idx), generator=gen).split(64):
            loss = torch.nn.functional.cross_entropy(net(low["fit"][batch]), y["fit"][batch])
            opt.zero_grad()
            loss.backward()
            opt.step()
        net.eval()
        acc = accuracy(net, low["val"], y["val"])
        curve.append(acc)
        if acc > best:
            best, best_state, fit_acc = acc, {k: v.clone() for k, v in net.state_dict().items()}, \
                accuracy(net, low["fit"], y["fit"])
    net.load_state_dict(best_state)
    z = outputs(encoder, low["test"]).numpy()
    z_ref = outputs(encoder, low["fit"][ref_idx]).numpy()  # the reference episodes are the first training ones
    guess = head(torch.as_tensor(z)).argmax(1).numpy()
    labels = y["test"].numpy()
    seconds = time.perf_counter() - t0
    raw_guess = LogisticRegression(max_iter=2000).fit(colours["fit"], y["fit"].numpy()).predict(colours["test"])
    return {"run": str(run), "home": json.loads((run / "home.json").read_text())["home"], "rooms": names,
            "fit_episodes": len(fit_idx), "val_episodes": len(val_idx), "test_episodes": len(test_idx),
            "epochs": epochs, "best_epoch": int(np.argmax(curve)) + 1, "val_accuracy_by_epoch": curve,
            "fit_accuracy_at_best_epoch": fit_acc,
            "supervised_accuracy": float((guess == labels).mean()),
            "supervised_ari_of_predictions": float(adjusted_rand_score(labels, guess)),
            "supervised_s2_room_accuracy": knn_accuracy(z_ref, train.labels[ref_idx], z, labels, cfg.eval.knn_k),
            "supervised_s2_ari": cluster_scores(z, labels)["ari"],
            "raw_colours_logistic_accuracy": float((raw_guess == labels).mean()),
            "raw_colours_logistic_ari_of_predictions": float(adjusted_rand_score(labels, raw_guess)),
            "unsupervised_s2_room_accuracy": own["room_accuracy"], "unsupervised_s2_ari": own["ari"],
            "seconds": seconds, "threads": torch.get_num_threads()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--val-share", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.epochs < 1 or not 0 < args.val_share < 1:
        ap.error(f"--epochs must be >= 1 and --val-share in (0, 1), got {args.epochs} and {args.val_share}")
    if "OMP_NUM_THREADS" not in os.environ:
        torch.set_num_threads(1)
    rows = [supervised(r, args.epochs, args.val_share, args.seed) for r in args.runs]
    if args.json:
        print(json.dumps(rows))
        return
    print("| home | rooms | unsupervised s2: ARI / 5-NN | supervised s2: ARI / 5-NN | supervised classifier: "
          "accuracy / ARI | raw colours, logistic: accuracy / ARI | best epoch |\n|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {Path(r['home']).name} | {len(r['rooms'])} | {r['unsupervised_s2_ari']:.3f} / "
              f"{r['unsupervised_s2_room_accuracy']:.3f} | {r['supervised_s2_ari']:.3f} / "
              f"{r['supervised_s2_room_accuracy']:.3f} | {r['supervised_accuracy']:.3f} / "
              f"{r['supervised_ari_of_predictions']:.3f} | {r['raw_colours_logistic_accuracy']:.3f} / "
              f"{r['raw_colours_logistic_ari_of_predictions']:.3f} | {r['best_epoch']} of {r['epochs']} |")


if __name__ == "__main__":
    main()

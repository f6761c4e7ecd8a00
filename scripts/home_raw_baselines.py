"""The trivial room baselines of `home-clusters` on homes, without training a model.

    python scripts/home_raw_baselines.py [HOME ...] [--out DIR] [--workers 2]

HOME: a home file, or `builtin` (default: the built-in home and every examples/*.home.toml). For each home,
collects the episodes `home-clusters` scores them on (at the `small` preset's parameters: the held-out
episodes, seed + 1, and the first `reference` training episodes, seed: episode i of a collection depends only on
its seed and i, so these are the experiment's own) and prints `room_accuracy_raw_*` and `ari_raw_*`
(`vision.evaluation.raw_baselines`), the numbers a run of the experiment writes beside s2's. One JSON line per
home, then a table. The collections are kept under --out (default a temporary directory, removed).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from apclab import collect
from apclab.config import preset
from apclab.experiments.home_clusters import params_for
from apclab.vision.evaluation import raw_baselines
from apclab.vision.frames import open_frames

ROOT = Path(__file__).resolve().parent.parent


def baselines(home: str, out: Path, workers: int) -> dict:
    p = params_for("small")
    cfg = preset("small")
    path = None if home == "builtin" else home
    sets = {}
    for name, episodes, seed in (("reference", p.reference, p.seed), ("heldout", p.eval_episodes, p.seed + 1)):
        where = out / Path(home).name.replace(".home.toml", "") / f"{name}.frames"
        where.parent.mkdir(parents=True, exist_ok=True)
        if not where.exists():
            collect.home(path, episodes, p.tau, where, seed=seed, workers=workers)
        sets[name] = open_frames(where)
    ref, held = sets["reference"], sets["heldout"]
    got = raw_baselines(ref, held, np.arange(held.n_episodes), np.arange(ref.n_episodes), cfg)
    return {"home": Path(home).name, "rooms": held.label_names, "n_episodes": held.n_episodes,
            "n_reference_episodes": ref.n_episodes, **got}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("homes", nargs="*", help="home files or `builtin` (default: builtin and examples/*.home.toml)")
    ap.add_argument("--out", help="keep the collections here (default: a temporary directory)")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    examples = sorted(str(f) for f in (ROOT / "examples").glob("*.home.toml"))
    homes = args.homes or ["builtin", *examples]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out) if args.out else Path(tmp)
        rows = []
        for home in homes:
            rows.append(baselines(home, out, args.workers))
            print(json.dumps(rows[-1]), flush=True)
    keys = ["room_accuracy_raw_first_frame", "room_accuracy_raw_colours", "ari_raw_first_frame", "ari_raw_colours",
            "ari_raw_colours_spectral"]
    print("\n| home | rooms | " + " | ".join(keys) + " |\n|" + "---|" * (len(keys) + 2), file=sys.stdout)
    for r in rows:
        print(f"| {r['home']} | {len(r['rooms'])} | " + " | ".join(f"{r[k]:.3f}" for k in keys) + " |")


if __name__ == "__main__":
    main()

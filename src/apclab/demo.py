"""`apclab demo`: the README's main job, end to end in a few minutes on 2 CPU cores.

Collects random walks in the five built-in rooms, trains the `small` preset, evaluates on fresh held-out
episodes (another seed), writes `metrics.json`, `summary.md` and `s2_pca.png` (final s2 coloured by room).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from apclab import collect, data
from apclab.config import preset
from apclab.envs.layouts import INFERENCE_ROOMS, load_rooms, select_rooms
from apclab.evaluation import evaluate, infer_dataset
from apclab.fileio import sha256_file, strict_json
from apclab.plots import scatter_by_label
from apclab.training import train

TAU = 15
TRAIN_EPISODES = 20_000
EVAL_EPISODES = 2_000


def run_demo(out: Path, progress: Callable | None = None, log: Callable[[str], None] = lambda s: None,
             preset_name: str = "small") -> dict:
    out.mkdir(parents=True, exist_ok=True)
    rooms = select_rooms(load_rooms(), INFERENCE_ROOMS, "<builtin>")
    train_ds = collect.rooms(rooms, TRAIN_EPISODES, TAU, seed=1)
    eval_ds = collect.rooms(rooms, EVAL_EPISODES, TAU, seed=2)
    data.save(train_ds, out / "train.npz")
    data.save(eval_ds, out / "heldout.npz")
    log(f"collected {TRAIN_EPISODES} training and {EVAL_EPISODES} held-out walks of tau = {TAU} in "
        f"{', '.join(r.name for r in rooms)}")
    cfg = preset(preset_name)
    run = out / "run"
    result = train(train_ds, cfg, run, data_hash=sha256_file(out / "train.npz"),
                   data_path=str((out / "train.npz").resolve()), resume=(run / "checkpoints").is_dir(),
                   progress=progress)
    metrics = evaluate(result.model, cfg, train_ds, eval_ds)
    metrics["train_seconds"] = result.seconds
    s2 = infer_dataset(result.model, eval_ds, cfg)
    scatter_by_label(s2, eval_ds.labels, eval_ds.label_names, out / "s2_pca.png",
                     title=f"Final s2 (d = {cfg.model.d}, PCA) of held-out walks, tau = {TAU}")
    (out / "metrics.json").write_text(strict_json(metrics, indent=1))
    (out / "summary.md").write_text(
        "# apclab demo\n\n"
        f"Five built-in rooms, tau = {TAU}, `{preset_name}` preset, trained in {result.seconds:.0f} s.\n\n"
        "| metric | value |\n|---|---|\n" + "".join(f"| {k} | {v:.4f} |\n" if isinstance(v, float) else
                                                   f"| {k} | {v} |\n" for k, v in metrics.items())
        + "\n![s2 PCA](s2_pca.png)\n")
    return metrics

"""An experiment over several training seeds: each seed's run in `DIR/seed-K/`, and `DIR/metrics.json` with every
headline metric `M` as its mean over the seeds, `M_seeds` (the per-seed values) and `M_ci95` (the 95% interval
of the mean, Student's t over the seeds; null for one seed).

Seed K trains with `train.seed` = the config's + K (weight initialisation and minibatch order); the walks an
experiment collects are the same for every K, so the interval is over the learner's seeds, not over data sets.
The figures of `seed-0/` are copied into `DIR/` to stand for the run, and an experiment whose module has
`plot_seeds(out, metrics) -> [figure]` draws its curves again over the seeds (mean and interval as a band or error
bars), in place of seed 0's. A headline metric is a top-level number or flag of the experiment's metrics, less
timings (`*_seconds`) and counts (`n_*`); a flag's mean is whether it held for every seed. A list of numbers that
differs between seeds (a curve such as `room_accuracy_by_t`) is aggregated point by point the same way.
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from scipy import stats

from apclab.config import Config
from apclab.fileio import atomic_write_text, strict_json


def _same(a: Any, b: Any) -> bool:
    """Equal values, NaN equal to NaN (a metric no seed could compute is the same on every seed)."""
    return a == b or json.dumps(a, sort_keys=True, default=str) == json.dumps(b, sort_keys=True, default=str)


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _missing(v: Any) -> bool:
    """A metric a seed could not compute: null in its metrics.json (None) or NaN."""
    return v is None or (isinstance(v, float) and not math.isfinite(v))


def interval(values: list[float]) -> list[float] | None:
    """The 95% interval of the mean of `values` (Student's t, n - 1 degrees of freedom); None for n < 2."""
    n = len(values)
    if n < 2 or any(not math.isfinite(v) for v in values):
        return None
    mean = sum(values) / n
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    half = float(stats.t.ppf(0.975, n - 1)) * sd / math.sqrt(n)
    return [mean - half, mean + half]


def aggregate(per_seed: list[dict]) -> dict:
    """The metrics of several seeds' runs as one: headline metrics averaged with `_seeds` and `_ci95` beside
    them, row by row in a table metric (a list of dicts), key by key in an object of numbers (`rollout_psnr`:
    its means, `_seeds` and `_ci95` objects beside it), and inside any other object whose keys the seeds share
    and whose values differ (changing-goals' `agents`: each agent's metrics with their `_seeds` and `_ci95`).
    Timings, counts and whatever the seeds share (a grid, names) as the first seed gave it; anything else that
    differs between seeds (a band of one seed's walks, a route) only as `_seeds`, each seed's. A headline metric
    a seed could not compute (null or NaN) makes its mean and interval null, its `_seeds` keep every seed's
    value."""
    first = per_seed[0]
    out: dict[str, Any] = {}
    for key, value in first.items():
        if _curve(value) and all(_curve(m.get(key)) and len(m[key]) == len(value) for m in per_seed) and \
                any(m[key] != value for m in per_seed):
            points = [[float(m[key][i]) for m in per_seed] for i in range(len(value))]
            out[key] = [sum(v) / len(v) for v in points]
            out[f"{key}_seeds"] = [[float(x) for x in m[key]] for m in per_seed]
            out[f"{key}_ci95"] = [interval(v) for v in points]
            continue
        if _rows(value) and all(_rows(m.get(key)) and len(m[key]) == len(value) for m in per_seed):
            out[key] = [_row(list(rows)) for rows in zip(*(m[key] for m in per_seed), strict=True)]
            continue
        if _keyed(value) and all(_keyed(m.get(key)) and m[key].keys() == value.keys() for m in per_seed):
            sub = aggregate([m[key] for m in per_seed])  # an object keyed by k (rollout_psnr): each k's seeds
            out[key] = {k: sub[k] for k in value}
            for tail in ("_seeds", "_ci95"):
                if any(f"{k}{tail}" in sub for k in value):
                    out[f"{key}{tail}"] = {k: sub[f"{k}{tail}"] for k in value if f"{k}{tail}" in sub}
            continue
        if isinstance(value, dict) and value and all(isinstance(m.get(key), dict) and m[key].keys() == value.keys()
                                                     for m in per_seed) and any(not _same(m[key], value)
                                                                                for m in per_seed):
            sub = aggregate([m[key] for m in per_seed])  # an object of objects (each agent's metrics): within
            sub.pop("seeds")
            out[key] = sub
            continue
        values = [m.get(key) for m in per_seed]
        if key.endswith("_seconds") or key.startswith("n_") or not all(key in m for m in per_seed):
            out[key] = value
        elif all(_number(v) or _missing(v) for v in values) and any(_number(v) for v in values):  # NaN: a number
            if all(isinstance(v, int) for v in values) and len(set(values)) == 1:
                out[key] = value  # an identifier or a count the seeds share (tau, d): not a measurement
                continue
            # a seed that could not compute it (null, NaN) leaves the mean and the interval undefined (null)
            numbers = [math.nan if _missing(v) else float(v) for v in values]
            out[key] = sum(numbers) / len(numbers)
            out[f"{key}_seeds"] = numbers
            out[f"{key}_ci95"] = interval(numbers)
        elif all(isinstance(v, bool) or v is None for v in values) and any(isinstance(v, bool) for v in values):
            # a flag holds if it held for every seed; with no seed against it, one that could not tell leaves it null
            out[key] = False if False in values else (None if None in values else True)
            out[f"{key}_seeds"] = values
        elif any(not _same(v, value) for v in values):
            out[f"{key}_seeds"] = values  # differs between seeds and has no mean: each seed's, labelled so
        else:
            out[key] = value
    out["seeds"] = len(per_seed)
    return out


def _curve(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)


def _keyed(v: Any) -> bool:
    return isinstance(v, dict) and bool(v) and all(isinstance(x, int | float) or x is None for x in v.values())


def _rows(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(r, dict) for r in v)


def _row(rows: list[dict]) -> dict:
    """One row of a table metric (sweep-length's by_tau) over the seeds, aggregated like the top level."""
    row = aggregate(rows)
    row.pop("seeds")
    return row


def run_seeds(run_one: Callable[[Path, Config], dict], out: Path, cfg: Config, seeds: int,
              plot: Callable[[Path, dict], list[str]] | None = None,
              choose: Callable[[dict], dict] | None = None) -> dict:
    """`run_one(dir, cfg)` for each seed into `out/seed-K`, then `out/metrics.json` with the aggregate and,
    given `plot`, the figures it draws from the aggregate into `out`. `choose(aggregate)`: the aggregate with
    what each seed chose on its own validation data (a mean of which means nothing) chosen again, once, on
    the seeds' mean validation scores."""
    per_seed = []
    for k in range(seeds):
        d = out / f"seed-{k}"
        d.mkdir(parents=True, exist_ok=True)
        per_seed.append(run_one(d, replace(cfg, train=replace(cfg.train, seed=cfg.train.seed + k))))
    metrics = aggregate(per_seed)
    if choose is not None:
        metrics = choose(metrics)
    for fig in sorted((out / "seed-0").glob("*.png")):  # the figures of seed 0 stand for the run
        shutil.copy(fig, out / fig.name)
    if plot is not None:
        plot(out, metrics)
    full = json.loads((out / "seed-0" / "metrics.json").read_text())
    hidden = {k: v for k, v in full.items() if k not in per_seed[0]}  # config, params, preset
    atomic_write_text(out / "metrics.json", strict_json({**metrics, **hidden, "seed_dirs":
                                                        [f"seed-{k}" for k in range(seeds)]}, indent=1))
    return metrics

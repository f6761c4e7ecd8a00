"""What every experiment shares: its context (config, output directory, progress), training on rooms,
and writing `metrics.json`, `summary.md` and figures."""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from apclab import data
from apclab.config import Config, ConfigError, coerce, field_types
from apclab.data import Dataset
from apclab.envs.layouts import Room
from apclab.models.apc import APC
from apclab.training import train


@dataclass
class Context:
    """One experiment run: the model config, the experiment's own parameters, where to write."""

    cfg: Config
    preset: str
    out: Path
    params: Any
    progress: Callable[[int, int, dict], None] | None = None
    log: Callable[[str], None] = lambda s: None
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def debug(self) -> bool:
        return self.preset == "debug"


def apply_params(params: Any, overrides: dict[str, Any], name: str) -> Any:
    """`--set exp.KEY=VALUE` overrides of an experiment's parameter dataclass, checked by name and type."""
    names = [f.name for f in fields(params)]
    types = field_types(type(params))  # scalar fields are type-checked; others pass as given
    changes = {}
    for key, value in overrides.items():
        if key not in names:
            raise ConfigError(f"--set exp.{key}: experiment {name} has no parameter {key!r} "
                              f"(has: {', '.join(names)})")
        changes[key] = coerce(f"--set exp.{key}", value, types[key]) if key in types else value
    return replace(params, **changes)


def train_rooms(ctx: Context, tag: str, rooms: list[Room], tau: int, episodes: int, cfg: Config | None = None,
                seed: int = 1, obs: str = "position") -> tuple[APC, Dataset, float]:
    """Collect `episodes` walks in `rooms` and train a model on them into `out/runs/<tag>`."""
    cfg = cfg or ctx.cfg
    ds = data.collect_rooms(rooms, episodes, tau, seed=seed, obs=obs)
    run = ctx.out / "runs" / tag
    run.parent.mkdir(parents=True, exist_ok=True)
    ctx.log(f"[{tag}] training on {episodes} walks of tau = {tau} in {', '.join(r.name for r in rooms)}")
    t0 = time.perf_counter()
    result = train(ds, cfg, run, resume=(run / "checkpoints").is_dir(), progress=ctx.progress)
    seconds = time.perf_counter() - t0
    ctx.timings[f"train_{tag}_seconds"] = seconds
    return result.model, ds, seconds


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v


def write_results(ctx: Context, name: str, claim: str, metrics: dict, figures: list[str], notes: str = "") -> dict:
    """`metrics.json` (with timings and the resolved config) and `summary.md` with each figure."""
    metrics = _jsonable({**metrics, **ctx.timings})
    full = {**metrics, "config": dataclasses.asdict(ctx.cfg), "params": dataclasses.asdict(ctx.params),
            "preset": ctx.preset}
    (ctx.out / "metrics.json").write_text(json.dumps(full, indent=1))
    rows = "".join(f"| {k} | {_fmt(v)} |\n" for k, v in metrics.items())
    figs = "".join(f"![{f}]({f})\n\n" for f in figures)
    (ctx.out / "summary.md").write_text(
        f"# {name}\n\n{claim}\n\nPreset `{ctx.preset}`, parameters `{dataclasses.asdict(ctx.params)}`.\n\n"
        f"| metric | value |\n|---|---|\n{rows}\n{notes}\n\n{figs}")
    return metrics


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4f}"
    if isinstance(v, list) and v and isinstance(v[0], float):
        return "[" + ", ".join(f"{x:.3f}" for x in v) + "]"
    return str(v)

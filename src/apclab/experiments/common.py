"""What every experiment shares: its context (config, output directory, progress), training on rooms,
and writing `metrics.json`, `summary.md` and figures."""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import hashlib
import json
import math
import os
import re
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from apclab import collect
from apclab.config import MAX_INT, Config, ConfigError, coerce, field_types
from apclab.data import Dataset
from apclab.envs.layouts import Room
from apclab.fileio import strict_json
from apclab.models.apc import APC
from apclab.runloop import RunLock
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
    models: Path | None = None  # trained models shared between experiments (`apclab reproduce` sets it)

    @property
    def debug(self) -> bool:
        return self.preset == "debug"


# Held-out walks. VALIDATION_SEED draws the walks every experiment was scored on while its settings (presets,
# final_steps, ...) were chosen; TEST_SEED draws walks no choice has seen. An experiment that reports both puts
# the test score under the metric's name and the validation one beside it as `val_<metric>`.
VALIDATION_SEED = 2
TEST_SEED = 5

def held_out(rooms: list[Room], episodes: int, tau: int, obs: str = "position") -> tuple[Dataset, Dataset]:
    """(validation, test): `episodes` walks in `rooms` drawn with VALIDATION_SEED and with TEST_SEED."""
    return (collect.rooms(rooms, episodes, tau, seed=VALIDATION_SEED, obs=obs),
            collect.rooms(rooms, episodes, tau, seed=TEST_SEED, obs=obs))


COUNTS = re.compile(r"\d+(,\d+)*")  # a string parameter listing counts: "2,5,15,25,50"


def apply_params(params: Any, overrides: dict[str, Any], name: str) -> Any:
    """`--set exp.KEY=VALUE` overrides of an experiment's parameter dataclass, checked by name, type and range.

    Experiment parameters are counts (an int >= 1: tau, episodes...; >= 0 where the default is 0: a seed, or
    0 for automatic), finite floats, strings listing counts (`"2,5,15"`) or tuples of integers; a value of another
    kind or out of range is refused by name (ranges that depend on other parameters, like baselines' ks in
    1..tau, are the experiment's own checks).
    """
    names = [f.name for f in fields(params)]
    types = field_types(type(params))  # scalar fields are type-checked; tuples below
    changes = {}
    for key, value in overrides.items():
        if key not in names:
            shown = key if key.isprintable() else repr(key)
            raise ConfigError(f"--set exp.{shown}: experiment {name} has no parameter {key!r} "
                              f"(has: {', '.join(names)})")
        changes[key] = _check_param(f"--set exp.{key}", value, getattr(params, key), types.get(key))
    return replace(params, **changes)


def _check_param(where: str, value: Any, default: Any, typ: type | None) -> Any:
    counts_text = isinstance(default, str) and COUNTS.fullmatch(default)
    if counts_text and isinstance(value, int) and not isinstance(value, bool):
        value = str(value)  # `--set exp.taus=15` reads as an int: one count
    if isinstance(default, tuple):  # the type here; the experiment checks the range (ks: 1..tau)
        if not isinstance(value, list | tuple) or not all(isinstance(x, int) and not isinstance(x, bool)
                                                          for x in value):
            raise ConfigError(f"{where}: expected a list of integers like {list(default)}, got {value!r}")
        return tuple(value)
    value = coerce(where, value, typ) if typ is not None else value
    least = 0 if default == 0 else 1  # a parameter that defaults to 0 (a seed, 0 = automatic) may be 0
    if isinstance(value, int) and not isinstance(value, bool) and not least <= value <= MAX_INT:
        raise ConfigError(f"{where}: must be in [{least}, 2^63 - 1], got {value}")
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{where}: must be finite, got {value}")
    if counts_text and (not COUNTS.fullmatch(value.replace(" ", "")) or
                        any(not 1 <= int(x) <= MAX_INT for x in value.replace(" ", "").split(","))):
        raise ConfigError(f"{where}: expected integers in [1, 2^63 - 1] separated by commas like {default!r}, "
                          f"got {value!r}")
    return value


def train_rooms(ctx: Context, tag: str, rooms: list[Room], tau: int, episodes: int, cfg: Config | None = None,
                seed: int = 1, obs: str = "position") -> tuple[APC, Dataset, float]:
    """Collect `episodes` walks in `rooms` and train a model on them into `out/runs/<tag>`.

    With `ctx.models` set (reproduce), experiments that ask for the same model share one training: the first
    trains it in its own `runs/<tag>` and, once complete, registers it as `ctx.models/<key>`; the others get
    `runs/<tag>` from there. The key: the rooms, the walks' length, number, seed and observation, the model,
    inference and training config, torch's thread count. A process that asks while another trains it waits."""
    cfg = cfg or ctx.cfg
    ds = collect.rooms(rooms, episodes, tau, seed=seed, obs=obs)
    run = ctx.out / "runs" / tag
    run.parent.mkdir(parents=True, exist_ok=True)
    ctx.log(f"[{tag}] training on {episodes} walks of tau = {tau} in {', '.join(r.name for r in rooms)}")
    t0 = time.perf_counter()
    key = training_key(rooms, tau, episodes, seed, obs, cfg)
    with shared(ctx.models, key, run, lambda d: (d / "checkpoints").is_dir()) as entry:
        if entry is not None:
            ctx.log(f"[{tag}] the same model was trained for another experiment: {entry}")
        result = train(ds, cfg, run, resume=(run / "checkpoints").is_dir(), progress=ctx.progress)
    seconds = time.perf_counter() - t0
    ctx.timings[f"train_{tag}_seconds"] = seconds
    return result.model, ds, seconds


def training_key(rooms: list[Room], tau: int, episodes: int, seed: int, obs: str, cfg: Config) -> str:
    """What a model trained by `train_rooms` depends on besides the code, as a hex digest."""
    return digest({"rooms": [r.to_text() for r in rooms], "tau": tau, "episodes": episodes, "seed": seed,
                   "obs": obs, "model": dataclasses.asdict(cfg.model), "inference": dataclasses.asdict(cfg.inference),
                   "train": dataclasses.asdict(cfg.train), "threads": torch.get_num_threads()})


def digest(spec: dict) -> str:
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:32]


@contextlib.contextmanager
def shared(models: Path | None, key: str, own: Path, made: Callable[[Path], bool]) -> Iterator[Path | None]:
    """Make `own` (a run or dataset directory) once for every experiment that asks for `key` (without a
    `models` directory: nothing shared, the body makes `own` as it would alone).

    Holding `models/locks/<key>` (a second process asking waits): where `own` is not made yet (`made(own)`
    false) but `models/<key>` is, `own` becomes a copy of it and the body sees that path (else None); the body
    makes or finishes `own` in place; then, if `models/<key>` is not there yet, `own` is registered as it. Both
    copies are hard links: a made run or dataset is never written again."""
    if models is None:
        yield None
        return
    locks = models / "locks" / key
    locks.mkdir(parents=True, exist_ok=True)
    entry = models / key
    with RunLock(locks, "making this shared model or dataset", wait=True):
        found = None
        if not made(own) and made(entry):
            link_tree(entry, own)
            found = entry
        yield found
        if made(own) and not made(entry):
            link_tree(own, entry)


def link_tree(src: Path, dst: Path) -> None:
    """`dst` as a copy of the directory `src` whose files are hard links (no second copy on disk): all of it or
    nothing, through `dst.partial`. A `dst` already there is replaced."""
    partial = dst.with_name(dst.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    try:
        shutil.copytree(src, partial, ignore=shutil.ignore_patterns(".lock"), copy_function=_link_or_copy)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    if dst.exists():
        shutil.rmtree(dst)
    partial.rename(dst)


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError as e:
        if e.errno == errno.ENOSPC:
            raise
        shutil.copy2(src, dst)  # a file system without hard links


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
    (ctx.out / "metrics.json").write_text(strict_json(full, indent=1))
    rows = "".join(f"| {k} | {_fmt(v)} |\n" for k, v in metrics.items())
    figs = "".join(f"![{f}]({f})\n\n" for f in figures)
    (ctx.out / "summary.md").write_text(
        f"# {name}\n\n{claim}\n\nPreset `{ctx.preset}`, parameters `{dataclasses.asdict(ctx.params)}`.\n\n"
        f"| metric | value |\n|---|---|\n{rows}\n{notes}\n\n{figs}")
    return metrics


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4f}"
    if isinstance(v, list) and v and isinstance(v[0], dict):  # rows (by_d, by_k): metrics.json has them whole
        return f"{len(v)} rows of {', '.join(v[0])[:120]} (metrics.json)"
    if isinstance(v, dict) and v and all(isinstance(x, float) for x in v.values()):  # keyed values (by k)
        return ", ".join(f"{k}: {x:.3f}" for k, x in v.items())
    if isinstance(v, list) and v and isinstance(v[0], float):
        return "[" + ", ".join(f"{x:.3f}" for x in v) + "]"
    return str(v)

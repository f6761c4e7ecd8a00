"""Self-describing checkpoints: safetensors for tensors, JSON for everything else; never pickle.

A checkpoint is a directory `checkpoints/step-00000120/` holding `model.safetensors` (weights),
`optimizer.safetensors` (Adam moments and step counts, torch RNG state) and `state.json` (step, episodes,
resolved config, apclab version, dataset hash, optimizer hyperparameters). It is written under a temporary
name and renamed into place, so a directory with the final name is always complete.
"""

from __future__ import annotations

import errno
import json
import math
import os
import re
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

import apclab
from apclab.errors import ApclabError
from apclab.fileio import AtomicDir

STEP_DIR = re.compile(r"^step-(\d{8})$")
KEEP = 2


class CheckpointError(ApclabError):
    """A checkpoint that is missing, truncated, or does not match the model or this version."""


def _optimizer_tensors(opt: torch.optim.Optimizer, names: list[str]) -> tuple[dict, dict]:
    sd = opt.state_dict()
    tensors = {}
    for idx, st in sd["state"].items():
        for key, value in st.items():
            tensors[f"{names[idx]}/{key}"] = value.detach().clone().contiguous()
    groups = [{k: v for k, v in g.items() if k != "params"} for g in sd["param_groups"]]
    return tensors, {"param_groups": groups}


def save_checkpoint(
    run_dir: Path, step: int, model: torch.nn.Module, opt: torch.optim.Optimizer, state: dict[str, Any]
) -> Path:
    ckpt_root = run_dir / "checkpoints"
    ckpt_root.mkdir(parents=True, exist_ok=True)
    final = ckpt_root / f"step-{step:08d}"
    names = [n for n, _ in model.named_parameters()]
    opt_tensors, opt_meta = _optimizer_tensors(opt, names)
    opt_tensors["rng/torch"] = torch.get_rng_state()
    with AtomicDir(final) as d:  # an error on the way leaves no part of this checkpoint behind
        try:
            save_file({k: v.detach().contiguous() for k, v in model.state_dict().items()},
                      str(d.path / "model.safetensors"))
            save_file(opt_tensors, str(d.path / "optimizer.safetensors"))
        except SafetensorError as e:  # safetensors reports a full disk as its own error: make it the OSError it is
            if "os error 28" in str(e):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(final)) from None
            raise CheckpointError(f"{final}: cannot write the checkpoint ({e})") from None
        meta = {"step": step, "apclab_version": apclab.__version__, "optimizer": opt_meta, **state}
        (d.path / "state.json").write_text(json.dumps(meta, indent=1))
        d.commit()
    for old in list_checkpoints(run_dir)[:-KEEP]:
        shutil.rmtree(old)
    return final


def list_checkpoints(run_dir: Path) -> list[Path]:
    root = Path(run_dir) / "checkpoints"
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if p.is_dir() and STEP_DIR.match(p.name))


def latest_checkpoint(run_dir: Path) -> Path | None:
    found = list_checkpoints(run_dir)
    return found[-1] if found else None


def check_complete(ckpt: Path) -> dict[str, Any]:
    """The state of `ckpt` once its three files are there and readable (state.json checked, both safetensors
    files' headers read): what makes a checkpoint one to resume from or evaluate. Raises CheckpointError."""
    state = read_state(ckpt)
    for name in ("model.safetensors", "optimizer.safetensors"):
        path = ckpt / name
        if not path.is_file():
            raise CheckpointError(f"{path}: missing")
        try:
            with safe_open(str(path), framework="pt") as f:
                for key in f.keys():  # reads every tensor: a truncated file fails here
                    f.get_tensor(key)
        except (SafetensorError, OSError, ValueError, RuntimeError) as e:
            raise CheckpointError(f"{path}: not a readable safetensors file ({e})") from None
    return state


def latest_valid_checkpoint(run_dir: Path, warn: Callable[[str], None]) -> tuple[Path, dict] | None:
    """The newest checkpoint of `run_dir` that `check_complete` accepts, and its state; each newer one that it
    refuses is passed over with `warn(reason)`. None where the run has no checkpoint; CheckpointError where it has
    some and none is valid."""
    found = list_checkpoints(run_dir)
    errors = []
    for ckpt in reversed(found):
        try:
            state = check_complete(ckpt)
        except CheckpointError as e:
            errors.append(str(e))
            continue
        for error in errors:
            warn(f"{error}; passed over for the checkpoint before it")
        return ckpt, state
    if len(errors) == 1:
        raise CheckpointError(errors[0])
    if errors:
        raise CheckpointError(f"{run_dir}: no valid checkpoint ({'; '.join(errors)})")
    return None


def read_state(ckpt: Path) -> dict[str, Any]:
    path = ckpt / "state.json"
    try:
        state = json.loads(path.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"{path}: missing (incomplete checkpoint)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: not a JSON object")
    step = state.get("step")
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise CheckpointError(f"{path}: step must be an integer >= 0, got {step!r}")
    if STEP_DIR.match(ckpt.name) and int(ckpt.name.removeprefix("step-")) != step:
        raise CheckpointError(f"{path}: step {step} does not match the checkpoint's directory {ckpt.name}")
    version = str(state.get("apclab_version", "?"))
    if _version_tuple(version) > _version_tuple(apclab.__version__):
        raise CheckpointError(f"{path}: written by apclab {version}, newer than this apclab "
                              f"{apclab.__version__}; upgrade apclab to read it")
    _check_fields(path, state)
    return state


# what save_checkpoint writes into state.json besides the step, and what each must be (a hand-edited or damaged
# file is refused by field, before anything reads it)
_TEXT = ("apclab_version", "dataset_hash", "dataset_path", "dataset_kind", "model")
_COUNTS = {"obs_dim": 1, "n_actions": 1, "tau": 1, "size": 1, "processes": 1, "episodes": 0}


def _check_fields(path: Path, state: dict) -> None:
    for key in ("config", "optimizer"):
        if not isinstance(state.get(key), dict):
            raise CheckpointError(f"{path}: {key} must be a JSON object, got {state.get(key)!r:.60}")
    groups = state["optimizer"].get("param_groups")
    if not isinstance(groups, list) or not groups or not all(isinstance(g, dict) for g in groups):
        raise CheckpointError(f"{path}: optimizer.param_groups must be a non-empty list of objects")
    for key in _TEXT:
        if key in state and not isinstance(state[key], str):
            raise CheckpointError(f"{path}: {key} must be a string, got {state[key]!r:.60}")
    for key, low in _COUNTS.items():
        v = state.get(key, low)
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            raise CheckpointError(f"{path}: {key} must be an integer >= {low}, got {v!r:.60}")
    names = state.get("label_names", [])
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise CheckpointError(f"{path}: label_names must be a list of strings")
    window = state.get("log_window", {"n": 0, "sums": {}})
    if (not isinstance(window, dict) or not isinstance(window.get("n"), int) or isinstance(window.get("n"), bool)
            or window["n"] < 0 or not isinstance(window.get("sums"), dict)
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in window["sums"].values())):
        raise CheckpointError(f"{path}: log_window must be {{\"n\": updates >= 0, \"sums\": {{term: number}}}}, "
                              f"got {window!r:.60}")


def _version_tuple(v: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in v.split(".")[:3])
    except ValueError:
        return (0,)


def _load_tensors(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise CheckpointError(f"{path}: missing")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{path}: not a readable safetensors file ({e})") from None


def load_weights(ckpt: Path, model: torch.nn.Module) -> None:
    """Load weights, refusing missing, extra or mis-shaped tensors by name."""
    path = ckpt / "model.safetensors"
    tensors = _load_tensors(path)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    extra = sorted(set(tensors) - set(expected))
    if missing or extra:
        raise CheckpointError(f"{path}: does not match the model (missing {missing}, unexpected {extra})")
    for k, v in expected.items():
        if tensors[k].shape != v.shape:
            raise CheckpointError(f"{path}: tensor {k} has shape {tuple(tensors[k].shape)}, "
                                  f"model expects {tuple(v.shape)}")
    model.load_state_dict(tensors)


def load_optimizer(ckpt: Path, model: torch.nn.Module, opt: torch.optim.Optimizer, meta: dict) -> None:
    """The optimizer's state and the torch RNG state of `ckpt`, each checked against the live optimizer before
    any is set: hyperparameters of the same kinds, every parameter's Adam moments of its shape and dtype and a
    step count, the RNG state torch's own size. A damaged or edited file is refused by name, never half-loaded
    (the first update would fail on a moment of the wrong shape, after the run's log was cut back)."""
    path = ckpt / "optimizer.safetensors"
    tensors = _load_tensors(path)
    params = dict(model.named_parameters())
    names = list(params)
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        if key.startswith("rng/"):
            continue
        name, _, field = key.rpartition("/")
        if name not in params:
            raise CheckpointError(f"{path}: optimizer state for unknown parameter {name!r}")
        state.setdefault(names.index(name), {})[field] = value
    if isinstance(opt, torch.optim.Adam):
        for i, name in enumerate(names):
            st, p = state.get(i, {}), params[name]
            if set(st) != _ADAM_FIELDS:
                raise CheckpointError(f"{path}: the optimizer state of {name!r} holds {sorted(st) or 'nothing'}, "
                                      f"expected {sorted(_ADAM_FIELDS)}")
            for field in ("exp_avg", "exp_avg_sq"):
                if st[field].shape != p.shape or st[field].dtype != p.dtype:
                    raise CheckpointError(f"{path}: {name}/{field} is {st[field].dtype} {tuple(st[field].shape)}, "
                                          f"the parameter {p.dtype} {tuple(p.shape)}")
            if st["step"].numel() != 1 or not st["step"].is_floating_point():
                raise CheckpointError(f"{path}: {name}/step must be one float, got {st['step'].dtype} "
                                      f"{tuple(st['step'].shape)}")
    rng = tensors.get("rng/torch")
    if rng is None or rng.dtype != torch.uint8 or rng.shape != torch.get_rng_state().shape:
        raise CheckpointError(f"{path}: rng/torch must be torch's RNG state ({tuple(torch.get_rng_state().shape)} "
                              f"uint8), got {'nothing' if rng is None else f'{rng.dtype} {tuple(rng.shape)}'}")
    groups = _checked_groups(ckpt / "state.json", meta["optimizer"]["param_groups"], opt)
    groups[0]["params"] = list(range(len(names)))
    opt.load_state_dict({"state": state, "param_groups": groups})
    torch.set_rng_state(rng)


_ADAM_FIELDS = {"step", "exp_avg", "exp_avg_sq"}


def _checked_groups(path: Path, saved: list[dict], opt: torch.optim.Optimizer) -> list[dict]:
    """The saved param_groups, each value of the kind the live optimizer's has (a number for lr, two numbers
    for betas...), with Adam's ranges (lr > 0, 0 <= betas < 1, eps >= 0, weight_decay >= 0)."""
    live = opt.state_dict()["param_groups"]
    if len(saved) != len(live):
        raise CheckpointError(f"{path}: optimizer.param_groups has {len(saved)} groups, the optimizer {len(live)}")
    out = []
    for g, ref in zip(saved, live, strict=True):
        for key, want in ref.items():
            if key == "params":
                continue
            if key not in g:
                raise CheckpointError(f"{path}: optimizer.param_groups lacks {key!r}")
            if not _same_kind(g[key], want):
                raise CheckpointError(f"{path}: optimizer.param_groups.{key} must be like {want!r}, got {g[key]!r:.60}")
        # kinds checked above (finite numbers, two betas): Adam's ranges
        if isinstance(opt, torch.optim.Adam) and not (g["lr"] > 0 and g["eps"] >= 0 and g["weight_decay"] >= 0
                                                       and all(0 <= b < 1 for b in g["betas"])):
            raise CheckpointError(f"{path}: optimizer.param_groups out of range (lr {g['lr']!r}, betas "
                                  f"{g['betas']!r}, eps {g['eps']!r}, weight_decay {g['weight_decay']!r})")
        out.append(dict(g))
    return out


def _same_kind(v: Any, want: Any) -> bool:
    if want is None:  # a flag left to torch's default (foreach, fused)
        return v is None or isinstance(v, bool)
    if isinstance(want, bool):
        return isinstance(v, bool)
    if isinstance(want, int | float):
        return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
    if isinstance(want, list | tuple):
        return isinstance(v, list) and len(v) == len(want) and all(_same_kind(x, y) for x, y in zip(v, want,
                                                                                                   strict=True))
    return isinstance(v, type(want))

"""The dataset of random trajectories and its `*.npz` file format (collection: collect.py).

File format (docs/formats.md): `obs` (N, T+1, D), `actions` (N, T) int64, `labels` (N,) int64, `label_names` (n,),
`meta` (JSON string). apclab adds `future_obs` (N, T, D) and `future_actions` (N, T): the same walk continued
for T more steps (for `future_next_state_accuracy`), and for gridworlds `positions` (N, T+1, 2) and
`slots` (N, T+1).
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from apclab.errors import ApclabError
from apclab.fileio import atomic_write


class DatasetError(ApclabError):
    """A dataset file that is missing, unreadable or of the wrong shape."""


@dataclass
class Dataset:
    obs: np.ndarray  # (N, T+1, D)
    actions: np.ndarray  # (N, T) int64
    labels: np.ndarray  # (N,) int64
    label_names: list[str]
    meta: dict[str, Any]
    future_obs: np.ndarray | None = None  # (N, T, D): observations after s_T
    future_actions: np.ndarray | None = None  # (N, T)
    extra: dict[str, np.ndarray] = field(default_factory=dict)  # positions, slots

    @property
    def n_episodes(self) -> int:
        return self.obs.shape[0]

    @property
    def tau(self) -> int:
        return self.actions.shape[1]

    @property
    def obs_dim(self) -> int:
        return self.obs.shape[2]

    @property
    def n_actions(self) -> int:
        return int(self.meta["n_actions"])

    @property
    def spec(self) -> list[dict]:
        return self.meta["obs_spec"]

    def subset(self, idx: np.ndarray) -> Dataset:
        opt = {k: (None if v is None else v[idx]) for k, v in (("future_obs", self.future_obs),
                                                             ("future_actions", self.future_actions))}
        return Dataset(self.obs[idx], self.actions[idx], self.labels[idx], self.label_names, self.meta,
                       extra={k: v[idx] for k, v in self.extra.items()}, **opt)


def save(ds: Dataset, path: str | Path) -> None:
    arrays = {"obs": ds.obs, "actions": ds.actions.astype(np.int64), "labels": ds.labels.astype(np.int64),
              "label_names": np.array(ds.label_names, dtype=str), "meta": np.array(json.dumps(ds.meta))}
    if ds.future_obs is not None:
        arrays["future_obs"] = ds.future_obs
        arrays["future_actions"] = ds.future_actions.astype(np.int64)
    arrays.update(ds.extra)

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)

    atomic_write(path, write)


REQUIRED = ("obs", "actions", "labels", "label_names", "meta")


def _finite(p: Path, name: str, x: np.ndarray) -> None:
    """Refuse nan / inf observations: they would make the first loss non-finite and stop training."""
    if np.issubdtype(x.dtype, np.inexact):
        bad = ~np.isfinite(x)
        if bad.any():
            episode = int(np.argwhere(bad)[0][0])
            raise DatasetError(f"{p}: {name} has {int(bad.sum())} non-finite values (nan or inf), the first "
                               f"in episode {episode}")


def _real(x: np.ndarray) -> bool:
    """bool, integer or floating point: what an observation can be (not complex, not strings)."""
    return x.dtype == bool or np.issubdtype(x.dtype, np.integer) or np.issubdtype(x.dtype, np.floating)


SPEC_KINDS = ("onehot", "binary", "integer", "real")  # analysis.state_matches reads each segment by its kind


def _check_spec(p: Path, spec: Any) -> None:
    """meta.obs_spec: a list of segments, each an object with a name, a kind of SPEC_KINDS and a size >= 1."""
    if not isinstance(spec, list) or not spec:
        raise DatasetError(f"{p}: meta.obs_spec must be a non-empty list of segments, got {spec!r}")
    for i, seg in enumerate(spec):
        if not isinstance(seg, dict):
            raise DatasetError(f"{p}: meta.obs_spec[{i}] must be an object with name, kind and size")
        size = seg.get("size")
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise DatasetError(f"{p}: meta.obs_spec[{i}].size must be an integer >= 1, got {size!r}")
        if seg.get("kind") not in SPEC_KINDS:
            raise DatasetError(f"{p}: meta.obs_spec[{i}].kind must be one of {', '.join(SPEC_KINDS)}, "
                               f"got {seg.get('kind')!r}")
        if not isinstance(seg.get("name", ""), str):
            raise DatasetError(f"{p}: meta.obs_spec[{i}].name must be a string, got {seg.get('name')!r}")


def load(path: str | Path) -> Dataset:
    """Read and validate a dataset; every fault names the file and the array."""
    p = Path(path)
    if p.is_dir():
        raise DatasetError(f"{p}: is a directory, expected a .npz dataset file")
    if not p.is_file():
        raise DatasetError(f"{p}: no such file")
    with open(p, "rb") as f:
        if f.read(4) != b"PK\x03\x04":
            raise DatasetError(f"{p}: not a readable .npz dataset (not a zip archive)")
    try:
        with np.load(p, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, OSError, EOFError, RuntimeError, NotImplementedError) as e:
        # RuntimeError: an encrypted member; NotImplementedError: a compression zipfile cannot read
        raise DatasetError(f"{p}: not a readable .npz dataset ({e})") from None
    except MemoryError as e:  # a member's header declares an array larger than memory
        raise DatasetError(f"{p}: an array is larger than this machine's memory ({e})") from None
    except ValueError as e:  # object arrays need pickle, which is refused
        raise DatasetError(f"{p}: refused: {e}") from None
    for k in REQUIRED:
        if k not in arrays:
            raise DatasetError(f"{p}: missing array {k!r} (a dataset has {', '.join(REQUIRED)})")
    for k, v in arrays.items():
        if not isinstance(v, np.ndarray):  # a member not stored as .npy: np.load hands back its bytes
            raise DatasetError(f"{p}: member {k!r} is not a .npy array")
    obs, actions, labels = arrays["obs"], arrays["actions"], arrays["labels"]
    if obs.ndim < 3:
        raise DatasetError(f"{p}: obs has shape {obs.shape}, expected (N, T+1, D)")
    if obs.ndim > 3:
        obs = obs.reshape(obs.shape[0], obs.shape[1], -1)
    if not _real(obs):
        raise DatasetError(f"{p}: obs has dtype {obs.dtype}, expected a real numeric type (bool, int or float)")
    _finite(p, "obs", obs)
    n, t1 = obs.shape[:2]
    if n == 0:
        raise DatasetError(f"{p}: holds no episodes (obs has shape {obs.shape}); collect at least one")
    if t1 < 2:
        raise DatasetError(f"{p}: obs has {t1} steps per episode, need at least 2 (T >= 1)")
    if actions.shape != (n, t1 - 1):
        raise DatasetError(f"{p}: actions has shape {actions.shape}, expected {(n, t1 - 1)} for obs {obs.shape}")
    if not np.issubdtype(actions.dtype, np.integer):
        raise DatasetError(f"{p}: actions has dtype {actions.dtype}, expected int64")
    if labels.shape != (n,):
        raise DatasetError(f"{p}: labels has shape {labels.shape}, expected ({n},)")
    if not np.issubdtype(labels.dtype, np.integer):
        raise DatasetError(f"{p}: labels has dtype {labels.dtype}, expected int64")
    if arrays["label_names"].dtype.kind != "U":
        raise DatasetError(f"{p}: label_names has dtype {arrays['label_names'].dtype}, expected strings (the "
                           f"contexts' names)")
    names = [str(x) for x in arrays["label_names"].reshape(-1)]
    twice = sorted({x for x in names if names.count(x) > 1})
    if twice:
        raise DatasetError(f"{p}: label_names holds {twice[0]!r} twice; each context needs a name of its own")
    if labels.size and (labels.min() < 0 or labels.max() >= len(names)):
        raise DatasetError(f"{p}: labels must lie in [0, {len(names)}) (label_names has {len(names)}), "
                           f"got range [{labels.min()}, {labels.max()}]")
    try:
        meta = json.loads(str(arrays["meta"]))
    except json.JSONDecodeError as e:
        raise DatasetError(f"{p}: meta is not a JSON string ({e})") from None
    if not isinstance(meta, dict):
        raise DatasetError(f"{p}: meta must be a JSON object")
    n_actions = meta.get("n_actions", int(actions.max()) + 1 if actions.size else 1)
    if not isinstance(n_actions, int) or isinstance(n_actions, bool) or n_actions < 1:
        raise DatasetError(f"{p}: meta.n_actions must be a positive integer, got {n_actions!r}")
    if actions.size and (actions.min() < 0 or actions.max() >= n_actions):
        raise DatasetError(f"{p}: actions must lie in [0, {n_actions}), got [{actions.min()}, {actions.max()}]")
    meta.setdefault("n_actions", n_actions)
    meta.setdefault("obs_spec", [{"name": "obs", "kind": "real", "size": int(obs.shape[2])}])
    _check_spec(p, meta["obs_spec"])
    if sum(s["size"] for s in meta["obs_spec"]) != obs.shape[2]:
        raise DatasetError(f"{p}: meta.obs_spec sizes add up to {sum(s['size'] for s in meta['obs_spec'])}, "
                           f"obs has {obs.shape[2]} values per step")
    future_obs = arrays.get("future_obs")
    future_actions = arrays.get("future_actions")
    if (future_obs is None) != (future_actions is None):
        raise DatasetError(f"{p}: future_obs and future_actions come together; only one is present")
    if future_obs is not None:
        future_obs = future_obs.reshape(future_obs.shape[0], future_obs.shape[1], -1) if future_obs.ndim > 3 \
            else future_obs
        if future_obs.ndim != 3 or future_obs.shape[0] != n or future_obs.shape[2:] != obs.shape[2:] \
                or future_obs.shape[1] < 1:
            raise DatasetError(f"{p}: future_obs has shape {future_obs.shape}, expected ({n}, T', {obs.shape[2]}) "
                               f"with T' >= 1")
        if not _real(future_obs):
            raise DatasetError(f"{p}: future_obs has dtype {future_obs.dtype}, expected a real numeric type")
        _finite(p, "future_obs", future_obs)
        if future_actions.shape != future_obs.shape[:2]:
            raise DatasetError(f"{p}: future_actions has shape {future_actions.shape}, "
                               f"expected {future_obs.shape[:2]}")
        if not np.issubdtype(future_actions.dtype, np.integer):
            raise DatasetError(f"{p}: future_actions has dtype {future_actions.dtype}, expected int64")
        if future_actions.min() < 0 or future_actions.max() >= n_actions:
            raise DatasetError(f"{p}: future_actions must lie in [0, {n_actions}), got "
                               f"[{future_actions.min()}, {future_actions.max()}]")
    extra = {k: arrays[k] for k in ("positions", "slots") if k in arrays}
    return Dataset(obs, actions.astype(np.int64), labels.astype(np.int64), names, meta, future_obs,
                   None if future_actions is None else future_actions.astype(np.int64), extra)

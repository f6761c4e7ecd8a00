"""Configuration: frozen, typed dataclasses whose defaults are the paper's values; presets; TOML in and out.

Every field's docstring (the string under it) is its `--help` text and its line in docs/config.md.
Validation happens once, at construction, with messages that name the field (`inference.eta`).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from apclab.errors import ApclabError


class ConfigError(ApclabError):
    """An unknown key, a value of the wrong type, or a value out of range."""


@dataclass(frozen=True)
class ModelConfig:
    variant: str = "basis"
    """lower-level transition: `basis` (eq. 8-10, mixture of K basis transition matrices) or `rnn` (eq. 11-13)"""
    d: int = 32
    """dimension of the abstract state s2 (paper: 32; swept over 4, 8, 16, 32, 64)"""
    hyper_hidden: int = 256
    """width of each hidden layer of the hypernetwork H(s2) (paper: 256)"""
    hyper_layers: int = 4
    """number of hidden ReLU layers of the hypernetwork (paper: 4)"""
    n_basis: int = 32
    """K, the number of basis transition matrices M_k mixed by the hypernet's weights (basis variant)"""
    basis_init: str = "random"
    """M_k's start (basis variant): `random` (randn/sqrt(n)) or `identity` (I + 1% noise, output bias 1/K: copying)"""
    embed_dim: int = 64
    """size of the top-down embedding e = H(s2) (rnn variant)"""
    rnn_hidden: int = 128
    """size of the RNN state h_t (rnn variant)"""
    matmul: str = "auto"
    """kernels of the hypernet's fp32 products: `auto` (oneDNN's on CPU, kernels.py) or `torch` (MKL)"""
    precision: str = "fp32"
    """the hypernet's products in `fp32`, or in `bf16` (bfloat16 inputs, fp32 sums; docs/performance.md)"""

    def __post_init__(self) -> None:
        _choice("model.variant", self.variant, ("basis", "rnn"))
        _choice("model.basis_init", self.basis_init, ("random", "identity"))
        _choice("model.matmul", self.matmul, ("auto", "torch"))
        _choice("model.precision", self.precision, ("fp32", "bf16"))
        for name in ("d", "hyper_hidden", "hyper_layers", "n_basis", "embed_dim", "rnn_hidden"):
            _positive(f"model.{name}", getattr(self, name))


@dataclass(frozen=True)
class InferenceConfig:
    eta: float = 0.1
    """inference learning rate of Adam on s2 (eq. 2; paper Sec. VII: 0.1, Sec. II: 0.05)"""
    lam: float = 0.001
    """lambda, weight of the L2 prior ||s2||^2 in the inference loss (eq. 1)"""
    steps_per_transition: int = 1
    """Adam steps on s2 after each observed transition (paper: 1)"""
    window: str = "current"
    """which prediction errors each step descends: `current` (the newest transition, eq. 1) or `seen` (all so far)"""
    final_steps: int = 0
    """Adam steps on the errors of all the episode's transitions after its last one (0: none, the paper's)"""
    adam_beta1: float = 0.9
    """Adam beta1 for s2"""
    adam_beta2: float = 0.999
    """Adam beta2 for s2"""
    adam_eps: float = 1e-8
    """Adam epsilon for s2"""
    gradient: str = "analytic"
    """how each step gets s2's gradient: `analytic` (eq. 1 differentiated by hand; basis variant) or `autograd`"""
    fused_adam: bool = True
    """s2's Adam step as one fused kernel (torch._fused_adam_) instead of six elementwise ops"""

    def __post_init__(self) -> None:
        _positive("inference.eta", self.eta)
        _nonnegative("inference.lam", self.lam)
        _positive("inference.steps_per_transition", self.steps_per_transition)
        _choice("inference.window", self.window, ("current", "seen"))
        _nonnegative("inference.final_steps", self.final_steps)
        _choice("inference.gradient", self.gradient, ("analytic", "autograd"))
        for name in ("adam_beta1", "adam_beta2"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise ConfigError(f"inference.{name}: must be in [0, 1), got {v}")
        _positive("inference.adam_eps", self.adam_eps)


@dataclass(frozen=True)
class TrainConfig:
    lr: float = 1e-3
    """learning rate of Adam on the hypernet and transition weights, s2 frozen (eq. 3-4; paper: 1e-3)"""
    batch_size: int = 64
    """episodes per learning update (inference runs on all of them at once)"""
    episodes: int = 100_000
    """training episodes in all (updates = episodes / batch_size)"""
    log_every: int = 20
    """updates between two lines of the metrics log"""
    checkpoint_every: int = 200
    """updates between two checkpoints (one is also written at the end)"""
    seed: int = 0
    """seed of weight initialisation and minibatch order"""
    tensorboard: bool = False
    """also write TensorBoard event files (metrics.jsonl is always written)"""
    threads: int = 0
    """torch intra-op threads (0: torch's default)"""

    def __post_init__(self) -> None:
        _positive("train.lr", self.lr)
        _positive("train.batch_size", self.batch_size)
        _positive("train.episodes", self.episodes)
        _positive("train.log_every", self.log_every)
        _positive("train.checkpoint_every", self.checkpoint_every)
        check_seed("train.seed", self.seed)
        _nonnegative("train.threads", self.threads)
        if self.threads > MAX_THREADS:
            raise ConfigError(f"train.threads: must be <= {MAX_THREADS}, got {self.threads}")

    @property
    def updates(self) -> int:
        return -(-self.episodes // self.batch_size)


@dataclass(frozen=True)
class EvalConfig:
    knn_k: int = 5
    """neighbours of the kNN room classifier fit on the training episodes' final s2"""
    reference_episodes: int = 5000
    """at most this many training episodes form the kNN reference set"""

    def __post_init__(self) -> None:
        _positive("eval.knn_k", self.knn_k)
        _positive("eval.reference_episodes", self.reference_episodes)


@dataclass(frozen=True)
class VisionConfig:
    width: int = 64
    """channels of the first residual stage of the frame encoder/decoder; stages have w, 2w, 4w, 8w (ResNet-18: 64)"""
    blocks: int = 2
    """residual blocks per stage of the frame encoder and decoder (ResNet-18: 2)"""
    decoder_width: int = 0
    """channels of the frame decoder's last stage, w (its stages 4w, 2w, w); 0: the encoder's `vision.width`"""
    state_dim: int = 256
    """size of the lower-level state s_t, the frame encoder's code (image model)"""
    rnn_hidden: int = 256
    """size of h_t, the image model's RNN state (eq. 6)"""
    context_width: int = 32
    """channels of the first convolution of the amortized s2 encoder, which reads the 24x24 frames"""
    context_hidden: int = 256
    """width of the amortized s2 encoder's MLP"""
    low_res: int = 24
    """side of the low-resolution frames x^(2) that feed the higher level (paper: 24)"""
    depth_max: float = 10.0
    """metres of depth that map to 1 in the depth channel (farther is clipped)"""
    decoder_top_down: bool = True
    """the frame decoder also reads e_T = H(s2) beside s_hat_{t+1} (docs/experiments/home-clusters.md)"""
    lower_input: str = "rgbd"
    """what the frame encoder reads into s_t: `rgbd` (the paper's) or `depth` (colour then comes only from s2)"""
    context_pool: str = "mean"
    """how the amortized s2 encoder pools its feature maps over positions and frames: `mean`, `max` or `both`"""
    context_input: str = "rgb"
    """what the amortized s2 encoder reads of each 24x24 frame: `rgb` (the paper's resized images) or `rgbd`"""
    causal_s2: bool = True
    """train the image model with s2_t from frames 0..t only predicting x_{t+1}; false: one s2 from all T+1 frames"""
    batch_size: int = 32
    """episodes per update of the image model"""
    epochs: float = 500.0
    """passes over the training episodes (image model; paper Sec. III-D: 500)"""
    pe_steps: int = 50
    """Adam steps of prediction-error inference of s2 (eq. 1-2, all transitions of an episode) in evaluation"""
    latent_weight: float = 0.0
    """weight of ||s_hat_{t+1} - s_{t+1}||^2 (the target's gradient stopped) in the image model's loss; 0: none"""
    grain_weight: float = 0.0
    """weight of the error of the next frame's texture grain (its RGB gradients' RMS per cell) in the loss; 0: none"""
    grain_cell: int = 8
    """side in pixels of the cells over which `grain_weight`'s texture grain is pooled (a divisor of the frame)"""
    vicreg_weight: float = 0.0
    """weight of VICReg's loss (Bardes et al. 2022) on the s2 of the episode's two halves of frames; 0: none"""
    vicreg_expander: int = 0
    """width of VICReg's expander (its three-layer MLP, which the loss reads in place of s2); 0: the loss on s2"""
    cluster_weight: float = 0.0
    """weight of the soft k-means distortion of the whole walk's s2 to `vision.clusters` learned centres; 0: none"""
    clusters: int = 0
    """centres of the cluster term (`cluster_weight`); 0: one per room of the dataset's `label_names`"""
    cluster_temperature: float = 1.0
    """temperature of the cluster term's soft minimum over the centres, in units of squared distance in s2"""
    neighbour_weight: float = 0.0
    """weight of VICReg's loss between a walk's s2 and a walk's among its nearest by colour histogram; 0: none"""
    neighbours: int = 5
    """how many nearest training walks by colour histogram (no model, no labels) `neighbour_weight` draws from"""
    rollout_weight: float = 0.0
    """weight of the error of x_{t+k} imagined open-loop from frames 0..t (k: rollout_steps) in the loss; 0: none"""
    rollout_steps: int = 5
    """k of the open-loop term `rollout_weight` weighs (at most the episodes' transitions)"""
    rollout_reset: bool = False
    """the rollout term's rollouts start from h = 0: frames before t reach them only through s2_t"""
    bn_batches: int = 50
    """minibatches over which BatchNorm's statistics are re-estimated after the last update, weights fixed; 0: none"""
    bf16: bool = False
    """train the image model under bf16 autocast (matrix products and convolutions in bfloat16; for a GPU)"""
    loader_workers: int = 0
    """processes that read the next minibatches of frames from disk during the update (0: read in the update)"""

    def __post_init__(self) -> None:
        for name in ("width", "blocks", "state_dim", "rnn_hidden", "context_width", "context_hidden", "low_res",
                     "batch_size", "pe_steps", "rollout_steps", "grain_cell"):
            _positive(f"vision.{name}", getattr(self, name))
        _positive("vision.depth_max", self.depth_max)
        _positive("vision.epochs", self.epochs)
        _nonnegative("vision.loader_workers", self.loader_workers)
        _nonnegative("vision.decoder_width", self.decoder_width)
        _nonnegative("vision.latent_weight", self.latent_weight)
        _nonnegative("vision.rollout_weight", self.rollout_weight)
        _nonnegative("vision.grain_weight", self.grain_weight)
        _nonnegative("vision.vicreg_weight", self.vicreg_weight)
        _nonnegative("vision.vicreg_expander", self.vicreg_expander)
        _nonnegative("vision.neighbour_weight", self.neighbour_weight)
        _positive("vision.neighbours", self.neighbours)
        if self.neighbour_weight and self.batch_size < 2:
            raise ConfigError(f"vision.neighbour_weight: its spread is over the batch, so vision.batch_size must be "
                              f">= 2, got {self.batch_size}")
        _nonnegative("vision.cluster_weight", self.cluster_weight)
        _nonnegative("vision.clusters", self.clusters)
        _positive("vision.cluster_temperature", self.cluster_temperature)
        if self.clusters == 1:
            raise ConfigError("vision.clusters: one centre draws every s2 to one point; use >= 2, or 0 for one per "
                              "room")
        if self.vicreg_expander and not self.vicreg_weight:
            raise ConfigError("vision.vicreg_expander: only the VICReg term reads it, so vision.vicreg_weight must "
                              "be > 0, got 0")
        if self.vicreg_weight and self.batch_size < 2:
            raise ConfigError(f"vision.vicreg_weight: its spread is over the batch, so vision.batch_size must be "
                              f">= 2, got {self.batch_size}")
        _nonnegative("vision.bn_batches", self.bn_batches)
        _choice("vision.lower_input", self.lower_input, ("rgbd", "depth"))
        _choice("vision.context_pool", self.context_pool, ("mean", "max", "both"))
        _choice("vision.context_input", self.context_input, ("rgb", "rgbd"))


@dataclass(frozen=True)
class Config:
    model: ModelConfig = field(default_factory=ModelConfig)
    inference: InferenceConfig = field(default_factory=InferenceConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    vision: VisionConfig = field(default_factory=VisionConfig)


SECTIONS = {"model": ModelConfig, "inference": InferenceConfig, "train": TrainConfig, "eval": EvalConfig,
            "vision": VisionConfig}


MAX_INT = 2**63 - 1  # seeds and counts reach torch and numpy as signed 64-bit integers
MAX_THREADS = 1024  # torch and OpenBLAS start this many threads; far more ends the process, not with an error


def check_seed(name: str, v: int) -> None:
    """A seed: an integer in [0, 2^63 - 1]."""
    if not 0 <= v <= MAX_INT:
        raise ConfigError(f"{name}: must be in [0, 2^63 - 1], got {v}")


def _positive(name: str, v: float) -> None:
    if not v > 0:
        raise ConfigError(f"{name}: must be > 0, got {v}")
    _finite(name, v)


def _nonnegative(name: str, v: float) -> None:
    if not v >= 0:
        raise ConfigError(f"{name}: must be >= 0, got {v}")
    _finite(name, v)


def _finite(name: str, v: float) -> None:
    if isinstance(v, float) and not math.isfinite(v):
        raise ConfigError(f"{name}: must be finite, got {v}")


def _choice(name: str, v: str, options: tuple[str, ...]) -> None:
    if v not in options:
        raise ConfigError(f"{name}: must be one of {', '.join(options)}, got {v!r}")


PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    # The paper's values (Sec. II, VII): one Adam step on s2 per transition at eta = 0.1.
    "paper": {},
    # Reaches the quality targets of docs/core.md in minutes on 2 CPU cores.
    "small": {
        "inference": {"eta": 0.2, "steps_per_transition": 4, "window": "seen"},
        "train": {"batch_size": 128, "episodes": 192_000, "log_every": 50, "checkpoint_every": 250},
        # the image model (egocentric home): narrow residual nets that train on 2 CPU cores in minutes
        # lower level on depth, s2 pooled by max and VICReg on the two halves' s2: what makes s2 cluster by room
        # (docs/experiments/home-clusters.md; the VICReg weight chosen on the validation homes)
        "vision": {"width": 8, "blocks": 1, "state_dim": 32, "context_width": 8, "context_hidden": 64,
                   "lower_input": "depth", "context_pool": "max", "vicreg_weight": 16.0, "batch_size": 16,
                   "epochs": 6.0},
    },
    # Runs the whole pipeline in seconds: for tests.
    "debug": {
        "model": {"d": 8, "hyper_hidden": 32, "hyper_layers": 2, "n_basis": 8, "embed_dim": 16, "rnn_hidden": 32},
        "train": {"batch_size": 32, "episodes": 3200, "lr": 0.003, "log_every": 10, "checkpoint_every": 25},
        "eval": {"reference_episodes": 500},
        "vision": {"width": 4, "blocks": 1, "state_dim": 32, "rnn_hidden": 32, "context_width": 4,
                   "context_hidden": 32, "lower_input": "depth", "context_pool": "max", "vicreg_weight": 16.0,
                   "batch_size": 8, "epochs": 2.0, "pe_steps": 5, "bn_batches": 2},
    },
}


def coerce(key: str, value: Any, typ: type) -> Any:
    """Check a TOML value against the field type; ints are accepted for floats."""
    if typ is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if typ is bool and isinstance(value, bool):
        return value
    if typ in (int, str) and isinstance(value, typ) and not isinstance(value, bool):
        return value
    if typ is float and isinstance(value, float):
        return value
    raise ConfigError(f"{key}: expected {typ.__name__}, got {type(value).__name__} {value!r}")


def field_types(cls: type) -> dict[str, type]:
    """Field name -> Python type of a dataclass's int, float, str and bool fields (others are left out)."""
    scalars = {"int": int, "float": float, "str": str, "bool": bool}
    return {f.name: scalars[str(f.type)] for f in fields(cls) if str(f.type) in scalars}


def from_dict(data: dict[str, Any], base: Config | None = None, source: str = "config") -> Config:
    """Overlay `{section: {key: value}}` on `base`, refusing unknown sections and keys by name."""
    cfg = base or Config()
    for section, values in data.items():
        if section not in SECTIONS:
            raise ConfigError(f"{source}: unknown section [{_shown(section)}] (known: {', '.join(SECTIONS)})")
        if not isinstance(values, dict):
            raise ConfigError(f"{source}: [{section}] must be a table")
        types = field_types(SECTIONS[section])
        changes = {}
        for key, value in values.items():
            if key not in types:
                raise ConfigError(f"{source}: unknown key {section}.{_shown(key)} (known: {', '.join(types)})")
            changes[key] = coerce(f"{source}: {section}.{key}", value, types[key])
        try:  # the section's own checks (ranges) run here; name where the value came from
            cfg = replace(cfg, **{section: replace(getattr(cfg, section), **changes)})
        except ConfigError as e:
            raise ConfigError(f"{source}: {e}") from None
    return cfg


def _shown(name: str) -> str:
    """A user's section or key name in a message: as typed, or quoted when it holds a newline or the like."""
    return name if name.isprintable() else repr(name)


def preset(name: str) -> Config:
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r} (choose from {', '.join(PRESETS)})")
    return from_dict(PRESETS[name], source=f"preset {name}")


def read_toml(path: str | Path) -> dict[str, Any]:
    """A TOML config file as `{section: {key: value}}`, unchecked (`from_dict` checks it)."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{p}: is a directory, expected a TOML file")
    if not p.exists():
        raise ConfigError(f"{p}: no such file")
    if not p.is_file():  # a FIFO, a device: reading it could block or never end
        raise ConfigError(f"{p}: not a regular file, expected a TOML file")
    try:
        return tomllib.loads(p.read_text(encoding="utf-8-sig"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{p}: not valid TOML ({e})") from None


def load_toml(path: str | Path, base: Config | None = None) -> Config:
    return from_dict(read_toml(path), base, source=str(path))


def parse_value(raw: str) -> Any:
    """A `--set` value: read as one TOML value (`3`, `0.1`, `true`, `"x"`), else taken as a bare string."""
    try:
        parsed = tomllib.loads(f"v = {raw.strip()}")
    except tomllib.TOMLDecodeError:
        return raw.strip()
    # `1\nw = 2` is valid TOML but not one value: keep it whole, as text (the field's type check refuses it).
    return parsed["v"] if list(parsed) == ["v"] else raw.strip()


def set_table(items: list[str]) -> dict[str, dict[str, Any]]:
    """`--set section.key=value` items as `{section: {key: value}}`; each value read as TOML, or as a bare
    string."""
    data: dict[str, dict[str, Any]] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot or not name:
            raise ConfigError(f"--set {item!r}: expected section.key=value")
        data.setdefault(section, {})[name] = parse_value(raw)
    return data


def parse_set(items: list[str], base: Config) -> Config:
    """Apply `--set section.key=value` overrides (`set_table`)."""
    return from_dict(set_table(items), base, source="--set")


# Keys that one of the two models never reads: given for a run of that model (in a --config file or by --set),
# they would silently do nothing, so they are refused by name (`check_applies`). `episodes`: the gridworld model
# on a .npz dataset; `frames`: the image model on a frames dataset (it has its own vision.batch_size,
# vision.epochs, vision.rnn_hidden; its s2 and hypernet take model.d, embed_dim, hyper_hidden, hyper_layers).
NOT_READ_BY: dict[str, tuple[str, ...]] = {
    "episodes": tuple(f"vision.{f.name}" for f in fields(VisionConfig)),
    "frames": ("model.variant", "model.n_basis", "model.basis_init", "model.rnn_hidden", "model.matmul",
               "model.precision", "inference.steps_per_transition", "inference.window", "inference.final_steps",
               "inference.gradient", "inference.fused_adam", "train.batch_size", "train.episodes"),
}
MODEL_NAMES = {"episodes": "the gridworld model (.npz dataset)", "frames": "the image model (frames dataset)"}


def check_applies(given: list[str], kind: str, source: str = "config") -> None:
    """Refuse a key in `given` (`section.key` names a user set) that the model of `kind` never reads."""
    for key in given:
        if key in NOT_READ_BY[kind]:
            raise ConfigError(f"{source}: {key} does not apply to {MODEL_NAMES[kind]}, which never reads it; "
                              f"leave it out")


def given_keys(data: dict[str, Any]) -> list[str]:
    """`section.key` of every value in a `{section: {key: value}}` table (a TOML file, --set items)."""
    return [f"{section}.{key}" for section, values in data.items() if isinstance(values, dict) for key in values]


def to_dict(cfg: Config) -> dict[str, dict[str, Any]]:
    return dataclasses.asdict(cfg)


def to_toml(cfg: Config, kind: str | None = None) -> str:
    """The config as TOML; with `kind`, only the keys that model reads (what a run directory's config.toml holds,
    so that it can be given back as `--config` to a run of the same model)."""
    lines = []
    for section, values in to_dict(cfg).items():
        unread = NOT_READ_BY.get(kind, ()) if kind else ()
        shown = {k: v for k, v in values.items() if f"{section}.{k}" not in unread}
        if not shown:
            continue
        lines.append(f"[{section}]")
        for key, value in shown.items():
            if isinstance(value, bool):
                text = "true" if value else "false"
            elif isinstance(value, str):
                text = '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
            else:
                text = repr(value)
            lines.append(f"{key} = {text}")
        lines.append("")
    return "\n".join(lines)


def describe() -> list[tuple[str, Any, str]]:
    """(section.key, default, help) for every field: the source of `--help` and docs/config.md."""
    import ast
    import inspect

    rows = []
    for section, cls in SECTIONS.items():
        tree = ast.parse(inspect.getsource(cls))
        body = tree.body[0].body  # type: ignore[attr-defined]
        helps = {}
        for a, b in zip(body, body[1:], strict=False):
            if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant):
                helps[a.target.id] = b.value.value  # type: ignore[union-attr]
        for f in fields(cls):
            rows.append((f"{section}.{f.name}", f.default, helps.get(f.name, "")))
    return rows


def markdown_table() -> str:
    """docs/config.md's table, generated from the dataclasses (tests/test_config.py keeps the file in sync)."""
    rows = "".join(f"| `{key}` | `{default!r}` | {help_} |\n" for key, default, help_ in describe())
    presets = "".join(f"| `{name}` | `{values}` |\n" for name, values in PRESETS.items())
    return ("# Configuration\n\nEvery key, its default (the paper's value where the paper gives one) and its meaning. "
            "Set them in a TOML file (`--config FILE`, sections as below) or with `--set section.key=value`.\n\n"
            "| key | default | meaning |\n|---|---|---|\n" + rows
            + "\n## Presets\n\nEach preset is the defaults above with these changes.\n\n"
            + "| preset | changes |\n|---|---|\n" + presets)


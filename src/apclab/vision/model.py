"""Scaled APC for image worlds (paper Sec. II-C, Fig. 3, eq. 5-7; Sec. III-D).

    x_t (S x S RGB-D) --encoder--> s_t                      residual encoder, ResNet-18 style
    x^(2) = 24x24 versions of x_0..x_T --context--> s2      amortized inference of s2 (feedforward)
    e_T = H(s2)                                             eq. 5, the hypernetwork of the gridworld model
    h_t = tanh([s_t, a_t] W1 + b1 + h_{t-1} W2 + b2 + e_T W3 + b3)      eq. 6

    online (`infer_s2_causal`, `vision.causal_s2`): s2_t from x_0..x_t only, and e_t = H(s2_t) in place of
    e_T at step t, so that nothing that predicts x_{t+1} has seen it
    s_hat_{t+1} = ReLU(h_t W4 + b4)                         eq. 7
    x_hat_{t+1} = decoder(s_hat_{t+1}, e_T)                 residual decoder, mirror of the encoder

Eq. 6 writes `s_t W1`; the paper's model predicts "given the current inputs and actions", so we read it as
eq. 12 does, with the action one-hot beside s_t: `[s_t, a_t] W1`. The encoder ends in a ReLU, so s_t lies in
the same non-negative space as eq. 7's prediction s_hat_{t+1}.

Options (docs/config.md): `vision.decoder_top_down` lets the decoder read e_T beside s_hat_{t+1};
`vision.lower_input` "depth" feeds the frame encoder the depth channel alone, so that colour reaches the frame
only through s2; `vision.context_pool` pools the amortized encoder's features by mean or max;
`vision.context_input` "rgbd" lets it read depth beside colour. Why each exists, and what was measured with
and without it, is in docs/experiments/home-clusters.md.

Residual blocks are ResNet-18's basic block (two 3x3 convolutions with BatchNorm and a shortcut, He et al.)
written in plain torch. BatchNorm rather than a per-frame normalisation, which would remove a frame's overall
colour and brightness, what tells rooms apart. In eval mode BatchNorm uses its running statistics, so a frame's
code does not depend on the other frames of its batch. `width` is the first stage's channels (ResNet-18: 64)
and `blocks` the blocks per stage (ResNet-18: 2), so a CPU preset can be small. Every convolution runs on a
channels-last batch (`channels_last`), where oneDNN is faster, with the BatchNorm of vision/batchnorm.py.

Besides the amortized encoder, s2 can be inferred as in the gridworld, by gradient steps on the prediction
errors with the model frozen (eq. 1-2): `infer_s2_by_errors` in vision/evaluation.py.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from apclab.config import Config, ConfigError
from apclab.models.hypernet import Hypernet
from apclab.vision.batchnorm import BatchNorm2d, channels_last

CHANNELS = 4  # RGB + depth


class Pointwise(nn.Conv2d):
    """The shortcut's 1x1 convolution of stride s, run as a stride-1 one on every s-th row and column.

    The same product (a 1x1 convolution of stride s reads exactly those pixels), but torch's CPU path sends a
    strided 1x1 convolution on a channels-last batch with fewer input channels than oneDNN's block (8 with AVX2,
    16 with AVX-512) to a weight-gradient kernel that writes past its workspace (oneDNN issue 6035): on an AVX2
    CPU the `debug` preset's training hung or crashed. Stride 1 takes another path; where both paths run, the
    outputs and gradients are the same bit for bit (tests/test_vision.py). Parameters and state dict are
    nn.Conv2d's."""

    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__(c_in, c_out, 1, stride, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        s = self.stride[0]
        return F.conv2d(channels_last(x[:, :, ::s, ::s]) if s > 1 else x, self.weight)


class ResBlock(nn.Module):
    """ResNet's basic block: relu(bn(conv(relu(bn(conv(x))))) + shortcut(x))."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = BatchNorm2d(c_out)
        self.shortcut = nn.Identity() if stride == 1 and c_in == c_out else nn.Sequential(
            Pointwise(c_in, c_out, stride), BatchNorm2d(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x))))) + self.shortcut(x))


def _stage(c_in: int, c_out: int, blocks: int, stride: int) -> nn.Sequential:
    return nn.Sequential(ResBlock(c_in, c_out, stride), *[ResBlock(c_out, c_out) for _ in range(blocks - 1)])


class FrameEncoder(nn.Module):
    """(N, 4, S, S) in [0, 1] -> s (N, n) >= 0. A stride-2 stem, then 4 stages of widths w, 2w, 4w, 8w with
    strides 1, 2, 2, 2 (ResNet-18's), so S = 64 ends at 4 x 4, then a linear layer and a ReLU."""

    def __init__(self, size: int, width: int, blocks: int, state_dim: int, channels: int = CHANNELS):
        super().__init__()
        w = width
        self.stem = nn.Sequential(nn.Conv2d(channels, w, 3, 2, 1, bias=False), BatchNorm2d(w), nn.ReLU())
        self.stages = nn.Sequential(_stage(w, w, blocks, 1), _stage(w, 2 * w, blocks, 2),
                                    _stage(2 * w, 4 * w, blocks, 2), _stage(4 * w, 8 * w, blocks, 2))
        self.side = size // 16
        self.head = nn.Linear(8 * w * self.side**2, state_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        conv, bn, relu = self.stem
        # a one-channel input (depth alone) is NCHW and NHWC at once, and so is its convolution's output
        return F.relu(self.head(self.stages(relu(bn(channels_last(conv(channels_last(x)))))).flatten(1)))


class UpBlock(nn.Module):
    """Nearest-neighbour upsampling x2, then a residual block."""

    def __init__(self, c_in: int, c_out: int, blocks: int):
        super().__init__()
        self.blocks = _stage(c_in, c_out, blocks, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.blocks(channels_last(F.interpolate(x, scale_factor=2, mode="nearest")))


class FrameDecoder(nn.Module):
    """s (N, n) -> x_hat (N, 4, S, S) in [0, 1]: the encoder's mirror. A linear layer to 8w x S/16 x S/16,
    three upsampling stages (4w, 2w, w: S/2 x S/2), then a stride-2 transposed convolution to S x S, the
    mirror of the encoder's stem (no residual stage at full resolution, which would cost most of the time)."""

    def __init__(self, size: int, width: int, blocks: int, state_dim: int, top_down: int = 0):
        super().__init__()
        w = width
        self.side = size // 16
        self.head = nn.Linear(state_dim + top_down, 8 * w * self.side**2)
        self.stages = nn.Sequential(UpBlock(8 * w, 4 * w, blocks), UpBlock(4 * w, 2 * w, blocks),
                                    UpBlock(2 * w, w, blocks))
        self.out = nn.ConvTranspose2d(w, CHANNELS, 4, 2, 1)

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        """s (N, n), or [s_hat, e_T] (N, n + E) when the decoder reads the top-down embedding."""
        x = channels_last(F.relu(self.head(s)).view(s.shape[0], -1, self.side, self.side))
        return torch.sigmoid(self.out(self.stages(x)))


class ContextEncoder(nn.Module):
    """Amortized inference of s2 (Fig. 3): low-res frames (B, T, C, L, L) -> s2 (B, d); C = 3 (RGB) or 4
    (RGB-D, `vision.context_input`).

    Each frame goes through three stride-2 convolutions; their feature maps are pooled over the frame's
    positions and over the sequence (any length, order-free), then an MLP. Pooling over positions keeps what
    the frames show (colours, textures) and drops where it is in the view: the room, not the agent's view of
    it, is what s2 is meant to hold. (With the feature maps flattened instead, s2 learnt to carry the
    episode's particular views: room accuracy 0.47, ARI 0.19 on the built-in home.)

    `pool` "mean" averages; "max" keeps each feature's largest response, so s2 says which textures the episode
    saw and not how much of the view they filled. With the mean, each room's s2 lay along a line and KMeans cut
    the lines across rooms (docs/experiments/home-clusters.md: ARI 0.62 with the mean against 0.87 with max,
    the same home and training). "both" keeps the two side by side (each pooled over the frames as over the
    positions), so that s2 can also carry a texture's average strength, its grain, which a max does not see."""

    def __init__(self, low_res: int, width: int, hidden: int, d: int, pool: str = "mean", channels: int = 3):
        super().__init__()
        c, self.pool = width, pool
        self.frame = nn.Sequential(
            nn.Conv2d(channels, c, 3, 2, 1), nn.ReLU(), nn.Conv2d(c, 2 * c, 3, 2, 1), nn.ReLU(),
            nn.Conv2d(2 * c, 4 * c, 3, 2, 1), nn.ReLU())
        features = (8 if pool == "both" else 4) * c
        self.mix = nn.Sequential(nn.Linear(features, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, d))

    def features(self, low: torch.Tensor) -> torch.Tensor:
        """Each frame's feature maps pooled over its positions: (B, T, C, L, L) -> (B, T, 4c)."""
        b, t = low.shape[:2]
        maps = self.frame(channels_last(low.flatten(0, 1)))  # (B*T, 4c, 3, 3) for 24x24 frames
        if self.pool == "both":
            pooled = torch.cat([maps.amax((-2, -1)), maps.mean((-2, -1))], dim=1)
        else:
            pooled = maps.amax((-2, -1)) if self.pool == "max" else maps.mean((-2, -1))
        return pooled.reshape(b, t, -1)

    def forward(self, low: torch.Tensor) -> torch.Tensor:
        return self.pooled(self.features(low))

    def pooled(self, f: torch.Tensor) -> torch.Tensor:
        """s2 from the frames' pooled features (`features`): (B, T, F) -> (B, d)."""
        if self.pool == "both":  # the max half over frames by max, the mean half by mean
            half = f.shape[-1] // 2
            return self.mix(torch.cat([f[..., :half].amax(1), f[..., half:].mean(1)], dim=-1))
        return self.mix(f.amax(1) if self.pool == "max" else f.mean(1))  # positions, then frames

    def prefixes(self, low: torch.Tensor) -> torch.Tensor:
        """s2 of every prefix of the sequence, online: (B, T, C, L, L) -> (B, T, d), row t from frames 0..t
        (a running max or mean over the frames' features; the last row is `forward`'s)."""
        return self.pooled_prefixes(self.features(low))

    def pooled_prefixes(self, f: torch.Tensor) -> torch.Tensor:
        """`prefixes` from the frames' pooled features: (B, T, F) -> (B, T, d)."""
        if self.pool == "max":
            return self.mix(f.cummax(1).values)
        mean = f.cumsum(1) / torch.arange(1, f.shape[1] + 1, dtype=f.dtype, device=f.device)[:, None]
        if self.pool == "both":
            half = f.shape[-1] // 2
            return self.mix(torch.cat([f[..., :half].cummax(1).values, mean[..., half:]], dim=-1))
        return self.mix(mean)


def low_res(x: torch.Tensor, size: int) -> torch.Tensor:
    """The higher level's input x^(2): area-averaged frames (..., 4, S, S) -> (..., 4, L, L)
    (equal to `envs.egocentric.downsample`)."""
    lead = x.shape[:-3]
    return F.adaptive_avg_pool2d(x.flatten(0, len(lead) - 1) if lead else x, size).view(*lead, x.shape[-3], size, size)


COLOUR_LEVELS = 8  # levels a channel in `raw_features_of`' colour histogram: 8^3 = 512 bins


def raw_features_of(x: torch.Tensor, size: int) -> dict[str, torch.Tensor]:
    """Two descriptions of a batch of episodes x (B, T+1, 4, S, S) in [0, 1] with no model in them (the trivial
    baselines beside s2's scores, `vision.evaluation.raw_features`, and the colour neighbours of
    `vision.training.colour_neighbours`): `first_frame`, frame 0's RGB area-averaged to size x size, and
    `colours`, the histogram of the RGB colours of every pixel of every frame (`COLOUR_LEVELS` a channel)."""
    q, rgb = COLOUR_LEVELS, x[:, :, :3]
    level = (rgb * q).long().clamp_(0, q - 1)
    bins = ((level[:, :, 0] * q + level[:, :, 1]) * q + level[:, :, 2]).flatten(1)  # (B, pixels)
    offsets = torch.arange(len(bins), device=bins.device)[:, None] * q**3  # each episode's own 512 bins
    counts = torch.bincount((bins + offsets).flatten(), minlength=len(bins) * q**3).view(len(bins), q**3)
    return {"first_frame": low_res(rgb[:, 0], size).flatten(1).cpu(), "colours": (counts / bins.shape[1]).cpu()}


def grain(x: torch.Tensor, cell: int) -> torch.Tensor:
    """A frame's texture grain: the root mean square of its RGB gradients (the differences between neighbouring
    pixels, across and down) over each cell of cell x cell pixels, (..., 4, S, S) -> (..., 3, S/cell, S/cell).
    Where a frame is predicted as a blur, this says how fine and how strong the texture there is, which two
    rooms of the same mean colour need not share."""
    rgb = x[..., :3, :, :]
    dx, dy = rgb.diff(dim=-1), rgb.diff(dim=-2)
    energy = F.pad(dx * dx, (0, 1)) + F.pad(dy * dy, (0, 0, 0, 1))
    lead = energy.shape[:-3]
    pooled = F.avg_pool2d(energy.reshape(-1, *energy.shape[-3:]), cell)
    return pooled.sqrt().view(*lead, *pooled.shape[-3:])


def frames_to_input(rgb: torch.Tensor, depth_mm: torch.Tensor, depth_max_m: float) -> torch.Tensor:
    """uint8 rgb (..., S, S, 3) and uint16 depth in mm (..., S, S) -> float (..., 4, S, S) in [0, 1];
    depth scaled by `depth_max_m` and clipped. Each channel converted in place into the one output (no
    float copies of the inputs, no concatenation)."""
    out = torch.empty((*rgb.shape[:-3], 4, *rgb.shape[-3:-1]), dtype=torch.float32, device=rgb.device)
    out[..., :3, :, :].copy_(rgb.movedim(-1, -3)).div_(255.0)
    out[..., 3, :, :].copy_(depth_mm).div_(1000.0 * depth_max_m).clamp_(0.0, 1.0)
    return out


class VisionAPC(nn.Module):
    """Scaled APC (Fig. 3) as one class, one method per component: `encode`, `decode`, `infer_s2`, `top_down`,
    `lower_inputs`, `unroll`, `predict`."""

    def __init__(self, cfg: Config, size: int, n_actions: int):
        super().__init__()
        v, m = cfg.vision, cfg.model
        if size % 16:
            raise ValueError(f"frame size {size} is not a multiple of 16")
        self.size, self.n_actions, self.d, self.low_res_size = size, n_actions, m.d, v.low_res
        self.lower_channels = slice(0, 4) if v.lower_input == "rgbd" else slice(3, 4)
        self.encoder = FrameEncoder(size, v.width, v.blocks, v.state_dim, 4 if v.lower_input == "rgbd" else 1)
        self.top_down_decoder = v.decoder_top_down
        self.decoder = FrameDecoder(size, v.decoder_width or v.width, v.blocks, v.state_dim,
                                    m.embed_dim if v.decoder_top_down else 0)
        context_channels = len(v.context_input)  # rgb: 3, rgbd: 4
        self.context_channels = slice(0, context_channels)
        self.context = ContextEncoder(v.low_res, v.context_width, v.context_hidden, m.d, v.context_pool,
                                      context_channels)
        self.hypernet = Hypernet(m.d, m.embed_dim, m.hyper_hidden, m.hyper_layers)
        self.W1 = nn.Linear(v.state_dim + n_actions, v.rnn_hidden)  # [s_t, a_t] W1 + b1
        self.W2 = nn.Linear(v.rnn_hidden, v.rnn_hidden)  # h_{t-1} W2 + b2
        self.W3 = nn.Linear(m.embed_dim, v.rnn_hidden)  # e_T W3 + b3
        self.W4 = nn.Linear(v.rnn_hidden, v.state_dim)  # h_t W4 + b4
        self.rnn_hidden = v.rnn_hidden
        self.grain_cell = v.grain_cell
        if v.vicreg_expander:  # VICReg's expander: the loss's constraints on its output, not on s2 itself
            w = v.vicreg_expander
            self.expander = nn.Sequential(nn.Linear(m.d, w), nn.BatchNorm1d(w), nn.ReLU(), nn.Linear(w, w),
                                          nn.BatchNorm1d(w), nn.ReLU(), nn.Linear(w, w))
        if v.grain_weight:  # a head that predicts the next frame's grain from what the decoder reads
            if size % v.grain_cell:
                raise ConfigError(f"vision.grain_cell: {v.grain_cell} does not divide the frame size {size}")
            cells = 3 * (size // v.grain_cell) ** 2
            self.grain_head = nn.Sequential(
                nn.Linear(v.state_dim + (m.embed_dim if v.decoder_top_down else 0), v.context_hidden),
                nn.ReLU(), nn.Linear(v.context_hidden, cells))
        if v.cluster_weight:  # the cluster term's centres in s2, learned with the rest (vision/training.py)
            if v.clusters < 2:
                raise ValueError("vision.clusters must be resolved to the number of centres (>= 2) before the "
                                 "model is built (VisionTrainer does it from the dataset's rooms)")
            self.centres = nn.Parameter(torch.randn(v.clusters, m.d))

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """s_t: frames (..., 4, S, S) -> (..., n); from the depth channel alone with `vision.lower_input`
        "depth"."""
        lead = x.shape[:-3]
        x = x[..., self.lower_channels, :, :]
        return self.encoder(x.reshape(-1, *x.shape[-3:])).view(*lead, -1)

    def _decoder_input(self, s: torch.Tensor, e: torch.Tensor | None) -> torch.Tensor:
        """What the decoder (and the grain head) read: s (B, T, n), or [s, e] when the decoder reads e_T, given
        as (B, E) or as e_t of each step (B, T, E)."""
        if not self.top_down_decoder:
            return s
        if e is None:
            raise ValueError("this decoder reads the top-down embedding e_T: pass e")
        e = e[:, None].expand(-1, s.shape[1], -1) if e.dim() == 2 else e
        return torch.cat([s, e], dim=-1)

    def decode(self, s: torch.Tensor, e: torch.Tensor | None = None) -> torch.Tensor:
        """x_hat: states (B, T, n) and, if the decoder reads it, e_T (B, E), or e_t of each step (B, T, E)
        -> frames (B, T, 4, S, S)."""
        s = self._decoder_input(s, e)
        lead = s.shape[:-1]
        return self.decoder(s.reshape(-1, s.shape[-1])).view(*lead, CHANNELS, self.size, self.size)

    def predict_grain(self, s: torch.Tensor, e: torch.Tensor | None = None) -> torch.Tensor:
        """The next frames' grain (`grain`) from what the decoder reads: (B, T, n) [, e] -> (B, T, 3, C, C)."""
        s = self._decoder_input(s, e)
        c = self.size // self.grain_cell
        return self.grain_head(s).view(*s.shape[:-1], 3, c, c)

    def infer_s2(self, x: torch.Tensor) -> torch.Tensor:
        """Amortized inference: the episode's frames (B, T+1, 4, S, S) -> s2 (B, d), from their 24x24 RGB
        versions (the paper's "resized images"), or RGB-D with `vision.context_input` "rgbd" (depth tells
        rooms of one look apart by their size and shape)."""
        return self.context(self.context_input(x))

    def infer_s2_causal(self, x: torch.Tensor) -> torch.Tensor:
        """Amortized inference online: frames (B, T, 4, S, S) -> s2 (B, T, d), s2_t from frames 0..t only."""
        return self.context.prefixes(self.context_input(x))

    def context_input(self, x: torch.Tensor) -> torch.Tensor:
        """x^(2): what the amortized encoder reads of frames (B, T, 4, S, S) -> (B, T, C, L, L)."""
        return low_res(x[:, :, self.context_channels], self.low_res_size)

    def top_down(self, s2: torch.Tensor) -> torch.Tensor:
        """Eq. 5: e_T = H(s2), (..., d) -> (..., E)."""
        return self.hypernet(s2)

    def lower_inputs(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """[s_t, a_t] W1 + b1, the part of eq. 6 that does not depend on s2: (B, T, n), (B, T) -> (B, T, H)."""
        return self.W1(torch.cat([s, F.one_hot(a, self.n_actions).to(s.dtype)], dim=-1))

    def hidden(self, e: torch.Tensor, u: torch.Tensor, h: torch.Tensor | None = None) -> torch.Tensor:
        """h_1..h_T of eq. 6 over T teacher-forced steps: e (B, E), the same at every step, or e_t of each step
        (B, T, E) when s2 is inferred online; u (B, T, H) -> (B, T, H)."""
        top = self.W3(e)
        if h is None:
            h = u.new_zeros(u.shape[0], self.rnn_hidden)
        hs = []
        for t in range(u.shape[1]):
            h = torch.tanh(u[:, t] + self.W2(h) + (top[:, t] if top.dim() == 3 else top))
            hs.append(h)
        return torch.stack(hs, dim=1)

    def unroll(self, e: torch.Tensor, u: torch.Tensor, h: torch.Tensor | None = None):
        """Eq. 6-7 over T teacher-forced steps: e (B, E) or (B, T, E), u (B, T, H) -> s_hat (B, T, n), h_T (B, H)."""
        hs = self.hidden(e, u, h)
        return F.relu(self.W4(hs)), hs[:, -1]

    def predict(self, s2: torch.Tensor, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """s_hat_{t+1} of every transition under s2: (B, d), s (B, T, n), a (B, T) -> (B, T, n)."""
        return self.unroll(self.top_down(s2), self.lower_inputs(s, a))[0]

    def predict_frames(self, s2: torch.Tensor, x: torch.Tensor, a: torch.Tensor,
                       s: torch.Tensor | None = None) -> torch.Tensor:
        """x_hat_{t+1} of every transition, teacher-forced: s2 (B, d), frames x (B, T+1, 4, S, S), a (B, T)
        -> (B, T, 4, S, S). `s`: the frames' codes (B, T+1, n), if already computed."""
        s = self.encode(x) if s is None else s
        e = self.top_down(s2)
        s_hat = self.unroll(e, self.lower_inputs(s[:, :-1], a))[0]
        return self.decode(s_hat, e)

    def predict_frames_causal(self, x: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x_hat_{t+1} of every transition from frames 0..t only (s2_t inferred online, e_t = H(s2_t) at step
        t): frames x (B, T+1, 4, S, S), a (B, T) -> x_hat (B, T, 4, S, S), s2 (B, T, d). Frame t+1 enters
        nothing that predicts it."""
        seen = x[:, :-1]
        s2 = self.infer_s2_causal(seen)
        e = self.top_down(s2)
        s_hat = self.unroll(e, self.lower_inputs(self.encode(seen), a))[0]
        return self.decode(s_hat, e), s2

    def imagine(self, x: torch.Tensor, a: torch.Tensor, ks: tuple[int, ...]) -> dict[int, torch.Tensor]:
        """Open-loop rollouts from every start t: frames 0..t seen (s_t encoded, h_{t-1} teacher-forced, s2_t
        online), then k steps of eq. 6-7 on the model's own predictions s_hat under the taken actions
        a_t..a_{t+k-1}, e_t held. x (B, T+1, 4, S, S), a (B, T) -> {k: (B, T-k+1, 4, S, S)}, the imagined
        x_{t+k} for t = 0..T-k. k = 1 is `predict_frames_causal`."""
        seen = x[:, :-1]
        e = self.top_down(self.infer_s2_causal(seen))  # (B, T, E): e_t of start t
        s = self.encode(seen)  # (B, T, n): s_t of start t
        hs = self.hidden(e, self.lower_inputs(s, a))
        return {k: self.decode(c, e[:, : c.shape[1]]) for k, c in self.open_loop(e, s, a, hs, ks).items()}

    def open_loop(self, e: torch.Tensor, s: torch.Tensor, a: torch.Tensor, hs: torch.Tensor | None,
                  ks: tuple[int, ...]) -> dict[int, torch.Tensor]:
        """The states of `imagine`'s rollouts: e_t of each start (B, T, E), the codes s_t (B, T, n), actions
        (B, T) and the teacher-forced h_1..h_T (B, T, H) -> {k: s_hat_{t+k} (B, T-k+1, n)} for t = 0..T-k.
        `hs` None: every rollout starts from h = 0, the frames before t forgotten but for what s2_t holds."""
        steps = a.shape[1]
        if not ks or min(ks) < 1 or max(ks) > steps:
            raise ValueError(f"rollout lengths {ks}: each must be 1..{steps}, the episodes' transitions")
        if hs is None:
            h = s.new_zeros(s.shape[0], steps, self.rnn_hidden)
        else:
            h = torch.cat([hs.new_zeros(hs.shape[0], 1, hs.shape[2]), hs[:, :-1]], dim=1)  # h_{t-1} of start t
        top, cur, out = self.W3(e), s, {}
        for j in range(max(ks)):  # step j of every rollout takes action a_{t+j}; starts past the end pad
            act = a[:, (torch.arange(steps, device=a.device) + j).clamp(max=steps - 1)]
            h = torch.tanh(self.lower_inputs(cur, act) + self.W2(h) + top)
            cur = F.relu(self.W4(h))
            if j + 1 in ks:
                out[j + 1] = cur[:, : steps - j]
        return out

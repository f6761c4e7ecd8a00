"""The scaled APC image model (vision/model.py, vision/training.py, vision/evaluation.py): shapes through the residual
autoencoder, a frame's code independent of its batch, prediction-error inference batched == one at a time,
training lowers the loss and learns a tiny world to a threshold, resume == uninterrupted, the CLI end to end."""

import json
import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

from apclab.checkpoint import latest_checkpoint
from apclab.config import parse_set, preset
from apclab.vision.batchnorm import BatchNorm2d, channels_last
from apclab.vision.evaluation import _Windowed, dims_for, infer_s2_by_errors, raw_baselines, raw_features, ssim
from apclab.vision.frames import FramesWriter, base_meta, open_frames, write_chunk
from apclab.vision.model import VisionAPC, frames_to_input, grain, low_res
from apclab.vision.training import frame_sse, load_batch, losses, train_vision

DEBUG = preset("debug")


def synthetic(path, episodes: int = 64, tau: int = 4, size: int = 16, seed: int = 0,
              hues=((1.0, 0.2, 0.2), (0.2, 0.3, 1.0)), pose: np.ndarray | None = None):
    """A world with a known optimum: each frame is one colour; the room sets the hue, action 0 darkens by 60,
    1 brightens by 60, 2 changes nothing; depth is 1 m. Copying the last frame is wrong on 2 of 3 steps."""
    rng = np.random.default_rng(seed)
    hues = np.array(hues)
    labels = np.arange(episodes) % 2
    actions = rng.integers(0, 3, size=(episodes, tau))
    level = np.empty((episodes, tau + 1))
    level[:, 0] = rng.integers(2, 6, size=episodes) * 30.0
    for t in range(tau):
        level[:, t + 1] = np.clip(level[:, t] + np.select([actions[:, t] == 0, actions[:, t] == 1], [-60, 60], 0),
                                  0, 240)
    rgb = (level[:, :, None] * hues[labels][:, None, :]).round().astype(np.uint8)  # (N, T+1, 3)
    rgb = np.broadcast_to(rgb[:, :, None, None, :], (episodes, tau + 1, size, size, 3))
    w = FramesWriter(path)
    arrays = {"rgb": rgb, "depth": np.full((episodes, tau + 1, size, size), 1000, np.uint16), "actions": actions,
              "rooms": np.repeat(labels[:, None], tau + 1, 1),
              "pose": np.zeros((episodes, tau + 1, 3)) if pose is None else pose}
    hashes = write_chunk(w.tmp, 0, arrays)
    w.commit(base_meta(episodes, tau, size, episodes, ["red", "blue"], n_actions=3, generator="synthetic",
                       seed=seed, chunks=[{"index": 0, "episodes": episodes, "sha256": hashes}]))
    return open_frames(path)


def test_shapes_through_the_model():
    torch.manual_seed(0)
    m = VisionAPC(DEBUG, 64, 3)
    x = torch.rand(2, 5, 4, 64, 64)
    a = torch.randint(0, 3, (2, 4))
    s = m.encode(x)
    assert s.shape == (2, 5, DEBUG.vision.state_dim) and (s >= 0).all()
    frames = m.predict_frames(m.infer_s2(x), x, a).detach()
    assert frames.shape == (2, 4, 4, 64, 64) and 0 <= float(frames.min()) and float(frames.max()) <= 1
    assert low_res(x, 24).shape == (2, 5, 4, 24, 24)
    s2 = m.infer_s2(x)
    assert s2.shape == (2, DEBUG.model.d)
    pred = m.predict(s2, s[:, :-1], a)
    assert pred.shape == (2, 4, DEBUG.vision.state_dim) and (pred >= 0).all()  # eq. 7's ReLU


def test_decoder_width_widens_the_decoder_only():
    """`vision.decoder_width` sets the frame decoder's stages (4w, 2w, w) and leaves the encoder at
    `vision.width`; 0 (the default) is the encoder's width, the same model as before the key existed."""
    torch.manual_seed(0)
    same = VisionAPC(DEBUG, 64, 3)
    torch.manual_seed(0)
    zero = VisionAPC(parse_set(["vision.decoder_width=0"], DEBUG), 64, 3)
    assert all(torch.equal(p, q) for p, q in zip(same.state_dict().values(), zero.state_dict().values(), strict=True))
    wide = VisionAPC(parse_set(["vision.decoder_width=12"], DEBUG), 64, 3)
    assert wide.decoder.out.in_channels == 12 and wide.decoder.head.out_features == 8 * 12 * 4 * 4
    assert wide.encoder.head.in_features == same.encoder.head.in_features  # 8 * width * 4 * 4, width 4
    x, a = torch.rand(2, 4, 4, 64, 64), torch.randint(0, 3, (2, 3))
    assert wide.predict_frames(wide.infer_s2(x), x, a).shape == (2, 3, 4, 64, 64)


@pytest.mark.parametrize("shape", [(16, 8, 32, 32), (3, 5, 7, 3), (2, 6, 2, 3), (2, 6, 1, 1)])
def test_channels_last_batchnorm_is_torchs_batchnorm(shape):
    """BatchNorm2d on a channels-last batch (rows of C values, 16, 4 or 1 side by side as they divide M; a 1 x 1
    batch, NCHW as well, goes to nn.BatchNorm2d) gives nn.BatchNorm2d's output, input and parameter gradients
    and running statistics, in training and in eval mode, and keeps the batch channels-last."""
    torch.manual_seed(0)
    ref, ours = torch.nn.BatchNorm2d(shape[1]), BatchNorm2d(shape[1])
    with torch.no_grad():
        ref.weight.uniform_(0.5, 1.5)
        ref.bias.uniform_(-1, 1)
    ours.load_state_dict(ref.state_dict())
    x = torch.randn(*shape) * 3 + 1
    g = torch.randn(*shape)
    for training in (True, False, True):
        ref.train(training)
        ours.train(training)
        x_ref, x_ours = x.clone().requires_grad_(True), channels_last(x.clone()).requires_grad_(True)
        y_ref, y_ours = ref(x_ref), ours(x_ours)
        assert y_ours.is_contiguous(memory_format=torch.channels_last)
        y_ref.backward(g)
        y_ours.backward(g)
        torch.testing.assert_close(y_ours, y_ref, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(x_ours.grad, x_ref.grad, rtol=1e-5, atol=1e-5)
        for p, q in ((ours.weight, ref.weight), (ours.bias, ref.bias)):
            torch.testing.assert_close(p.grad, q.grad, rtol=1e-4, atol=1e-4)
            p.grad = q.grad = None
        torch.testing.assert_close(ours.running_mean, ref.running_mean)
        torch.testing.assert_close(ours.running_var, ref.running_var)
        assert int(ours.num_batches_tracked) == int(ref.num_batches_tracked)


def _batchnorm_in_row_blocks() -> None:
    from apclab.vision import batchnorm

    torch.set_num_threads(2)  # two row blocks, one of them on the pool's thread
    x = np.random.default_rng(0).random((4 * batchnorm.MIN_SPLIT_ROWS, 128), dtype=np.float32)
    s, _ = batchnorm._in_parts(batchnorm._column_sums, (x,), sums=2)
    np.testing.assert_allclose(s, x.sum(0, dtype=np.float64), rtol=1e-9)


def test_batchnorm_row_blocks_run_in_a_forked_child():
    """The row blocks' thread pool is made again in a forked child (whose copy of the pool has no threads): a
    pass there finishes rather than waiting on a thread that is not there. (torch's own threads cannot run in
    a forked child at all, so the pass is called on numpy arrays.)"""
    import multiprocessing

    _batchnorm_in_row_blocks()  # the parent's pool exists
    child = multiprocessing.get_context("fork").Process(target=_batchnorm_in_row_blocks)
    child.start()
    child.join(timeout=60)
    alive = child.is_alive()
    if alive:
        child.kill()
    assert not alive and child.exitcode == 0


def test_the_image_models_convolutions_run_channels_last():
    model = VisionAPC(DEBUG, 16, 3)
    seen = []
    for conv in (m for m in model.modules() if isinstance(m, torch.nn.Conv2d | torch.nn.ConvTranspose2d)):
        conv.register_forward_hook(lambda m, i, o: seen.append(o.is_contiguous(memory_format=torch.channels_last)))
    x = torch.rand(2, 3, 4, 16, 16)
    model.predict_frames(model.infer_s2(x), x, torch.zeros(2, 2, dtype=torch.int64))
    assert seen and all(seen)


def test_the_shortcuts_strided_pointwise_convolution_is_conv2ds():
    """The shortcut's 1x1 stride-2 convolution (`Pointwise`) gives nn.Conv2d's output and gradients bit for bit
    where nn.Conv2d's kernels are sound (16 input channels), and the float64 gradient where they are not (4 input
    channels on a channels-last batch: oneDNN's weight gradient hung or crashed there on an AVX2 CPU)."""
    from apclab.vision.model import Pointwise

    torch.manual_seed(0)
    for c_in, size in ((16, 16), (4, 32)):
        x = torch.randn(24, c_in, size, size).contiguous(memory_format=torch.channels_last)
        g = torch.randn(24, 2 * c_in, size // 2, size // 2).contiguous(memory_format=torch.channels_last)
        ours = Pointwise(c_in, 2 * c_in, 2)
        xo = x.clone().requires_grad_()
        y = ours(xo)
        y.backward(g)
        assert y.shape == g.shape and y.is_contiguous(memory_format=torch.channels_last)
        want_w = torch.einsum("nohw,nihw->oi", g.double(), x[:, :, ::2, ::2].double())
        torch.testing.assert_close(ours.weight.grad[:, :, 0, 0].double(), want_w, rtol=1e-5, atol=1e-4)
        if c_in == 16:
            conv = torch.nn.Conv2d(c_in, 2 * c_in, 1, 2, bias=False)
            conv.weight.data.copy_(ours.weight.data)
            xt = x.clone().requires_grad_()
            yt = conv(xt)
            yt.backward(g)
            assert torch.equal(y, yt) and torch.equal(xo.grad, xt.grad)
            assert torch.equal(ours.weight.grad, conv.weight.grad)


def test_frames_to_input_scales_rgb_and_depth():
    rgb = torch.tensor([[[[0, 255, 51]]]], dtype=torch.uint8)  # (1, 1, 1, 3)
    depth = torch.tensor([[[5000]]], dtype=torch.int32)  # 5 m
    x = frames_to_input(rgb, depth, depth_max_m=10.0)
    assert x.shape == (1, 4, 1, 1)
    np.testing.assert_allclose(x[0, :, 0, 0].numpy(), [0.0, 1.0, 0.2, 0.5], atol=1e-6)
    assert float(frames_to_input(rgb, depth * 3, 10.0)[0, 3, 0, 0]) == 1.0  # 15 m clipped
    # a batch as load_batch passes it (uint16 millimetres): to the bit what converting each channel and
    # concatenating gives
    g = torch.Generator().manual_seed(0)
    rgb = torch.randint(0, 256, (2, 3, 8, 8, 3), dtype=torch.uint8, generator=g)
    depth = torch.randint(0, 20000, (2, 3, 8, 8), dtype=torch.int32, generator=g)
    apart = torch.cat([rgb.float().div(255.0).movedim(-1, -3),
                       (depth.float() / 10000.0).clamp(0.0, 1.0).unsqueeze(-3)], -3)
    assert torch.equal(frames_to_input(rgb, depth.to(torch.uint16), 10.0), apart)


def test_a_frames_code_does_not_depend_on_its_batch():
    torch.manual_seed(0)
    m = VisionAPC(DEBUG, 64, 3).eval()
    x = torch.rand(6, 4, 64, 64)
    together = m.encode(x)
    alone = torch.cat([m.encode(x[i : i + 1]) for i in range(6)])
    torch.testing.assert_close(together, alone, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("pool", ["mean", "max", "both"])
def test_amortized_s2_by_pool(pool):
    """Every pool ignores the order of the frames; max pooling also ignores how often a view recurs (how much of
    the episode a wall fills), which mean pooling (alone or beside the max) does not: the s2 of an episode stays
    put when one of its frames is shown again."""
    torch.manual_seed(0)
    m = VisionAPC(parse_set([f"vision.context_pool={pool}"], DEBUG), 64, 3).eval()
    x = torch.rand(1, 5, 4, 64, 64)
    with torch.no_grad():
        s2 = m.infer_s2(x)
        torch.testing.assert_close(m.infer_s2(x.flip(1)), s2, rtol=1e-5, atol=1e-6)
        repeated = m.infer_s2(torch.cat([x, x[:, :1], x[:, :1]], dim=1))
    if pool == "max":
        torch.testing.assert_close(repeated, s2, rtol=0, atol=0)
    else:
        assert float((repeated - s2).abs().max()) > 1e-5  # measured: mean 1e-4 and more, both 2.6e-5


def test_amortized_s2_reads_depth_only_when_told():
    """`vision.context_input` "rgb" (the default): s2 ignores the depth channel; "rgbd": it reads it."""
    torch.manual_seed(0)
    x = torch.rand(2, 5, 4, 64, 64)
    y = x.clone()
    y[:, :, 3] = torch.rand_like(y[:, :, 3])
    for given, reads_depth in (("rgb", False), ("rgbd", True)):
        m = VisionAPC(parse_set([f"vision.context_input={given}"], DEBUG), 64, 3).eval()
        assert m.context.frame[0].in_channels == (4 if reads_depth else 3)
        with torch.no_grad():
            moved = float((m.infer_s2(y) - m.infer_s2(x)).abs().max())
            moved_online = float((m.infer_s2_causal(y) - m.infer_s2_causal(x)).abs().max())
        assert (moved > 1e-5, moved_online > 1e-5) == (reads_depth, reads_depth)


@pytest.mark.parametrize("pool,context_input", [("mean", "rgb"), ("max", "rgb"), ("max", "rgbd"), ("both", "rgb")])
def test_online_s2_and_causal_predictions_never_see_the_frame_they_predict(pool, context_input):
    """s2_t reads frames 0..t only (its last row is the whole-sequence s2), so the prediction of x_{t+1} and
    every rollout from frame t are unchanged when frames after t are replaced; a rollout of one step is the
    causal next-frame prediction."""
    torch.manual_seed(0)
    m = VisionAPC(parse_set([f"vision.context_pool={pool}", f"vision.context_input={context_input}"], DEBUG), 16,
                  3).eval()
    x, a = torch.rand(3, 5, 4, 16, 16), torch.randint(0, 3, (3, 4))
    with torch.no_grad():
        online = m.infer_s2_causal(x)
        torch.testing.assert_close(online[:, -1], m.infer_s2(x), rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(online[:, 1], m.infer_s2(x[:, :2]), rtol=1e-5, atol=1e-6)
        pred, s2 = m.predict_frames_causal(x, a)
        rolled = m.imagine(x, a, (1, 2, 4))
        torch.testing.assert_close(rolled[1], pred, rtol=1e-5, atol=1e-6)
        assert rolled[2].shape == (3, 3, 4, 16, 16) and rolled[4].shape == (3, 1, 4, 16, 16)
        for t in range(4):  # frames t+1.. replaced by noise
            y = x.clone()
            y[:, t + 1 :] = torch.rand_like(y[:, t + 1 :])
            torch.testing.assert_close(m.predict_frames_causal(y, a)[0][:, : t + 1], pred[:, : t + 1], rtol=0, atol=0)
            other = m.imagine(y, a, (1, 2, 4))
            for k in (1, 2, 4):
                torch.testing.assert_close(other[k][:, : t + 1], rolled[k][:, : t + 1], rtol=0, atol=0)
        assert float((m.predict_frames_causal(torch.rand_like(x), a)[0] - pred).abs().max()) > 1e-6  # frames matter
    with pytest.raises(ValueError, match="rollout lengths"):
        m.imagine(x, a, (5,))


def test_ssim_and_the_dimensions_s2_uses():
    x = torch.rand(2, 4, 32, 32)
    torch.testing.assert_close(ssim(x, x), torch.ones(2))
    assert float(ssim(x, (x + 0.3 * torch.rand_like(x)).clamp(0, 1)).max()) < 0.95
    p, q = (torch.full((1, 4, 16, 16), v, dtype=torch.float64) for v in (0.2, 0.6))  # flat: luminance term only
    c1 = 0.01**2
    assert float(ssim(p, q)) == pytest.approx((2 * 0.2 * 0.6 + c1) / (0.2**2 + 0.6**2 + c1), rel=1e-5)
    # the separable window's products against the 11 x 11 Gaussian window as one 2-D convolution
    g = torch.exp(-((torch.arange(11, dtype=torch.float64) - 5) ** 2) / (2 * 1.5**2))
    k2 = (g[:, None] * g[None, :] / g.sum() ** 2).expand(3, 1, 11, 11)
    a, b = (torch.rand(2, 3, 24, 30, dtype=torch.float64) for _ in range(2))  # frames need not be square
    mu_a, mu_b = (torch.nn.functional.conv2d(z, k2, groups=3) for z in (a, b))
    var_a, var_b, cov = (torch.nn.functional.conv2d(z, k2, groups=3) - m
                         for z, m in ((a * a, mu_a**2), (b * b, mu_b**2), (a * b, mu_a * mu_b)))
    c2 = 0.03**2
    direct = ((2 * mu_a * mu_b + c1) * (2 * cov + c2) / ((mu_a**2 + mu_b**2 + c1) * (var_a + var_b + c2)))
    direct = direct.mean((1, 2, 3))
    pad = torch.zeros(2, 1, 24, 30, dtype=torch.float64)  # the depth channel, which SSIM does not read
    torch.testing.assert_close(ssim(torch.cat([a, pad], 1), torch.cat([b, pad], 1)), direct)
    # each frame's windowed moments computed once for every pair it enters: the SSIM of each pair alone
    x = torch.rand(3, 6, 4, 32, 32, dtype=torch.float64)
    pred = torch.rand(3, 4, 4, 32, 32, dtype=torch.float64)
    windowed = _Windowed(x)
    torch.testing.assert_close(windowed.of(pred, slice(2, None)), ssim(pred, x[:, 2:]))
    torch.testing.assert_close(windowed.between(slice(0, 4), slice(2, None)), ssim(x[:, :4], x[:, 2:]))
    assert float(windowed.between(slice(0, 4), slice(0, 4)).min()) == pytest.approx(1.0)
    rng = np.random.default_rng(0)
    plane = rng.normal(size=(200, 2)) @ rng.normal(size=(2, 32))  # 32-d points on a plane
    assert dims_for(plane) == 2 and dims_for(rng.normal(size=(200, 32))) > 20 and dims_for(np.ones((5, 3))) == 0


def test_prediction_errors_refine_the_amortized_guess():
    """From `init`, zero steps return the guess; steps lower the episode's prediction error below the guess's."""
    torch.manual_seed(0)
    m = VisionAPC(DEBUG, 16, 3)
    x, a = torch.rand(2, 4, 4, 16, 16), torch.randint(0, 3, (2, 3))
    guess = m.infer_s2(x).detach()
    torch.testing.assert_close(infer_s2_by_errors(m, DEBUG, x, a, steps=0, init=guess), guess)
    refined = infer_s2_by_errors(m, DEBUG, x, a, steps=20, init=guess)
    m.eval()

    def err(z):
        with torch.no_grad():
            return float(((m.predict_frames(z, x, a) - x[:, 1:]) ** 2).sum())

    assert err(refined) < err(guess)


@pytest.mark.parametrize("grain_weight", [0.0, 4.0])
def test_prediction_error_inference_batched_equals_one_at_a_time(grain_weight):
    """Batched == one episode at a time; with `vision.grain_weight` the grain's error is part of eq. 1's error,
    so the same model and episodes give another s2 than with the frames' error alone."""
    cfg = parse_set([f"vision.grain_weight={grain_weight}", "vision.grain_cell=4"], DEBUG)
    torch.manual_seed(0)
    m = VisionAPC(cfg, 16, 3)
    x, a = torch.rand(3, 4, 4, 16, 16), torch.randint(0, 3, (3, 3))
    batch = infer_s2_by_errors(m, cfg, x, a, steps=6)
    one = torch.cat([infer_s2_by_errors(m, cfg, x[i : i + 1], a[i : i + 1], steps=6) for i in range(3)])
    torch.testing.assert_close(batch, one, rtol=1e-4, atol=1e-6)
    assert float(batch.abs().max()) > 0  # it moved from the prior
    assert all(p.requires_grad for p in m.parameters())  # the model is unfrozen again
    if grain_weight:
        frames_only = infer_s2_by_errors(m, replace(cfg, vision=replace(cfg.vision, grain_weight=0.0)), x, a, steps=6)
        assert float((frames_only - batch).abs().max()) > 1e-4


def test_resume_equals_uninterrupted(tmp_path):
    ds = synthetic(tmp_path / "tiny.frames", episodes=16)
    cfg = parse_set(["vision.epochs=3", "train.checkpoint_every=2"], DEBUG)  # 6 updates
    full = train_vision(ds, cfg, tmp_path / "full")
    train_vision(ds, cfg, tmp_path / "cut", stop_after=4)
    assert latest_checkpoint(tmp_path / "cut").name == "step-00000004"
    with pytest.raises(Exception, match="already holds a run"):
        train_vision(ds, cfg, tmp_path / "cut")
    resumed = train_vision(ds, cfg, tmp_path / "cut", resume=True)
    assert resumed.step == full.step == 6
    for (k, p), q in zip(full.model.state_dict().items(), resumed.model.state_dict().values(), strict=True):
        assert torch.equal(p, q), k
    with pytest.raises(Exception, match="another config"):
        train_vision(ds, replace(cfg, train=replace(cfg.train, lr=0.01)), tmp_path / "cut", resume=True)


def test_loader_workers_read_the_same_minibatches_and_bf16_trains(tmp_path):
    """DataLoader workers reading ahead give the weights of reading in the update, bit for bit, also across a
    resume; bf16 autocast (the GPU preset's; here on the CPU) trains to a finite, lower loss."""
    ds = synthetic(tmp_path / "tiny.frames", episodes=16)
    cfg = parse_set(["vision.epochs=3", "train.checkpoint_every=2"], DEBUG)  # 6 updates
    plain = train_vision(ds, cfg, tmp_path / "plain")
    ahead = parse_set(["vision.loader_workers=2"], cfg)
    train_vision(ds, ahead, tmp_path / "ahead", stop_after=3)
    read_ahead = train_vision(ds, ahead, tmp_path / "ahead", resume=True)
    for (k, p), q in zip(plain.model.state_dict().items(), read_ahead.model.state_dict().values(), strict=True):
        assert torch.equal(p, q), k
    half = train_vision(ds, parse_set(["vision.bf16=true", "vision.epochs=6"], cfg), tmp_path / "bf16")
    assert np.isfinite(half.final_loss) and half.final_loss < half.first_loss
    with pytest.raises(Exception, match=r"vision.loader_workers: must be >= 0, got -1"):
        parse_set(["vision.loader_workers=-1"], DEBUG)


def _descended(cfg, x: torch.Tensor, a: torch.Tensor, steps: int = 40) -> VisionAPC:
    """A 16x16 model of 3 actions from seed 0 after `steps` Adam steps (rate 3e-3) on `losses` of one batch."""
    torch.manual_seed(0)
    m = VisionAPC(cfg, 16, 3)
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    for _ in range(steps):
        terms = losses(m, cfg, x, a)
        opt.zero_grad()
        terms["loss"].backward()
        opt.step()
    return m


def test_the_rollout_term_is_imagines_error_and_training_on_it_lowers_it(tmp_path):
    """With vision.rollout_weight r the loss holds r x the error of x_{t+k} imagined open-loop (`imagine`'s, at
    k = vision.rollout_steps; at k = 1 the next-frame term itself), none without it; descending it lowers the
    k-step error below what the same steps without it reach; a k past the episodes is refused."""
    torch.manual_seed(0)
    x, a = torch.rand(4, 5, 4, 16, 16), torch.randint(0, 3, (4, 4))
    m = VisionAPC(DEBUG, 16, 3)
    assert "rollout" not in losses(m, DEBUG, x, a)
    for k in (1, 3, 4):
        cfg = parse_set(["vision.rollout_weight=0.5", f"vision.rollout_steps={k}"], DEBUG)
        terms = losses(m, cfg, x, a)
        with torch.no_grad():
            far = m.imagine(x, a, (k,))[k]
        assert torch.allclose(terms["rollout"], 0.5 * frame_sse(far, x[:, k:]).mean(), rtol=1e-5)
        if k == 1:
            assert torch.allclose(terms["rollout"], 0.5 * terms["pred"], rtol=1e-6)
    ds = synthetic(tmp_path / "tiny.frames", episodes=16, tau=4)  # colours a rollout can foresee
    x, a, _ = load_batch(ds, np.arange(16), DEBUG, torch.device("cpu"))
    errors = {}
    for r in (0.0, 1.0):
        m = _descended(parse_set([f"vision.rollout_weight={r}", "vision.rollout_steps=4"], DEBUG), x, a)
        with torch.no_grad():
            errors[r] = float(frame_sse(m.imagine(x, a, (4,))[4], x[:, 4:]).mean())
    assert errors[1.0] < 0.8 * errors[0.0], errors  # measured: 31.7 against 48.5
    ds = synthetic(tmp_path / "short.frames", episodes=4, tau=3)
    with pytest.raises(Exception, match=r"vision.rollout_steps: 5 is longer than the dataset's episodes \(3"):
        train_vision(ds, parse_set(["vision.rollout_weight=1"], DEBUG), tmp_path / "run")
    with pytest.raises(Exception, match=r"vision.rollout_weight: must be >= 0, got -1"):
        parse_set(["vision.rollout_weight=-1"], DEBUG)


def test_rollouts_from_a_reset_state_forget_the_codes_before_their_start():
    """`open_loop` without the teacher-forced states (`vision.rollout_reset`): the rollout from start t reads
    s_t, the actions from t and e_t only, so codes before t replaced by noise leave it as it was; with the
    teacher-forced states they move it."""
    torch.manual_seed(0)
    m = VisionAPC(DEBUG, 16, 3).eval()
    b, t, t0 = 3, 4, 2
    e, s = torch.randn(b, t, DEBUG.model.embed_dim), torch.rand(b, t, DEBUG.vision.state_dim)
    a = torch.randint(0, 3, (b, t))
    noisy = s.clone()
    noisy[:, :t0] = torch.rand(b, t0, s.shape[2])
    with torch.no_grad():
        reset = [m.open_loop(e, codes, a, None, (2,))[2] for codes in (s, noisy)]
        forced = [m.open_loop(e, codes, a, m.hidden(e, m.lower_inputs(codes, a)), (2,))[2] for codes in (s, noisy)]
    assert torch.equal(reset[0][:, t0:], reset[1][:, t0:]) and not torch.equal(reset[0][:, :t0], reset[1][:, :t0])
    assert not torch.allclose(forced[0][:, t0:], forced[1][:, t0:])
    cfg = parse_set(["vision.rollout_weight=1", "vision.rollout_steps=2", "vision.rollout_reset=true"], DEBUG)
    x, acts = torch.rand(b, t + 1, 4, 16, 16), torch.randint(0, 3, (b, t))
    assert "rollout" in losses(m, cfg, x, acts)


def test_batchnorm_statistics_are_re_estimated_with_the_final_weights(tmp_path):
    """After the last update each BatchNorm's running mean and variance are the plain averages, over the
    `vision.bn_batches` minibatches drawn as updates past the last, of its inputs' batch mean and unbiased
    variance under the final weights (computed here from hooks); the weights are those of a run without it."""
    from apclab.runloop import batch_indices

    ds = synthetic(tmp_path / "tiny.frames", episodes=16)
    cfg = parse_set(["vision.epochs=2", "vision.bn_batches=3"], DEBUG)  # 4 updates of 8 episodes
    run = train_vision(ds, cfg, tmp_path / "run")
    plain = train_vision(ds, parse_set(["vision.bn_batches=0"], cfg), tmp_path / "plain")
    for (k, p), q in zip(run.model.named_parameters(), plain.model.parameters(), strict=True):
        assert torch.equal(p, q), k
    name, norm = next((k, m) for k, m in run.model.named_modules() if isinstance(m, torch.nn.BatchNorm2d))
    seen = []
    hook = norm.register_forward_hook(lambda m, inp, out: seen.append(inp[0].detach().clone()))
    model = run.model
    model.train()
    frozen = {k: v.clone() for k, v in model.state_dict().items()}
    with torch.no_grad():
        for j in range(3):
            idx = batch_indices(cfg.train.seed, 4 + j, ds.n_episodes, cfg.vision.batch_size)
            x, a, _ = load_batch(ds, idx, cfg, torch.device("cpu"))
            losses(model, cfg, x, a)
    hook.remove()
    model.load_state_dict(frozen)  # the hooks' passes moved the running statistics: put them back
    means = torch.stack([v.mean((0, 2, 3)) for v in seen])
    variances = torch.stack([v.transpose(0, 1).flatten(1).var(1) for v in seen])
    assert len(seen) == 3
    assert torch.allclose(norm.running_mean, means.mean(0), atol=1e-5)
    assert torch.allclose(norm.running_var, variances.mean(0), rtol=1e-4)
    assert not torch.allclose(norm.running_mean, plain.model.state_dict()[f"{name}.running_mean"])


def test_the_latent_term_draws_predicted_codes_to_the_next_frames_code():
    """With vision.latent_weight the loss holds w ||s_hat_{t+1} - s_{t+1}||^2 (none without it), and descending
    it shrinks the gap between the predicted code and the code of the frame it predicts; without the term, the
    same steps leave the gap larger."""
    torch.manual_seed(0)
    x, a = torch.rand(4, 4, 4, 16, 16), torch.randint(0, 3, (4, 3))
    assert "latent" not in losses(VisionAPC(DEBUG, 16, 3), DEBUG, x, a)
    gaps = {}
    for w in (0.0, 1.0):
        m = _descended(parse_set([f"vision.latent_weight={w}"], DEBUG), x, a)
        with torch.no_grad():
            s = m.encode(x)
            s_hat = m.unroll(m.top_down(m.infer_s2_causal(x[:, :-1])), m.lower_inputs(s[:, :-1], a))[0]
            gaps[w] = float(((s_hat - s[:, 1:]) ** 2).sum(-1).mean())
    assert gaps[1.0] < 0.5 * gaps[0.0], gaps


def test_grain_is_the_rms_of_rgb_gradients_per_cell():
    """`grain` against a loop over cells on random frames; a uniform frame has none, and a checkerboard of 0 and
    1 has a gradient of 1 across and down at every pixel but the last row and column (an 8 x 8 cell: 64 + 64
    squared differences inside the frame, 56 + 64 at its right edge, 56 + 56 in its corner)."""
    torch.manual_seed(0)
    x = torch.rand(2, 3, 4, 16, 16)
    g = grain(x, 4)
    assert g.shape == (2, 3, 3, 4, 4)
    rgb = x[..., :3, :, :].double()
    for i in range(4):
        for j in range(4):
            block = rgb[..., 4 * i: 4 * i + 5, 4 * j: 4 * j + 5]  # the cell and the pixels past its edge
            dx = block[..., :4, 1:] - block[..., :4, :-1]
            dy = block[..., 1:, :4] - block[..., :-1, :4]
            if j == 3:
                dx = dx[..., :, :3]  # no pixel past the frame's edge: no difference there
            if i == 3:
                dy = dy[..., :3, :]
            want = ((dx**2).sum((-2, -1)) + (dy**2).sum((-2, -1))) / 16
            assert torch.allclose(g[..., i, j].double(), want.sqrt(), atol=1e-6)
    assert float(grain(torch.full((1, 4, 16, 16), 0.3), 8).abs().max()) == 0.0
    board = (torch.arange(16)[:, None] + torch.arange(16)[None, :]) % 2
    cb = grain(board.float().expand(1, 4, 16, 16), 8)[0, 0]
    assert torch.allclose(cb, torch.tensor([[128, 120], [120, 112]]).div(64).sqrt())


def test_the_grain_term_is_predicted_grains_error_and_training_on_it_lowers_it(tmp_path):
    """With vision.grain_weight g the loss holds g c^2 ||grain_hat - grain(x_{t+1})||^2 (none, and no grain
    head, without it: the model is the one before); descending it brings the predicted grain near the frames'."""
    torch.manual_seed(0)
    x, a = torch.rand(4, 4, 4, 16, 16), torch.randint(0, 3, (4, 3))
    plain = VisionAPC(DEBUG, 16, 3)
    assert "grain" not in losses(plain, DEBUG, x, a) and not hasattr(plain, "grain_head")
    cfg = parse_set(["vision.grain_weight=0.5", "vision.grain_cell=4"], DEBUG)
    m = VisionAPC(cfg, 16, 3)
    terms = losses(m, cfg, x, a)
    with torch.no_grad():
        s = m.encode(x[:, :-1])  # as `losses` encodes them: BatchNorm in training mode reads the batch
        e = m.top_down(m.infer_s2_causal(x[:, :-1]))
        s_hat = m.unroll(e, m.lower_inputs(s, a))[0]
        want = 0.5 * 16 * ((m.predict_grain(s_hat, e) - grain(x[:, 1:], 4)) ** 2).sum((-3, -2, -1)).mean()
    assert torch.allclose(terms["grain"], want, rtol=1e-5)
    before = float(terms["grain"])
    after = float(losses(_descended(cfg, x, a), cfg, x, a)["grain"])
    assert after < 0.2 * before, (before, after)
    ds = synthetic(tmp_path / "tiny.frames", episodes=4, tau=3)
    with pytest.raises(Exception, match=r"vision.grain_cell: 5 does not divide the frame size 16"):
        train_vision(ds, parse_set(["vision.grain_weight=1", "vision.grain_cell=5"], DEBUG), tmp_path / "run")
    with pytest.raises(Exception, match=r"vision.grain_weight: must be >= 0, got -1"):
        parse_set(["vision.grain_weight=-1"], DEBUG)


def test_learns_rendered_frames_past_the_mean_frame(tmp_path):
    """A few updates lower the loss, and 40 bring next-frame prediction below the error of the best constant
    prediction (the per-pixel mean frame of the batch), a threshold known in closed form."""
    from apclab.envs.egocentric import render_available

    ok, why = render_available()
    if not ok:
        pytest.skip(f"no headless OpenGL (EGL/Mesa): {why}")
    from apclab import collect

    collect.home(None, 8, 3, tmp_path / "d.frames", seed=0)
    ds = open_frames(tmp_path / "d.frames")
    torch.manual_seed(0)
    model = VisionAPC(DEBUG, ds.size, ds.n_actions)
    opt = torch.optim.Adam(model.parameters(), lr=DEBUG.train.lr)
    x, a, _ = load_batch(ds, np.arange(8), DEBUG, torch.device("cpu"))
    target = x[:, 1:]
    mean_frame_sse = float(((target - target.mean((0, 1), keepdim=True)) ** 2).sum((-3, -2, -1)).mean())
    curve = []
    for _ in range(40):
        terms = losses(model, DEBUG, x, a)
        curve.append(float(terms["pred"].detach()))
        opt.zero_grad()
        terms["loss"].backward()
        opt.step()
    assert curve[10] < 0.6 * curve[0]
    assert float(losses(model, DEBUG, x, a)["pred"].detach()) < 0.8 * mean_frame_sse, (curve, mean_frame_sse)


def test_cli_train_and_evaluate_on_frames(tmp_path):
    ds = synthetic(tmp_path / "tiny.frames", episodes=16)
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "apclab"]
    r = subprocess.run(cmd + ["train", "--data", str(ds.path), "--preset", "debug", "--set", "vision.epochs=1",
                              "--out", str(run)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "trained 2 updates (16 episodes) of the image model" in r.stdout
    assert json.loads((run / "run.json").read_text())["dataset_kind"] == "frames"
    r = subprocess.run(cmd + ["evaluate", "--run", str(run), "--data", str(ds.path), "--json"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    for key in ("ari", "room_accuracy", "psnr_causal", "psnr_in_sample", "psnr_copy_last_frame", "ari_pe",
                "room_accuracy_pe", "psnr_in_sample_pe", "ari_pe_refined", "n_episodes", "s2_dims_95"):
        assert key in m, key
    assert set(m["rollout_psnr"]) == set(m["rollout_psnr_copy"]) == {"1", "2", "3", "4"}  # tau = 4
    assert m["n_episodes"] == 16 and -1 <= m["ari"] <= 1 and 0 <= m["room_accuracy"] <= 1
    r = subprocess.run(cmd + ["evaluate", "--run", str(run), "--data", str(ds.path), "--json",
                              "--no-prediction-errors"], capture_output=True, text=True, timeout=300)
    quick = json.loads(r.stdout)
    assert r.returncode == 0 and not any(k.endswith(("_pe", "_pe_refined")) for k in quick), r.stderr
    assert quick["ari"] == m["ari"] and quick["psnr_causal"] == m["psnr_causal"]  # the rest unchanged
    for extra, message in ((["--nproc", "2"], "--nproc 2: the image model trains in one process"),
                           (["--set", "vision.width=0"], "vision.width: must be > 0, got 0")):
        r = subprocess.run(cmd + ["train", "--data", str(ds.path), "--preset", "debug", "--out",
                                  str(tmp_path / "r2"), *extra], capture_output=True, text=True, timeout=300)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and message in r.stderr, r.stderr


# --- the run loop's checks, which the image trainer shares with the grid trainer (runloop.py) ---------------------


def test_a_non_finite_loss_stops_the_image_trainer_before_its_checkpoint(tmp_path, monkeypatch):
    from apclab.runloop import NumericalError
    from apclab.vision import training

    ds = synthetic(tmp_path / "tiny.frames", episodes=16)
    cfg = parse_set(["vision.epochs=3", "train.checkpoint_every=2"], DEBUG)
    real, calls = training.losses, {"n": 0}

    def spoiled(*args):
        calls["n"] += 1
        out = real(*args)
        if calls["n"] == 3:  # update 3: after the checkpoint of update 2
            out["loss"] = out["loss"] * float("nan")
        return out

    monkeypatch.setattr(training, "losses", spoiled)
    with pytest.raises(NumericalError, match=r"^train: loss became nan at update 3; stopped, last good checkpoint"):
        train_vision(ds, cfg, tmp_path / "run")
    assert latest_checkpoint(tmp_path / "run").name == "step-00000002"


def test_non_finite_weights_stop_the_image_trainer_before_a_checkpoint(tmp_path, monkeypatch):
    from apclab.runloop import NumericalError
    from apclab.vision import training

    ds = synthetic(tmp_path / "tiny.frames", episodes=16)
    cfg = parse_set(["vision.epochs=3", "train.checkpoint_every=2"], DEBUG)
    real = training.VisionTrainer.step

    def step(self, k):
        out = real(self, k)
        if k == 3:  # update 4 (a checkpoint update) spoils a weight after its loss was computed, finite
            with torch.no_grad():
                self.model.W4.bias[0] = float("inf")
        return out

    monkeypatch.setattr(training.VisionTrainer, "step", step)
    with pytest.raises(NumericalError, match=r"weights became non-finite \(W4.bias\) at update 4"):
        train_vision(ds, cfg, tmp_path / "run")
    assert latest_checkpoint(tmp_path / "run").name == "step-00000002"


def test_a_grid_run_is_not_resumed_as_an_image_run(tmp_path, tiny_run):
    import shutil

    from apclab.checkpoint import CheckpointError

    ds = synthetic(tmp_path / "tiny.frames", episodes=16)
    shutil.copytree(tiny_run.run, tmp_path / "run")
    cfg = json.loads((latest_checkpoint(tmp_path / "run") / "state.json").read_text())["config"]
    from apclab.config import from_dict

    with pytest.raises(CheckpointError, match="a run of the gridworld model .* not of the image model"):
        train_vision(ds, from_dict(cfg), tmp_path / "run", resume=True)


def test_config_keys_the_image_model_never_reads_are_refused(tmp_path, capsys):
    from apclab.cli import main

    synthetic(tmp_path / "tiny.frames", episodes=16)
    for key in ("model.n_basis=16", "train.batch_size=8", "model.variant=rnn"):
        assert main(["train", "--data", str(tmp_path / "tiny.frames"), "--preset", "debug", "--set", key,
                     "--out", str(tmp_path / "run")]) == 2
        err = capsys.readouterr().err
        assert err == (f"apclab: error: --set: {key.split('=')[0]} does not apply to the image model (frames "
                       f"dataset), which never reads it; leave it out\n")
    assert not (tmp_path / "run").exists()


def test_frame_sse_is_autograds_square_bit_for_bit():
    torch.manual_seed(0)
    logits = torch.randn(6, 4, 16, 16).contiguous(memory_format=torch.channels_last)  # as the decoder's output
    frames = torch.rand(2, 4, 4, 16, 16)
    results = []
    for sse in (frame_sse, lambda p, t: ((p - t) ** 2).sum((-3, -2, -1))):
        z = logits.clone().requires_grad_(True)
        t = frames.clone().requires_grad_(True)
        value = sse(torch.sigmoid(z).view(2, 3, 4, 16, 16), t[:, 1:])  # the targets a slice, as x[:, 1:]
        (value * torch.arange(1.0, 4.0)).sum().backward()  # a different weight on each frame
        results.append((value.detach(), z.grad, t.grad))
    for ours, autograds in zip(*results, strict=True):
        assert torch.equal(ours, autograds)
    assert torch.autograd.gradcheck(frame_sse, (torch.rand(2, 4, 3, 3, dtype=torch.float64, requires_grad=True),
                                                torch.rand(2, 4, 3, 3, dtype=torch.float64, requires_grad=True)))


def test_raw_features_are_the_first_frame_at_low_res_and_a_histogram_of_every_frames_colours(tmp_path):
    ds = synthetic(tmp_path / "f.frames", episodes=6, tau=3, size=16)
    cfg = replace(DEBUG, vision=replace(DEBUG.vision, low_res=4))
    idx = np.array([0, 3, 5])
    got = raw_features(ds, idx, cfg)
    x, _, _ = load_batch(ds, idx, cfg, torch.device("cpu"))
    assert got["first_frame"].shape == (3, 3 * 4 * 4) and got["colours"].shape == (3, 512)
    np.testing.assert_allclose(got["first_frame"], low_res(x[:, 0, :3], 4).flatten(1).numpy(), rtol=0, atol=0)
    np.testing.assert_allclose(got["colours"].sum(1), 1.0, rtol=1e-6)
    # every frame is one colour: a frame's 256 pixels put 1/4 of the episode's mass (4 frames) in its one bin
    for row, frames in zip(got["colours"], x[:, :, :3, 0, 0].numpy(), strict=True):
        want = np.zeros(512)
        for r, g, b in np.minimum((frames * 8).astype(int), 7):
            want[(r * 8 + g) * 8 + b] += 0.25
        np.testing.assert_allclose(row, want, rtol=1e-6, atol=0)


def test_spectral_ari_follows_chains_where_kmeans_cuts_across():
    """Two concentric rings: KMeans splits them down the middle (ARI near 0), spectral clustering of the 10-NN
    graph recovers them exactly; and it is NaN where there is nothing to cluster, as `cluster_scores` is."""
    from apclab.analysis import cluster_scores, spectral_ari

    rng = np.random.default_rng(0)
    angle, ring = rng.uniform(0, 2 * np.pi, 300), np.arange(300) % 2
    radius = np.where(ring == 0, 1.0, 3.0) + rng.normal(0, 0.05, 300)
    x = np.stack([radius * np.cos(angle), radius * np.sin(angle)], 1)
    assert cluster_scores(x, ring)["ari"] < 0.1
    assert spectral_ari(x, ring) == 1.0
    assert math.isnan(spectral_ari(x[:5], np.zeros(5)))


@pytest.mark.parametrize("alike", [False, True])
def test_raw_baselines_tell_rooms_of_two_hues_apart_and_not_rooms_of_one(tmp_path, alike):
    """The trivial baselines beside s2's room scores: rooms of two hues are told apart from raw frames alone
    (kNN 1 on both, KMeans on the first frames ARI 1); two rooms of one hue, whose frames differ only by a
    brightness that does not depend on the room, are not (ARI near 0, kNN near chance). (These frames are one
    colour each, so two histograms of one hue at other brightnesses share no bin: KMeans cannot group them,
    and the colours' ARI is not asserted for two hues.)"""
    hues = ((1.0, 0.2, 0.2), (1.0, 0.2, 0.2)) if alike else ((1.0, 0.2, 0.2), (0.2, 0.3, 1.0))
    train = synthetic(tmp_path / "train.frames", episodes=40, hues=hues)
    held = synthetic(tmp_path / "held.frames", episodes=40, seed=1, hues=hues)
    got = raw_baselines(train, held, np.arange(40), np.arange(40), DEBUG)
    assert set(got) == {"room_accuracy_raw_first_frame", "ari_raw_first_frame", "room_accuracy_raw_colours",
                        "ari_raw_colours", "ari_raw_colours_spectral"}
    assert -1.0 <= got["ari_raw_colours_spectral"] <= 1.0
    if alike:
        assert got["ari_raw_colours"] < 0.2 and got["ari_raw_first_frame"] < 0.2
        assert got["ari_raw_colours_spectral"] < 0.2
        assert got["room_accuracy_raw_colours"] < 0.75 and got["room_accuracy_raw_first_frame"] < 0.75
    else:
        assert got["room_accuracy_raw_first_frame"] == got["room_accuracy_raw_colours"] == 1.0
        assert got["ari_raw_first_frame"] == 1.0


def test_vicreg_by_hand_and_against_its_reference_form():
    """`vicreg` is 0 on two equal views whose dimensions spread (std >= 1) and are uncorrelated (a 2x2
    Hadamard pattern); 25 x (1 - sqrt(eps)) on views collapsed to a point; and on random views the reference
    implementation's three terms written with torch.cov and mse_loss."""
    from apclab.vision.training import vicreg

    z = 2.0 * torch.tensor([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]])
    assert float(vicreg(z, z)) == 0.0
    zeros = torch.zeros(8, 3)
    assert float(vicreg(zeros, zeros)) == pytest.approx(25 * (1 - 1e-2), rel=1e-6)
    torch.manual_seed(0)
    a, b = 0.3 * torch.randn(16, 5), 0.3 * torch.randn(16, 5) + 0.1

    def ref_terms(z):
        c = torch.cov(z.T)
        return torch.relu(1 - torch.sqrt(z.var(0) + 1e-4)).mean(), (c - torch.diag(c.diagonal())).pow(2).sum() / 5

    (va, ca), (vb, cb) = ref_terms(a), ref_terms(b)
    want = 25 * torch.nn.functional.mse_loss(a, b) + 25 * (va + vb) / 2 + ca + cb
    torch.testing.assert_close(vicreg(a, b), want, rtol=1e-5, atol=1e-6)


def test_the_vicreg_term_reads_the_two_halves_and_training_on_it_spreads_s2():
    """With vision.vicreg_weight v the loss holds v x VICReg on the s2 of frames 0..T/2-1 and of the rest (none
    without it, and the other terms are the same numbers); descending it spreads s2 over the batch (the
    variance hinge falls); a negative weight is refused by name."""
    from apclab.vision.training import vicreg

    torch.manual_seed(0)
    x, a = torch.rand(8, 6, 4, 16, 16), torch.randint(0, 3, (8, 5))
    off = parse_set(["vision.vicreg_weight=0"], DEBUG)
    torch.manual_seed(0)
    plain = losses(VisionAPC(off, 16, 3), off, x, a)
    assert "vicreg" not in plain
    cfg = parse_set(["vision.vicreg_weight=0.5"], DEBUG)
    torch.manual_seed(0)
    m = VisionAPC(cfg, 16, 3)
    terms = losses(m, cfg, x, a)
    torch.testing.assert_close(terms["pred"], plain["pred"], rtol=1e-6, atol=1e-4)
    with torch.no_grad():
        want = 0.5 * vicreg(m.infer_s2(x[:, :3]), m.infer_s2(x[:, 3:]))
    torch.testing.assert_close(terms["vicreg"], want, rtol=1e-5, atol=1e-6)
    assert torch.allclose(terms["loss"], terms["pred"] + terms["prior"] + terms["vicreg"])
    before, spread_before = float(terms["vicreg"].detach()), float(m.infer_s2(x).detach().std(0).mean())
    descended = _descended(cfg, x, a, steps=80)
    with torch.no_grad():
        after, spread_after = float(losses(descended, cfg, x, a)["vicreg"]), float(descended.infer_s2(x).std(0).mean())
    assert after < 0.5 * before and spread_after > 2 * spread_before, (before, after, spread_before, spread_after)
    with pytest.raises(Exception, match=r"vision.vicreg_weight: must be >= 0, got -1"):
        parse_set(["vision.vicreg_weight=-1"], DEBUG)
    with pytest.raises(Exception, match=r"vision.vicreg_weight: .* vision.batch_size must be >= 2, got 1"):
        parse_set(["vision.batch_size=1"], DEBUG)
    assert parse_set(["vision.batch_size=1", "vision.vicreg_weight=0"], DEBUG).vision.batch_size == 1


def test_soft_kmeans_by_hand():
    """`soft_kmeans` lies between k-means' distortion and that + T log K, tends to it as T -> 0, is T log K for
    a point on one of K centres far apart, and its gradient draws a point towards its nearest centre."""
    from apclab.vision.training import soft_kmeans

    centres = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    on = soft_kmeans(centres.clone(), centres, 1.0)
    torch.testing.assert_close(on, torch.full((3,), math.log(3)), rtol=1e-6, atol=1e-6)
    torch.manual_seed(0)
    z = 6 * torch.rand(32, 2)
    hard = (z[:, None] - centres[None]).square().sum(-1).min(1).values
    for t in (4.0, 1.0, 0.01):
        got = soft_kmeans(z, centres, t)
        assert bool((got >= hard - 1e-5).all() and (got <= hard + t * math.log(3) + 1e-5).all()), t
    torch.testing.assert_close(soft_kmeans(z, centres, 1e-3), hard, rtol=0, atol=1e-2)
    point = torch.tensor([[2.0, 1.0]], requires_grad=True)
    soft_kmeans(point, centres, 1.0).sum().backward()
    assert point.grad[0, 0] > 0 and point.grad[0, 1] > 0  # descending it moves the point towards (0, 0)


def test_the_cluster_term_draws_walks_to_one_centre_per_room(tmp_path):
    """With vision.cluster_weight c the loss holds c x `soft_kmeans` of the whole walk's s2 to the model's
    centres (none without it; the other terms the same numbers); the trainer gives one centre per room of the
    dataset unless vision.clusters says otherwise, and the run's config records it; descending the term on a
    batch lowers it; bad values are refused by name."""
    from apclab.vision.training import VisionTrainer, soft_kmeans

    torch.manual_seed(0)
    x, a = torch.rand(8, 6, 4, 16, 16), torch.randint(0, 3, (8, 5))
    cfg = parse_set(["vision.cluster_weight=0.5", "vision.clusters=3"], DEBUG)
    torch.manual_seed(0)
    plain = losses(VisionAPC(DEBUG, 16, 3), DEBUG, x, a)
    torch.manual_seed(0)
    m = VisionAPC(cfg, 16, 3)
    assert m.centres.shape == (3, DEBUG.model.d) and not hasattr(VisionAPC(DEBUG, 16, 3), "centres")
    terms = losses(m, cfg, x, a)
    assert "cluster" not in plain
    for k in ("pred", "prior", "vicreg"):
        torch.testing.assert_close(terms[k], plain[k], rtol=1e-6, atol=1e-4)
    with torch.no_grad():
        want = 0.5 * soft_kmeans(m.infer_s2(x), m.centres, 1.0).mean()
    torch.testing.assert_close(terms["cluster"], want, rtol=1e-5, atol=1e-6)
    assert torch.allclose(terms["loss"], terms["pred"] + terms["prior"] + terms["vicreg"] + terms["cluster"])
    alone = parse_set(["vision.vicreg_weight=0"], cfg)  # VICReg's spread would push s2 away from every centre
    descended = _descended(alone, x, a, steps=60)
    with torch.no_grad():
        before, after = (float(losses(n, alone, x, a)["cluster"]) for n in (m, descended))
    assert after < 0.5 * before, (before, after)
    ds = synthetic(tmp_path / "tiny.frames", episodes=16)  # two rooms
    by_rooms = VisionTrainer(ds, parse_set(["vision.cluster_weight=1"], DEBUG))
    assert by_rooms.cfg.vision.clusters == 2 and by_rooms.model.centres.shape[0] == 2
    assert by_rooms.run_state["config"]["vision"]["clusters"] == 2
    with pytest.raises(ValueError, match="vision.clusters must be resolved"):
        VisionAPC(parse_set(["vision.cluster_weight=1"], DEBUG), 16, 3)
    for bad, msg in (("vision.cluster_weight=-1", r"vision.cluster_weight: must be >= 0, got -1"),
                     ("vision.clusters=-2", r"vision.clusters: must be >= 0, got -2"),
                     ("vision.clusters=1", r"vision.clusters: one centre draws every s2 to one point"),
                     ("vision.cluster_temperature=0", r"vision.cluster_temperature: must be > 0, got 0")):
        with pytest.raises(Exception, match=msg):
            parse_set([bad], DEBUG)


def test_colour_neighbours_are_other_walks_that_saw_the_same_colours(tmp_path):
    """`colour_neighbours`: each walk's k nearest others by colour histogram, nearest first, never itself; in a
    world whose two rooms differ in hue the nearest is of the walk's own room; k must leave a walk someone to
    pick."""
    from apclab.vision.training import colour_neighbours

    ds = synthetic(tmp_path / "tiny.frames", episodes=24)
    nb = colour_neighbours(ds, DEBUG, 3)
    assert nb.shape == (24, 3) and nb.dtype == np.int64
    assert not (nb == np.arange(24)[:, None]).any()
    assert (ds.labels[nb[:, 0]] == ds.labels).all()  # (further ones may share only the frames gone dark)
    h = raw_features(ds, np.arange(24), DEBUG)["colours"]
    dist = np.linalg.norm(h[:, None] - h[None], axis=-1)
    assert (np.diff(np.take_along_axis(dist, nb, 1), axis=1) >= 0).all()  # nearest first
    assert np.allclose(np.take_along_axis(dist, nb[:, :1], 1)[:, 0], np.sort(dist + np.diag([np.inf] * 24), 1)[:, 0])
    with pytest.raises(Exception, match=r"vision.neighbours: 24 of a walk's 23 others in .*tiny.frames; use 1 to 23"):
        colour_neighbours(ds, DEBUG, 24)
    with pytest.raises(Exception, match=r"vision.neighbours: must be > 0, got 0"):
        parse_set(["vision.neighbours=0"], DEBUG)
    with pytest.raises(Exception, match=r"vision.neighbour_weight: must be >= 0, got -1"):
        parse_set(["vision.neighbour_weight=-1"], DEBUG)


def test_the_neighbour_term_is_vicreg_between_a_walk_and_its_colour_neighbour(tmp_path):
    """With vision.neighbour_weight n the loss holds n x VICReg between each walk's s2 and its neighbour's (none
    without a neighbour batch; the other terms the same numbers); minibatch k's neighbours are drawn from the
    table by (seed, k), so DataLoader workers and a resume give the uninterrupted run's weights bit for bit."""
    from apclab.vision.training import Minibatches, colour_neighbours, vicreg

    torch.manual_seed(0)
    x, a, near = torch.rand(8, 6, 4, 16, 16), torch.randint(0, 3, (8, 5)), torch.rand(8, 6, 4, 16, 16)
    cfg = parse_set(["vision.neighbour_weight=0.5"], DEBUG)
    torch.manual_seed(0)
    m = VisionAPC(cfg, 16, 3)
    plain, terms = losses(m, cfg, x, a), losses(m, cfg, x, a, near)
    assert "neighbour" not in plain
    for k in ("pred", "prior", "vicreg"):
        torch.testing.assert_close(terms[k], plain[k], rtol=1e-6, atol=1e-4)
    with torch.no_grad():
        want = 0.5 * vicreg(m.infer_s2(x), m.infer_s2(near))
    torch.testing.assert_close(terms["neighbour"], want, rtol=1e-5, atol=1e-6)
    assert torch.allclose(terms["loss"], plain["loss"] + terms["neighbour"])
    ds = synthetic(tmp_path / "tiny.frames", episodes=16)
    run = parse_set(["vision.epochs=3", "train.checkpoint_every=2", "vision.neighbour_weight=1",
                     "vision.neighbours=2"], DEBUG)  # 6 updates
    table = colour_neighbours(ds, run, 2)
    batches = Minibatches(ds, run, 8, table)
    xs, _, nears = batches[3]
    again = Minibatches(ds, run, 8, table)[3]
    assert torch.equal(nears, again[2]) and nears.shape == xs.shape
    full = train_vision(ds, run, tmp_path / "full")
    assert "train/neighbour" in (tmp_path / "full" / "metrics.jsonl").read_text()
    ahead = parse_set(["vision.loader_workers=2"], run)
    train_vision(ds, ahead, tmp_path / "cut", stop_after=3)
    resumed = train_vision(ds, ahead, tmp_path / "cut", resume=True)
    for (k, p), q in zip(full.model.state_dict().items(), resumed.model.state_dict().values(), strict=True):
        assert torch.equal(p, q), k


def test_the_vicreg_expander_is_what_the_term_reads():
    """With vision.vicreg_expander w the term is VICReg on the expander's (B, w) outputs of the two halves' s2
    (its parameters trained with the rest, s2 itself unchanged); a negative width is refused by name."""
    from apclab.vision.training import vicreg

    torch.manual_seed(0)
    x, a = torch.rand(8, 6, 4, 16, 16), torch.randint(0, 3, (8, 5))
    cfg = parse_set(["vision.vicreg_weight=0.5", "vision.vicreg_expander=24"], DEBUG)
    torch.manual_seed(0)
    m = VisionAPC(cfg, 16, 3)
    assert m.expander[-1].out_features == 24 and not hasattr(VisionAPC(DEBUG, 16, 3), "expander")
    terms = losses(m, cfg, x, a)
    with torch.no_grad():
        first, second = m.expander(m.infer_s2(x[:, :3])), m.expander(m.infer_s2(x[:, 3:]))
        on_s2 = vicreg(m.infer_s2(x[:, :3]), m.infer_s2(x[:, 3:]))
    assert first.shape == (8, 24)
    torch.testing.assert_close(terms["vicreg"], 0.5 * vicreg(first, second), rtol=1e-5, atol=1e-6)
    assert not torch.isclose(terms["vicreg"], 0.5 * on_s2)
    terms["loss"].backward()
    assert m.expander[0].weight.grad.abs().sum() > 0
    with pytest.raises(Exception, match=r"vision.vicreg_expander: must be >= 0, got -1"):
        parse_set(["vision.vicreg_expander=-1"], DEBUG)
    with pytest.raises(Exception, match=r"vision.vicreg_expander: .* vision.vicreg_weight must be > 0, got 0"):
        parse_set(["vision.vicreg_expander=8", "vision.vicreg_weight=0"], DEBUG)


def test_heading_spans_unwrap_the_turns(tmp_path):
    """`heading_spans`: the degrees between an episode's extreme headings, a turn through 0 (and through 2 pi)
    counted as the small turn it is."""
    from apclab.vision.evaluation import heading_spans

    pose = np.zeros((3, 5, 3))
    pose[0, :, 2] = np.radians([0, 15, 30, 15, 0])  # looked 30 degrees across
    pose[1, :, 2] = np.radians([350, 5, 20, 5, 350]) % (2 * np.pi)  # across 0: 30, not 340
    pose[2, :, 2] = np.radians([90, 90, 90, 90, 90])  # never turned
    ds = synthetic(tmp_path / "f", episodes=3, tau=4, pose=pose)
    np.testing.assert_allclose(heading_spans(ds, np.arange(3)), [30.0, 30.0, 0.0], atol=1e-4)
    np.testing.assert_allclose(heading_spans(ds, np.array([2, 0])), [0.0, 30.0], atol=1e-4)

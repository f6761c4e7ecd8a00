"""Metrics of a trained image model on held-out episodes: s2 by room, next-frame PSNR against copying the last frame,
open-loop rollouts, and amortized inference of s2 against inference by prediction errors (eq. 1-2) on the same model.

Two next-frame numbers, kept apart. `psnr_causal`: x_{t+1} predicted with s2_t inferred from frames 0..t, so no
frame enters what predicts it. `psnr_in_sample`: one s2 from all T+1 frames of the episode predicts every frame,
the targets among them: what s2 can encode of frames it has seen, not a forecast. The rollouts (`rollout_psnr`,
keyed by k) imagine x_{t+k} from frame t, s2_t and the k actions taken, on the model's own predictions.

Beside s2's room scores, two trivial baselines that no model is in (`*_raw_first_frame`, `*_raw_colours`): the
same kNN and KMeans on the episode's first frame as the amortized encoder sees it (RGB at `vision.low_res`), and
on the histogram of the colours of all its frames (`raw_features`). A reader sees how much of a room score the
frames' colours alone give.

PSNR is `10 log10(1 / MSE)` with the MSE pooled over every predicted frame and pixel of the episodes (frames in
[0, 1]); pooling keeps it finite when a frame does not change (the agent walking into a wall). SSIM is the mean
over frames of the usual 11x11 Gaussian-window SSIM (sigma 1.5) of the RGB channels.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from apclab.analysis import cluster_scores, knn_accuracy, spectral_ari
from apclab.config import Config
from apclab.errors import ApclabError
from apclab.vision.frames import FramesDataset
from apclab.vision.model import VisionAPC, raw_features_of
from apclab.vision.training import frame_sse, grain_error, load_batch, raw_features

CHUNK = 32  # episodes evaluated at once: bounds memory


def infer_s2_by_errors(model: VisionAPC, cfg: Config, x: torch.Tensor, a: torch.Tensor, steps: int | None = None,
                       init: torch.Tensor | None = None):
    """Eq. 1-2 on the image model: s2 from 0 (or from `init`, e.g. the amortized encoder's guess, which the
    steps then refine), `steps` Adam steps at rate eta on each episode's next-frame error (per frame summed
    over pixels, averaged over the transitions) + lam ||s2||^2, the model frozen.
    x (B, T+1, 4, S, S), a (B, T) -> s2 (B, d).

    The batch loss is the sum of the episodes' losses, Adam is elementwise and the model runs in eval mode, so
    each episode's s2 follows the path it would follow alone."""
    steps = cfg.vision.pe_steps if steps is None else steps
    was_training = model.training
    model.eval()  # BatchNorm's running statistics: each episode's s2 independent of the others in the batch
    with torch.no_grad():
        s = model.encode(x)
        u = model.lower_inputs(s[:, :-1], a)  # does not depend on s2: computed once
    s2 = (torch.zeros(x.shape[0], model.d, device=x.device) if init is None else init.detach().clone()
          ).requires_grad_(True)
    ic = cfg.inference
    opt = torch.optim.Adam([s2], lr=ic.eta, betas=(ic.adam_beta1, ic.adam_beta2), eps=ic.adam_eps)
    for p in model.parameters():
        p.requires_grad_(False)
    try:
        for _ in range(steps):
            with torch.enable_grad():
                e = model.top_down(s2)
                s_hat = model.unroll(e, u)[0]
                err = frame_sse(model.decode(s_hat, e), x[:, 1:])  # eq. 1 over the episode's transitions
                if cfg.vision.grain_weight:
                    err = err + grain_error(model, cfg, s_hat, e, x[:, 1:])
                err = err.mean(1)  # (B,)
                loss = (err + ic.lam * (s2**2).sum(-1)).sum()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    finally:
        for p in model.parameters():
            p.requires_grad_(True)
        model.train(was_training)
    return s2.detach()


def psnr(mse: float) -> float:
    return float("inf") if mse <= 0 else 10.0 * math.log10(1.0 / mse)


SSIM_C1, SSIM_C2 = 0.01**2, 0.03**2  # Wang et al.'s constants for values in [0, 1]


def _gaussian_band(size: int, window: int, sigma: float, like: torch.Tensor) -> torch.Tensor:
    """(size, size - window + 1): column j holds the normalized Gaussian window over pixels j..j+window-1, so
    that z @ band blurs the rows of z (no padding) and band.T @ z its columns."""
    offsets = torch.arange(window, dtype=like.dtype, device=like.device) - window // 2
    g = torch.exp(-(offsets**2) / (2 * sigma**2))
    g = g / g.sum()
    n = size - window + 1
    band = like.new_zeros(size, n)
    rows = torch.arange(window, device=like.device)[:, None] + torch.arange(n, device=like.device)
    band[rows, torch.arange(n, device=like.device).expand(window, n)] = g[:, None].expand(window, n)
    return band


def _blur(z: torch.Tensor, bands: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """The Gaussian-windowed mean of z (..., H, W) at every window position, (..., W', H'), as two products with
    banded matrices (the window is separable), bands = (W's, H's): transposed, which SSIM's mean over positions
    does not see."""
    across, down = bands
    return (z @ across).transpose(-1, -2) @ down


def _gaussian_bands(like: torch.Tensor, window: int, sigma: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The banded matrices of `_blur` for frames shaped like `like` (..., H, W): across (W), then down (H)."""
    return (_gaussian_band(like.shape[-1], window, sigma, like), _gaussian_band(like.shape[-2], window, sigma, like))


def _ssim_from(mu_p, mu_q, pp, qq, pq) -> torch.Tensor:
    """SSIM's mean over positions and channels from the windowed means mu, mean squares pp, qq and mean
    product pq of two images: (..., C, S', S') -> (...)."""
    var_p, var_q, cov = pp - mu_p**2, qq - mu_q**2, pq - mu_p * mu_q
    numerator = (2 * mu_p * mu_q + SSIM_C1) * (2 * cov + SSIM_C2)
    m = numerator / ((mu_p**2 + mu_q**2 + SSIM_C1) * (var_p + var_q + SSIM_C2))
    return m.mean((-3, -2, -1))


def ssim(pred: torch.Tensor, true: torch.Tensor, window: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """SSIM of each RGB frame (Wang et al. 2004; Gaussian window, no padding): (..., 4, S, S) -> (...)."""
    p, q = pred[..., :3, :, :], true[..., :3, :, :]
    bands = _gaussian_bands(p, window, sigma)
    return _ssim_from(_blur(p, bands), _blur(q, bands), _blur(p * p, bands), _blur(q * q, bands), _blur(p * q, bands))


class _Windowed:
    """SSIM against the frames of a batch x (B, F, 4, S, S), each frame's windowed mean and mean square (RGB)
    computed once for every pair it enters: a rollout's x_{t+k} against frame t+k, copying frame t against it."""

    def __init__(self, x: torch.Tensor, window: int = 11, sigma: float = 1.5):
        self.rgb = x[:, :, :3]
        self.bands = _gaussian_bands(x, window, sigma)
        self.mu, self.sq = _blur(self.rgb, self.bands), _blur(self.rgb * self.rgb, self.bands)

    def of(self, pred: torch.Tensor, frames: slice) -> torch.Tensor:
        """SSIM of pred (B, n, 4, S, S) against x[:, frames]: (B, n)."""
        p, q = pred[:, :, :3], self.rgb[:, frames]
        return _ssim_from(_blur(p, self.bands), self.mu[:, frames], _blur(p * p, self.bands), self.sq[:, frames],
                          _blur(p * q, self.bands))

    def between(self, first: slice, second: slice) -> torch.Tensor:
        """SSIM of x[:, first] against x[:, second] (as many frames each): (B, n)."""
        p, q = self.rgb[:, first], self.rgb[:, second]
        return _ssim_from(self.mu[:, first], self.mu[:, second], self.sq[:, first], self.sq[:, second],
                          _blur(p * q, self.bands))


class _Pool:
    """Sums of squared errors and counts, RGB and depth apart, and the sum of the frames' RGB SSIM."""

    def __init__(self):
        self.sq = {"rgb": 0.0, "depth": 0.0}
        self.n = {"rgb": 0, "depth": 0}
        self.ssim, self.frames = 0.0, 0

    def add(self, pred: torch.Tensor, true: torch.Tensor, frames_ssim: torch.Tensor | None = None) -> None:
        """Pool the squared errors of pred against true (..., 4, S, S), and the frames' SSIM (...) if given."""
        err = (pred - true) ** 2
        self.sq["rgb"] += float(err[..., :3, :, :].sum())
        self.n["rgb"] += err[..., :3, :, :].numel()
        self.sq["depth"] += float(err[..., 3, :, :].sum())
        self.n["depth"] += err[..., 3, :, :].numel()
        if frames_ssim is not None:
            self.ssim += float(frames_ssim.sum())
            self.frames += frames_ssim.numel()

    def psnr(self, part: str) -> float:
        return psnr(self.sq[part] / max(self.n[part], 1))

    def mean_ssim(self) -> float:
        return self.ssim / max(self.frames, 1)


def dims_for(s2: np.ndarray, share: float = 0.95) -> int:
    """How many principal components hold `share` of the variance of s2 (N, d): the dimensions s2 uses."""
    var = np.linalg.svd(s2 - s2.mean(0), compute_uv=False) ** 2
    if var.sum() <= 0:
        return 0
    return int(np.searchsorted(np.cumsum(var) / var.sum(), share) + 1)


@torch.no_grad()
def amortized_s2(model: VisionAPC, cfg: Config, ds: FramesDataset, idx: np.ndarray, device: str = "cpu"):
    """s2 of episodes idx from the amortized encoder, all the episode's frames: (len(idx), d)."""
    out = []
    for i in range(0, len(idx), CHUNK):
        x, _, _ = load_batch(ds, idx[i : i + CHUNK], cfg, torch.device(device))
        out.append(model.infer_s2(x).cpu())
    return torch.cat(out).numpy()


def pe_s2(model: VisionAPC, cfg: Config, ds: FramesDataset, idx: np.ndarray, device: str = "cpu",
          refine: bool = False):
    """s2 of episodes idx by prediction-error inference, from 0 or (`refine`) from the amortized guess:
    (len(idx), d)."""
    out = []
    for i in range(0, len(idx), CHUNK):
        x, a, _ = load_batch(ds, idx[i : i + CHUNK], cfg, torch.device(device))
        init = model.infer_s2(x).detach() if refine else None
        out.append(infer_s2_by_errors(model, cfg, x, a, init=init).cpu())
    return torch.cat(out).numpy()


def heading_spans(ds: FramesDataset, idx: np.ndarray) -> np.ndarray:
    """Degrees between the two extreme headings of each episode idx of ds (unwrapped along the episode, so that a
    turn through 0 counts as the turn it is), (len(idx),): how far round the room its frames looked, to be read
    beside the camera's field of view (MiniWorld's 60 degrees, vertical, on square frames)."""
    h = np.unwrap(ds.read(idx, ("pose",))["pose"][..., 2].astype(np.float64), axis=1)
    return np.degrees(h.max(1) - h.min(1))


def room_scores(fit: dict[str, np.ndarray], got: dict[str, np.ndarray], ref_labels: np.ndarray, labels: np.ndarray,
                k: int) -> dict[str, dict[str, float]]:
    """s2's two room scores for each description `name` of the episodes: `room_accuracy` (the k-NN fit on
    fit[name], the reference episodes', scored on got[name]) and `ari` (KMeans on got[name])."""
    return {name: {"room_accuracy": knn_accuracy(fit[name], ref_labels, z, labels, k),
                   "ari": cluster_scores(z, labels)["ari"]} for name, z in got.items()}


def raw_baselines(train_ds: FramesDataset, ds: FramesDataset, idx: np.ndarray, ref: np.ndarray, cfg: Config,
                  got: dict[str, np.ndarray] | None = None) -> dict[str, float]:
    """`room_accuracy_raw_*` (the same kNN as s2's, fit on the reference episodes ref of train_ds) and
    `ari_raw_*` (the same KMeans) of `raw_features` on episodes idx of ds (`got`: those features, if already
    made); and `ari_raw_colours_spectral`, spectral clustering of the colour histograms' 10-NN graph
    (`analysis.spectral_ari`), the strongest of these references where a room's walks form a chain of look-alike
    views rather than one round cluster."""
    got = raw_features(ds, idx, cfg) if got is None else got
    scores = room_scores(raw_features(train_ds, ref, cfg), got, train_ds.labels[ref], ds.labels[idx],
                         cfg.eval.knn_k)
    out = {f"{score}_raw_{name}": v for name, row in scores.items() for score, v in row.items()}
    out["ari_raw_colours_spectral"] = spectral_ari(got["colours"], ds.labels[idx])
    return out


@torch.no_grad()
def predict_frames(model: VisionAPC, s2: torch.Tensor, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """x_hat_{t+1} for every transition, teacher-forced, under s2 (B, d) or s2_t (B, T, d): (B, T, 4, S, S)."""
    return model.predict_frames(s2, x, a)


def _add_forecasts(model: VisionAPC, x: torch.Tensor, a: torch.Tensor, z: torch.Tensor, ks: tuple[int, ...],
                   pools: dict, rolled: dict, copied: dict) -> None:
    """Pool one chunk's causal next-frame predictions, copying the last frame, predictions with another room's
    s2 (causal and in-sample) and the open-loop rollouts of every k against copying frame t."""
    with torch.no_grad():
        causal, z_t = model.predict_frames_causal(x, a)
        imagined = model.imagine(x, a, ks)
    pools["causal"].add(causal, x[:, 1:])
    pools["copy"].add(x[:, :-1], x[:, 1:])
    windowed = _Windowed(x)
    for k in ks:  # x_{t+k} imagined from frame t, t = 0..T-k, against frame t copied
        later, earlier = slice(k, None), slice(0, x.shape[1] - k)
        rolled[k].add(imagined[k], x[:, later], windowed.of(imagined[k], later))
        copied[k].add(x[:, earlier], x[:, later], windowed.between(earlier, later))
    if len(z) > 1:  # s2 of the next episode, which starts in another room (episode i starts in i % rooms)
        pools["causal_other"].add(predict_frames(model, z_t.roll(-1, 0), x, a), x[:, 1:])
        pools["in_sample_other"].add(predict_frames(model, z.roll(-1, 0), x, a), x[:, 1:])


def evaluate_vision(model: VisionAPC, cfg: Config, train_ds: FramesDataset, ds: FramesDataset, *,
                    episodes: int | None = None, reference: int | None = None, prediction_errors: bool = True,
                    forecasts: bool = True, device: str = "cpu", s2_out: dict | None = None) -> dict:
    """The metrics of docs/experiments/home-clusters.md on the first `episodes` episodes of `ds`, with the kNN
    room classifier fit on the first `reference` episodes of `train_ds`. `s2_out`, if given, receives the
    held-out episodes' s2 (`amortized`; with `prediction_errors`, `pe` from 0 and `pe_refined` from the
    amortized guess). Without `forecasts`, only the scores of s2 and `psnr_in_sample` (and the `*_pe*` ones):
    none of the causal predictions, copying, another room's s2, rollouts or the raw-frame baselines."""
    if ds.size != model.size or ds.n_actions != model.n_actions:
        raise ApclabError(f"{ds.path}: frames of {ds.size}x{ds.size} and {ds.n_actions} actions; the model was "
                          f"trained on {model.size}x{model.size} and {model.n_actions}")
    if ds.label_names != train_ds.label_names:
        raise ApclabError(f"{ds.path}: rooms {ds.label_names}, the model was trained on {train_ds.label_names}")
    n = ds.n_episodes if episodes is None else min(episodes, ds.n_episodes)
    r = min(cfg.eval.reference_episodes if reference is None else reference, train_ds.n_episodes)
    idx, ref = np.arange(n), np.arange(r)
    labels, ref_labels = ds.labels[idx], train_ds.labels[ref]
    ks = tuple(range(1, ds.tau + 1))  # every rollout length the episodes hold
    dev = torch.device(device)
    model.eval()
    s2 = amortized_s2(model, cfg, ds, idx, device)
    pools = {k: _Pool() for k in ("causal", "in_sample", "copy", "causal_other", "in_sample_other", "pe",
                                  "pe_refined")}
    rolled = {k: _Pool() for k in ks}
    copied = {k: _Pool() for k in ks}
    s2_pe, s2_refined, raw, left = [], [], [], 0
    for i in range(0, n, CHUNK):
        x, a, rooms = load_batch(ds, idx[i : i + CHUNK], cfg, dev)
        left += int((rooms != rooms[:, :1]).any(1).sum())
        if forecasts:  # the raw-frame baselines' features, from the frames read here
            raw.append(raw_features_of(x, cfg.vision.low_res))
        z = torch.as_tensor(s2[i : i + CHUNK], device=dev)
        pools["in_sample"].add(predict_frames(model, z, x, a), x[:, 1:])
        if forecasts:
            _add_forecasts(model, x, a, z, ks, pools, rolled, copied)
        if prediction_errors:
            zp = infer_s2_by_errors(model, cfg, x, a)
            s2_pe.append(zp.cpu().numpy())
            pools["pe"].add(predict_frames(model, zp, x, a), x[:, 1:])
            zr = infer_s2_by_errors(model, cfg, x, a, init=z)
            s2_refined.append(zr.cpu().numpy())
            pools["pe_refined"].add(predict_frames(model, zr, x, a), x[:, 1:])
    ref_s2 = amortized_s2(model, cfg, train_ds, ref, device)
    k_nn = cfg.eval.knn_k
    m: dict = {"n_episodes": n, "n_reference_episodes": r,
               "room_accuracy": knn_accuracy(ref_s2, ref_labels, s2, labels, k_nn), "s2_dims_95": dims_for(s2)}
    m.update(cluster_scores(s2, labels))
    if forecasts:
        m.update({"psnr_causal": pools["causal"].psnr("rgb"), "psnr_in_sample": pools["in_sample"].psnr("rgb"),
                  "psnr_copy_last_frame": pools["copy"].psnr("rgb"),
                  "psnr_causal_depth": pools["causal"].psnr("depth"),
                  "psnr_in_sample_depth": pools["in_sample"].psnr("depth"),
                  "psnr_copy_last_frame_depth": pools["copy"].psnr("depth"),
                  "psnr_causal_other_room_s2": pools["causal_other"].psnr("rgb"),
                  "psnr_in_sample_other_room_s2": pools["in_sample_other"].psnr("rgb"),
                  "rollout_psnr": {str(k): rolled[k].psnr("rgb") for k in ks},
                  "rollout_psnr_copy": {str(k): copied[k].psnr("rgb") for k in ks},
                  "rollout_ssim": {str(k): rolled[k].mean_ssim() for k in ks},
                  "rollout_ssim_copy": {str(k): copied[k].mean_ssim() for k in ks},
                  "rollout_psnr_depth": {str(k): rolled[k].psnr("depth") for k in ks},
                  "rollout_starts": {str(k): n * (ds.tau - k + 1) for k in ks}})
        m.update(raw_baselines(train_ds, ds, idx, ref, cfg,
                               got={name: torch.cat([r[name] for r in raw]).numpy() for name in raw[0]}))
    else:
        m["psnr_in_sample"] = pools["in_sample"].psnr("rgb")
    m["share_episodes_leaving_start_room"] = left / n
    spans = heading_spans(ds, idx)
    m["heading_span_deg_median"], m["heading_span_deg_p90"] = float(np.median(spans)), float(np.percentile(spans, 90))
    if s2_out is not None:
        s2_out["amortized"] = s2
    if prediction_errors:
        for name, found in (("pe", s2_pe), ("pe_refined", s2_refined)):
            z = np.concatenate(found)
            if s2_out is not None:
                s2_out[name] = z
            ref_z = pe_s2(model, cfg, train_ds, ref, device, refine=name == "pe_refined")
            scores = cluster_scores(z, labels)
            m.update({f"room_accuracy_{name}": knn_accuracy(ref_z, ref_labels, z, labels, k_nn),
                      f"ari_{name}": scores["ari"], f"silhouette_{name}": scores["silhouette"],
                      f"psnr_in_sample_{name}": pools[name].psnr("rgb"), f"s2_dims_95_{name}": dims_for(z)})
    return m

"""The fast paths equal their reference paths: oneDNN products == torch.matmul, the analytic s2 gradient ==
autograd's, the fused Adam step == the written-out one, mixing the basis first == contracting s_t first;
and an episode's inferred s2 does not depend on the other episodes of its batch (bitwise)."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from apclab import collect, kernels, online_kernels
from apclab.config import preset
from apclab.envs.layouts import INFERENCE_ROOMS, load_rooms, select_rooms
from apclab.inference import S2Inference, infer
from apclab.models.apc import APC
from apclab.models.hypernet import Hypernet
from apclab.models.transition import BasisTransition
from apclab.training import to_tensors

onednn = pytest.mark.skipif(not kernels.HAVE_ONEDNN, reason="torch built without oneDNN")


def _data(episodes: int = 40, tau: int = 15):
    ds = collect.rooms(select_rooms(load_rooms(), INFERENCE_ROOMS, "t"), episodes, tau, seed=3)
    return ds, *to_tensors(ds)


def _model(name: str, obs_dim: int, **changes) -> tuple:
    cfg = preset(name)
    cfg = replace(cfg, model=replace(cfg.model, **changes))
    torch.manual_seed(0)
    return cfg, APC(cfg.model, obs_dim, 4)


def _close(a: torch.Tensor, b: torch.Tensor, rel: float) -> None:
    """|a - b| <= rel * max|b|: rounding of fp32 sums in another order."""
    a, b = a.detach(), b.detach()
    assert float((a - b).abs().max()) <= rel * float(b.abs().max()), float((a - b).abs().max())


@onednn
@pytest.mark.parametrize("rows", [1, 2, 16, 300])
@pytest.mark.parametrize("relu", [False, True])
def test_linear_equals_torch_linear(rows, relu):
    torch.manual_seed(1)
    x, w, b = torch.randn(rows, 256), torch.randn(64, 256), torch.randn(64)
    ref = torch.nn.functional.linear(x, w, b)
    _close(kernels.linear(x, w, b, relu), ref.relu() if relu else ref, 1e-6)
    g = torch.randn(rows, 64)
    _close(kernels.linear_t(g, w), g @ w, 1e-6)


@onednn
def test_linear_autograd_gradients_equal_nn_linear():
    torch.manual_seed(1)
    layer = torch.nn.Linear(32, 256)
    x = torch.randn(100, 32, requires_grad=True)
    g = torch.randn(100, 256)
    grads = []
    for matmul in ("auto", "torch"):
        y = kernels.linear_autograd(x, layer, True, matmul, "fp32")
        grads.append(torch.autograd.grad(y, (x, layer.weight, layer.bias), g))
    for fast, ref in zip(*grads, strict=True):
        _close(fast, ref, 1e-6)


@pytest.mark.parametrize("matmul", ["auto", "torch"])
def test_hypernet_input_grad_equals_autograd(matmul):
    torch.manual_seed(1)
    net = Hypernet(32, 32, 256, 4, matmul)
    s2 = torch.randn(64, 32, requires_grad=True)
    g = torch.randn(64, 32)
    (ref,) = torch.autograd.grad(net(s2), s2, g)
    out, hidden = net.forward_saving(s2.detach())
    _close(out, net(s2).detach(), 1e-6)
    _close(net.input_grad(hidden, g), ref, 1e-5)


@pytest.mark.parametrize("seen", [False, True])
def test_error_grad_equals_autograd(seen):
    torch.manual_seed(1)
    tr = BasisTransition(25, 4, 32)
    shape = (64, 5) if seen else (64,)
    u, target = torch.randn(*shape, 32, 25), torch.rand(*shape, 25)
    w = torch.randn(64, 32, requires_grad=True)
    pred = torch.relu(torch.einsum("bk,b...kn->b...n", w, u))
    err = ((pred - target) ** 2).sum(-1)
    (ref,) = torch.autograd.grad((err.mean(-1) if seen else err).sum(), w)
    _close(tr.error_grad(w.detach(), u, target), ref, 1e-6)


@pytest.mark.parametrize("matmul", ["auto", "torch"])
def test_mixing_the_basis_first_equals_contracting_s_first(matmul):
    torch.manual_seed(1)
    tr = BasisTransition(25, 4, 32, matmul)
    assert tr.mix_first(15) and not tr.mix_first(1)  # the cheaper order for these shapes
    s = torch.nn.functional.one_hot(torch.randint(0, 25, (40, 15)), 25).float() + 0.1 * torch.rand(40, 15, 25)
    a = torch.randint(0, 4, (40, 15))
    w = torch.randn(40, 32, requires_grad=True)
    g = torch.randn(40, 15, 25)
    mixed = tr.predict(w, s, a)
    contracted = tr.step(w, tr.lower_inputs(s, a))[0]
    _close(mixed, contracted, 1e-6)
    for fast, ref in zip(torch.autograd.grad(mixed, (w, tr.M), g), torch.autograd.grad(contracted, (w, tr.M), g),
                         strict=True):
        _close(fast, ref, 1e-5)


@pytest.mark.parametrize("variant,window", [("basis", "current"), ("basis", "seen"), ("rnn", "current")])
def test_analytic_gradient_and_fused_adam_give_autograd_s2(variant, window):
    # debug model: no s2 passes within rounding of a ReLU kink of H, so the paths agree along the whole walk
    ds, obs, act = _data()
    cfg, model = _model("debug", ds.obs_dim, variant=variant)
    inf = replace(cfg.inference, window=window, steps_per_transition=2)
    ref = infer(model, obs, act, replace(inf, gradient="autograd", fused_adam=False), trajectory=True)
    fast = infer(model, obs, act, inf, trajectory=True)
    torch.testing.assert_close(fast, ref, atol=1e-6, rtol=0)
    assert ref[:, -1].abs().max() > 0.05


@pytest.mark.parametrize("window", ["current", "seen"])
def test_analytic_gradient_equals_autograd_at_paper_size(window):
    # Along a walk, an s2 within rounding of a ReLU kink of the 4 x 256 hypernet can take the other side's
    # gradient, so paths are compared step by step: the gradient at the same s2, and the first step's s2.
    ds, obs, act = _data(episodes=64, tau=4)
    cfg, model = _model("paper", ds.obs_dim)
    inf = replace(cfg.inference, window=window)
    states = [S2Inference(model, replace(inf, gradient=g), 64) for g in ("analytic", "autograd")]
    for st in states:
        st.observe_batch(obs[:, 0], act[:, 0], obs[:, 1])
    torch.testing.assert_close(states[0].s2, states[1].s2, atol=1e-6, rtol=0)
    u = model.lower_inputs(obs[:, :3], act[:, :3]).detach()
    u, target = (u, obs[:, 1:4]) if window == "seen" else (u[:, 0], obs[:, 1])
    for st in states:
        st.s2 = torch.randn(64, 32, generator=torch.Generator().manual_seed(2)) * 0.3
        st._k = 5
    _close(states[0]._gradient(u, target, window == "seen"), states[1]._gradient(u, target, window == "seen"), 1e-5)


@onednn
@pytest.mark.parametrize("name", ["paper", "small"])
def test_an_episodes_s2_does_not_depend_on_its_batch(name):
    """Every product of inference rounds a row the same whatever the rows around it (oneDNN's, elementwise
    sums), so any sub-batch of 2 or more episodes gives bitwise the s2 of the whole batch."""
    ds, obs, act = _data(episodes=64)
    cfg, model = _model(name, ds.obs_dim)
    whole = infer(model, obs, act, cfg.inference, trajectory=True)
    for lo, hi in [(0, 2), (2, 9), (9, 40), (5, 7), (40, 64)]:
        assert torch.equal(infer(model, obs[lo:hi], act[lo:hi], cfg.inference, trajectory=True), whole[lo:hi])
    alone = infer(model, obs[3:4], act[3:4], cfg.inference, trajectory=True)  # one row: MKL, rounding apart
    torch.testing.assert_close(alone, whole[3:4], atol=1e-5, rtol=0)


@onednn
def test_bf16_products_are_within_bfloat16_rounding():
    torch.manual_seed(1)
    x, w, b = torch.randn(64, 256), torch.randn(256, 256) / 16, torch.randn(256)
    ref = torch.nn.functional.linear(x, w, b)
    got = kernels.linear(x, w, b, precision="bf16")
    assert got.dtype == torch.float32
    _close(got, ref, 2e-2)
    assert not torch.equal(got, ref)  # rounded to bfloat16: really the other path


@pytest.mark.parametrize("matmul", ["auto", "torch"])
def test_one_hot_inputs_are_gathered_to_the_products_values_bitwise(matmul):
    """A one-hot s_t picks one row of M[:, a_t]: without autograd `lower_inputs` gathers it, and gets exactly
    what the products give (the same rows run through them once a single value is off one-hot); actions
    outside 0..A-1 still contribute nothing."""
    ds, obs, act = _data(episodes=64, tau=6)
    torch.manual_seed(0)
    transition = BasisTransition(ds.obs_dim, 4, 8, matmul)
    with torch.no_grad():
        gathered = transition.lower_inputs(obs[:, :-1], act)
        almost = obs[:, :-1].clone()
        almost[0, 0, 0] += 1e-30  # no longer one-hot: the products for every row
        products = transition.lower_inputs(almost, act)
        assert torch.equal(gathered[1:], products[1:]) and torch.equal(gathered[0, 1:], products[0, 1:])
        bad = act.clone()
        bad[3, 2] = 7
        out = transition.lower_inputs(obs[:, :-1], bad)
        assert torch.equal(out[3, 2], torch.zeros_like(out[3, 2])) and torch.equal(out[4:], gathered[4:])
    assert torch.equal(transition.lower_inputs(obs[:, :-1], act).detach(), gathered)  # with autograd: products


def test_one_hot_rows_are_read_in_place_to_the_gathered_inputs_gradient():
    """Batched inference reads a one-hot s_t as the row of M it picks (`one_hot_rows`, `error_grad_rows`):
    the error term's gradient is the one on the gathered inputs to rounding; anything not one-hot, or an action
    outside 0..A-1, falls back to the inputs (None)."""
    ds, obs, act = _data(episodes=64, tau=6)
    torch.manual_seed(0)
    transition = BasisTransition(ds.obs_dim, 4, 8)
    s, a, target = obs[:, 0], act[:, 0], obs[:, 1]
    w = torch.randn(64, 8)
    with torch.no_grad():
        rows = transition.one_hot_rows(s, a)
        assert torch.equal(rows, a * ds.obs_dim + s.argmax(-1))
        u = transition.lower_inputs(s[:, None], a[:, None])[:, 0]
        torch.testing.assert_close(transition.error_grad_rows(w, rows, target), transition.error_grad(w, u, target),
                                   atol=1e-5, rtol=1e-5)
        for change in ("half", "two", "none", "nan"):
            bad = s.clone()
            bad[5] = {"half": 0.5 * s[5], "two": s[5] + s[5].roll(1), "none": 0 * s[5],
                      "nan": s[5] + float("nan")}[change]
            assert transition.one_hot_rows(bad, a) is None, change
        for action in (-1, 4):
            wrong = a.clone()
            wrong[7] = action
            assert transition.one_hot_rows(s, wrong) is None


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_the_error_kernel_is_the_one_loop_reference_to_the_bit(dtype):
    """`gathered_error_grads` (each cell's sum first, then the cells that are on, four a pass) adds the same
    products in the same order as one loop over the cells that skips those off: equal to the bit, with ties
    (w . u_j exactly 0, exactly the target) and every count of cells on (0 to n, not a multiple of four)."""
    rng = np.random.default_rng(0)
    a, n, k = 4, 25, 32
    cells = rng.standard_normal((a * n, n, k)).astype(dtype)
    cells[3] = 0  # a row whose every cell is off: w . u_j == 0
    cells[5, :, 1:] = 0
    cells[5, :, 0] = 1  # w . u_j == w_0 == 1 == the target where it is 1: a zero error on a cell that is on
    for episodes, t in ((1, 1), (7, 5), (64, 15)):
        w = rng.standard_normal((episodes, k)).astype(dtype)
        w[0, 0] = 1
        rows = rng.integers(0, a * n, (episodes, t))
        rows[0, 0], rows[-1, -1] = 5, 3
        target = (rng.random((episodes, t, n)) < 0.1).astype(dtype)
        fast, slow = np.empty_like(w), np.empty_like(w)
        online_kernels.gathered_error_grads(w, rows, cells, target, 0.5, fast)
        online_kernels.one_loop_error_grads(w, rows, cells, target, 0.5, slow)
        assert np.array_equal(fast, slow), (episodes, t)


@pytest.mark.parametrize("window,final_steps", [("seen", 0), ("current", 4)])
def test_rows_and_gathered_inputs_mix_within_an_episode(monkeypatch, window, final_steps):
    """Windows that keep the transitions seen keep one-hot ones as rows of M; a step that is not one-hot turns
    what was kept into gathered inputs, and the s2 path is the one without rows at all, to rounding."""
    ds, obs, act = _data(episodes=16, tau=8)
    cfg, model = _model("debug", ds.obs_dim)
    inf = replace(cfg.inference, window=window, final_steps=final_steps)
    almost = obs.clone()
    almost[:, 5, 0] += 1e-30  # step 5's s_t is not one-hot
    with_rows = infer(model, almost, act, inf, trajectory=True)
    assert torch.equal(with_rows[:, :6], infer(model, obs, act, inf, trajectory=True)[:, :6])
    monkeypatch.setattr(BasisTransition, "one_hot_rows", lambda self, s, a: None)
    torch.testing.assert_close(with_rows, infer(model, almost, act, inf, trajectory=True), atol=1e-5, rtol=0)

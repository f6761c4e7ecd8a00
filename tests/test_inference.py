"""Inference of s2 (eq. 1-2): batched equals one episode at a time, the online API equals both,
the model stays frozen, and Adam's first step has its closed form."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from apclab import collect, kernels
from apclab.config import preset
from apclab.envs.layouts import INFERENCE_ROOMS, load_rooms, select_rooms
from apclab.inference import OneAgentS2Inference, OnlineInference, S2Inference, infer
from apclab.models.apc import APC
from apclab.training import to_tensors


def _setup(variant: str, window: str = "current", steps: int = 1, episodes: int = 12, tau: int = 6):
    cfg = preset("debug")
    cfg = replace(cfg, model=replace(cfg.model, variant=variant),
                  inference=replace(cfg.inference, window=window, steps_per_transition=steps))
    ds = collect.rooms(select_rooms(load_rooms(), INFERENCE_ROOMS, "t"), episodes, tau, seed=3)
    torch.manual_seed(0)
    model = APC(cfg.model, ds.obs_dim, 4)
    return cfg, ds, model


@pytest.mark.parametrize("variant", ["basis", "rnn"])
@pytest.mark.parametrize("window,steps", [("current", 1), ("seen", 2)])
def test_batched_equals_one_episode_at_a_time(variant, window, steps):
    cfg, ds, model = _setup(variant, window, steps)
    obs, act = to_tensors(ds)
    batched = infer(model, obs, act, cfg.inference, trajectory=True)
    for i in range(ds.n_episodes):
        alone = infer(model, obs[i : i + 1], act[i : i + 1], cfg.inference, trajectory=True)
        assert torch.allclose(batched[i : i + 1], alone, atol=1e-6, rtol=0), i
    assert batched[:, -1].abs().max() > 0.05  # s2 moved away from its prior


@pytest.mark.parametrize("variant", ["basis", "rnn"])
def test_online_api_equals_batched(variant):
    cfg, ds, model = _setup(variant)
    obs, act = to_tensors(ds)
    batched = infer(model, obs, act, cfg.inference)
    online = OnlineInference(model, cfg.inference)
    for t in range(ds.tau):
        s2 = online.observe(ds.obs[0, t], int(ds.actions[0, t]), ds.obs[0, t + 1])
    np.testing.assert_allclose(s2, batched[0].numpy(), atol=1e-6)
    online.reset()
    assert np.all(online.s2 == 0)


@pytest.mark.parametrize("window,steps,dtype", [("current", 1, torch.float32), ("seen", 3, torch.float32),
                                                ("current", 2, torch.float64)])
def test_one_agent_path_equals_the_torch_one(window, steps, dtype):
    """One online agent of the basis variant runs on the compiled `OneAgentS2Inference`: every s2 along 20 walks
    (restarted each 6 steps) is `S2Inference`'s with a batch of one, to rounding."""
    cfg, ds, model = _setup("basis", window, steps, episodes=20)
    model = model.to(dtype)
    obs, act = to_tensors(ds)
    obs = obs.to(dtype)
    fast = OnlineInference(model, cfg.inference)
    assert isinstance(fast._state, OneAgentS2Inference)
    for e in range(ds.n_episodes):
        fast.reset()
        torch_path = S2Inference(model, cfg.inference)
        for t in range(ds.tau):
            got = fast.observe(ds.obs[e, t], int(ds.actions[e, t]), ds.obs[e, t + 1])
            want = torch_path.observe_batch(obs[e, t : t + 1], act[e, t : t + 1], obs[e, t + 1 : t + 2])[0]
            assert got.dtype == want.numpy().dtype
            np.testing.assert_allclose(got, want.numpy(), atol=2e-6 if dtype == torch.float32 else 1e-12, rtol=0)
    assert np.abs(got).max() > 0.05  # s2 moved away from its prior


def test_one_agent_path_reads_weights_changed_between_transitions():
    """A model updated in place (an optimizer step, load_state_dict) between two transitions is read as it is
    now: the compiled path keeps step with the torch one, which reads the parameters themselves."""
    cfg, ds, model = _setup("basis")
    fast, torch_path = OnlineInference(model, cfg.inference), S2Inference(model, cfg.inference)
    obs = torch.as_tensor(ds.obs[0], dtype=torch.float32)
    for t in range(ds.tau):
        got = fast.observe(ds.obs[0, t], int(ds.actions[0, t]), ds.obs[0, t + 1])
        want = torch_path.observe_batch(obs[t : t + 1], torch.as_tensor(ds.actions[0, t : t + 1]), obs[t + 1 : t + 2])
        np.testing.assert_allclose(got, want[0].numpy(), atol=2e-6, rtol=0)
        with torch.no_grad():
            model.hypernet.linears[t % 3].weight.mul_(-1.5)
            model.transition.M.add_(0.01)
    changed = OnlineInference(model, cfg.inference)
    assert not np.allclose(changed.observe(ds.obs[0, 0], int(ds.actions[0, 0]), ds.obs[0, 1]),
                           OnlineInference(_setup("basis")[2], cfg.inference).observe(
                               ds.obs[0, 0], int(ds.actions[0, 0]), ds.obs[0, 1]))


def test_one_agent_path_refuses_what_its_kernel_would_read_out_of_bounds():
    from apclab.errors import ApclabError

    cfg, ds, model = _setup("basis")
    online = OnlineInference(model, cfg.inference)
    s, s1 = ds.obs[0, 0], ds.obs[0, 1]
    with pytest.raises(ApclabError, match=r"^OnlineInference.observe: needs observations of 25 values and an "
                                          r"action in 0..3, got 25 and 25 values, action 4$"):
        online.observe(s, 4, s1)
    with pytest.raises(ApclabError, match=r"action -1$"):
        online.observe(s, -1, s1)
    with pytest.raises(ApclabError, match=r"got 26 and 25 values"):
        online.observe(np.append(s, 0), 1, s1)
    assert np.all(online.s2 == 0)  # nothing was inferred from the refused transitions


def test_inference_leaves_model_untouched():
    cfg, ds, model = _setup("basis")
    before = {k: v.clone() for k, v in model.state_dict().items()}
    infer(model, *to_tensors(ds), cfg.inference)
    for k, v in model.state_dict().items():
        assert torch.equal(before[k], v), k
    assert all(p.grad is None for p in model.parameters())


def test_first_adam_step_moves_each_coordinate_by_eta():
    # Adam's first step is -eta * g / (|g| + eps'): every coordinate with a non-zero gradient moves by eta.
    cfg, ds, model = _setup("basis")
    obs, act = to_tensors(ds)
    path = infer(model, obs[:, :2], act[:, :1], cfg.inference, trajectory=True)
    moved = path[:, 1].abs()
    big = moved > 1e-3
    assert big.float().mean() > 0.9
    torch.testing.assert_close(moved[big], torch.full_like(moved[big], cfg.inference.eta), atol=1e-5, rtol=0)


def test_prior_pulls_s2_to_zero_without_prediction_error():
    # A zero transition matrix predicts 0 whatever s2 is, so the error term has no gradient in s2 and
    # only lam ||s2||^2 acts: s2 stays exactly at its prior 0.
    cfg, ds, model = _setup("basis")
    with torch.no_grad():
        model.transition.M.zero_()
    s2 = infer(model, *to_tensors(ds), cfg.inference)
    assert torch.equal(s2, torch.zeros_like(s2))


@pytest.mark.parametrize("variant", ["basis", "rnn"])
def test_final_steps_settle_on_the_whole_walk(variant):
    """`final_steps` more Adam steps on every transition of the walk: batched still equals one episode at a
    time, the estimate before them is unchanged, and the whole walk's prediction error goes down."""
    cfg, ds, model = _setup(variant, "current", 1)
    obs, act = to_tensors(ds)
    settled_cfg = replace(cfg.inference, final_steps=30)
    path = infer(model, obs, act, settled_cfg, trajectory=True)
    assert path.shape[1] == ds.tau + 2
    assert torch.equal(path[:, :-1], infer(model, obs, act, cfg.inference, trajectory=True))
    for i in range(3):
        alone = infer(model, obs[i : i + 1], act[i : i + 1], settled_cfg)
        assert torch.allclose(path[i : i + 1, -1], alone, atol=1e-6, rtol=0)

    def walk_error(s2):
        with torch.no_grad():
            pred, _ = model.predict(s2, obs[:, :-1], act)
        return ((pred - obs[:, 1:]) ** 2).sum(-1).mean(-1)

    assert walk_error(path[:, -1]).mean() < walk_error(path[:, -2]).mean()


@pytest.mark.parametrize("variant", ["basis", "rnn"])
def test_online_for_many_agents_equals_each_alone_when_they_restart_at_different_steps(variant):
    """`OnlineInference(agents=N)`: N agents in one batch, some restarted (new episodes) while the others go on:
    each agent's s2 is the one it has alone, restarted at the same steps (per-row Adam step counts)."""
    cfg, ds, model = _setup(variant, steps=2, episodes=4, tau=10)
    restarts = {1: {4}, 2: {2, 7}}  # agent -> steps at which its episode starts again
    many = OnlineInference(model, cfg.inference, agents=4)
    alone = [OnlineInference(model, cfg.inference) for _ in range(4)]
    for t in range(ds.tau):
        rows = [i for i in range(4) if t in restarts.get(i, ())]
        many.reset(rows)
        for i in rows:
            alone[i].reset()
        got = many.observe(ds.obs[:, t], ds.actions[:, t], ds.obs[:, t + 1])
        want = np.stack([alone[i].observe(ds.obs[i, t], ds.actions[i, t], ds.obs[i, t + 1]) for i in range(4)])
        np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)
    assert not np.allclose(got[1], got[3])


def _agents_products(monkeypatch, products: str) -> None:
    """Make `AgentsS2Inference` take one of its three ways from 2 agents on: "one at a time" (no products),
    "mm" (torch.mm) or "onednn" (oneDNN's, whatever this CPU and the number of threads would choose)."""
    import apclab.inference as inference

    if products == "onednn" and not kernels.HAVE_ONEDNN:
        pytest.skip("torch has no oneDNN products here")
    monkeypatch.setattr(inference, "GEMM_AGENTS", 10**6 if products == "one at a time" else 2)
    monkeypatch.setattr(inference, "ONEDNN_AGENTS", 1 if products == "onednn" else 10**6)
    monkeypatch.setattr(kernels, "ONEDNN_OVER_MKL", products == "onednn")


@pytest.mark.parametrize("products", ["one at a time", "mm", "onednn"])
def test_compiled_agents_are_each_agent_alone_and_the_torch_batch_to_rounding(monkeypatch, products):
    """N agents of the basis variant run on `AgentsS2Inference`: below GEMM_AGENTS one agent after the other,
    each agent's s2 bitwise what the one-agent kernel gives it alone, restarted at the same steps (a bool mask
    and indices alike); from GEMM_AGENTS on one product of all agents' rows a layer (torch.mm's, or oneDNN's
    where it is the faster), the same s2 to rounding. All are the torch batch's to rounding."""
    import apclab.inference as inference

    _agents_products(monkeypatch, products)
    gemm = products != "one at a time"
    cfg, ds, model = _setup("basis", steps=2, episodes=5, tau=10)
    restarts = {1: {4}, 3: {2, 7}}
    many = OnlineInference(model, cfg.inference, agents=5)
    assert isinstance(many._state, inference.AgentsS2Inference) and many._state.gemm == gemm
    assert many._state.onednn == (products == "onednn")
    batch = S2Inference(model, cfg.inference, 5)
    alone = [OnlineInference(model, cfg.inference) for _ in range(5)]
    for t in range(ds.tau):
        rows = [i for i in range(5) if t in restarts.get(i, ())]
        many.reset(np.isin(np.arange(5), rows) if t == 7 else rows)
        if rows:
            batch.restart(torch.as_tensor(rows))
        for i in rows:
            alone[i].reset()
        got = many.observe(ds.obs[:, t], ds.actions[:, t], ds.obs[:, t + 1])
        want = np.stack([alone[i].observe(ds.obs[i, t], ds.actions[i, t], ds.obs[i, t + 1]) for i in range(5)])
        if gemm:
            np.testing.assert_allclose(got, want, atol=2e-6, rtol=0)
        else:
            np.testing.assert_array_equal(got, want)
        obs = torch.as_tensor(ds.obs[:, t : t + 2], dtype=torch.float32)
        np.testing.assert_allclose(got, batch.observe_batch(obs[:, 0], torch.as_tensor(ds.actions[:, t]),
                                                            obs[:, 1]).numpy(), atol=1e-5, rtol=0)
    assert not np.allclose(got[1], got[3])


@pytest.mark.parametrize("noise", [0.0, 0.05])
def test_agents_products_read_one_hot_rows_as_the_inputs_built_and_other_observations_as_inputs(monkeypatch,
                                                                                                 noise):
    """In the agents' products, one-hot observations read their rows of M in place: bit for bit the s2 of the
    basis inputs built (the check switched off); observations that are not one-hot (noise) take the built
    inputs. Both are the torch batch's s2 to rounding."""
    import apclab.inference as inference
    from apclab import online_kernels

    monkeypatch.setattr(inference, "GEMM_AGENTS", 2)
    cfg, ds, model = _setup("basis", steps=2, episodes=6, tau=8)
    obs = ds.obs + noise * np.random.default_rng(0).random(ds.obs.shape, dtype=np.float32)
    built = OnlineInference(model, cfg.inference, agents=6)
    rows = OnlineInference(model, cfg.inference, agents=6)
    batch = S2Inference(model, cfg.inference, 6)
    for t in range(ds.tau):
        got = rows.observe(obs[:, t], ds.actions[:, t], obs[:, t + 1]).copy()
        with monkeypatch.context() as m:
            m.setattr(online_kernels, "one_hot_rows", lambda *args: False)
            want = built.observe(obs[:, t], ds.actions[:, t], obs[:, t + 1])
        np.testing.assert_array_equal(got, want)
        step = torch.as_tensor(obs[:, t : t + 2])
        np.testing.assert_allclose(got, batch.observe_batch(step[:, 0], torch.as_tensor(ds.actions[:, t]),
                                                            step[:, 1]).numpy(), atol=1e-5, rtol=0)
    assert np.abs(got).max() > 0.01


@pytest.mark.parametrize("products", ["mm", "onednn"])
def test_agents_in_one_product_read_weights_changed_between_transitions(monkeypatch, products):
    """The agents' products read the model as it is now, like the one-agent kernel (torch version counters)."""
    _agents_products(monkeypatch, products)
    cfg, ds, model = _setup("basis", episodes=4)
    many, batch = OnlineInference(model, cfg.inference, agents=4), S2Inference(model, cfg.inference, 4)
    for t in range(ds.tau):
        obs = torch.as_tensor(ds.obs[:, t : t + 2], dtype=torch.float32)
        want = batch.observe_batch(obs[:, 0], torch.as_tensor(ds.actions[:, t]), obs[:, 1]).numpy()
        np.testing.assert_allclose(many.observe(ds.obs[:, t], ds.actions[:, t], ds.obs[:, t + 1]), want,
                                   atol=2e-6, rtol=0)
        with torch.no_grad():
            model.hypernet.linears[t % 3].weight.mul_(-1.5)
            model.transition.M.add_(0.01)


def test_agents_on_onednn_products_each_get_the_same_s2_whatever_the_number_of_agents(monkeypatch):
    """With oneDNN's products an agent's s2 is bitwise the same whatever other agents share the products (oneDNN
    rounds a row the same whatever rows are beside it), on one thread and on two; torch.mm's is not always."""
    _agents_products(monkeypatch, "onednn")
    cfg, ds, model = _setup("basis", steps=2, episodes=7, tau=10)
    before = torch.get_num_threads()
    try:
        got = {}
        for threads in (1, 2):
            torch.set_num_threads(threads)
            for agents in (2, 7):
                many = OnlineInference(model, cfg.inference, agents=agents)
                assert many._state.onednn
                for t in range(ds.tau):
                    s2 = many.observe(ds.obs[:agents, t], ds.actions[:agents, t], ds.obs[:agents, t + 1])
                got[threads, agents] = s2[:2]
    finally:
        torch.set_num_threads(before)
    for s2 in got.values():
        np.testing.assert_array_equal(s2, got[1, 2])
    assert np.abs(got[1, 2]).max() > 0.01


def test_onednn_takes_the_agents_products_only_off_intel_cpus_with_avx512():
    """The rule behind `kernels.ONEDNN_OVER_MKL`, read from /proc/cpuinfo's text: MKL's own AVX-512 code runs on
    Intel CPUs only."""
    text = "processor\t: 0\nvendor_id\t: AuthenticAMD\nflags\t\t: fpu avx2 avx512f avx512bw\n\nprocessor\t: 1\n"
    vendor, flags = kernels.cpu_vendor_and_flags(text)
    assert vendor == "AuthenticAMD" and {"avx2", "avx512f"} <= flags
    assert kernels.onednn_over_mkl(vendor, flags)
    assert not kernels.onednn_over_mkl("AuthenticAMD", frozenset({"avx2", "fma"}))
    assert not kernels.onednn_over_mkl("GenuineIntel", flags)
    assert not kernels.onednn_over_mkl(*kernels.cpu_vendor_and_flags(""))


@pytest.mark.parametrize("gemm", [False, True])
def test_compiled_agents_refuse_what_their_kernel_would_read_out_of_bounds(monkeypatch, gemm):
    import apclab.inference as inference
    from apclab.errors import ApclabError

    monkeypatch.setattr(inference, "GEMM_AGENTS", 2 if gemm else 10**6)
    cfg, ds, model = _setup("basis", episodes=3)
    many = OnlineInference(model, cfg.inference, agents=3)
    assert many._state.gemm == gemm
    obs, nxt = ds.obs[:, 0], ds.obs[:, 1]
    for bad in (np.array([0, 4, 1]), np.array([0, -1, 1]), np.array([0, 1])):
        with pytest.raises(ApclabError, match=r"^OnlineInference.observe: needs an action in 0..3 for each of 3 "
                                              r"agents, got \["):
            many.observe(obs, bad, nxt)
    with pytest.raises(ApclabError, match=r"^OnlineInference.observe: needs 3 agents' observations of 25 values, got "
                                          r"arrays of shapes \(3, 24\) and \(3, 25\)$"):
        many.observe(obs[:, :-1], np.array([0, 1, 2]), nxt)
    assert np.array_equal(many.s2, np.zeros_like(many.s2))  # nothing ran


def test_restarting_some_agents_needs_the_current_window():
    from apclab.errors import ApclabError

    cfg, ds, model = _setup("basis", window="seen")
    many = OnlineInference(model, cfg.inference, agents=3)
    many.observe(ds.obs[:3, 0], ds.actions[:3, 0], ds.obs[:3, 1])
    with pytest.raises(ApclabError, match=r"^S2Inference.restart: needs inference.window = 'current'"):
        many.reset([1])
    with pytest.raises(ApclabError, match=r"^OnlineInference.reset\(agents\): this inference is for one agent"):
        OnlineInference(model, cfg.inference).reset([0])

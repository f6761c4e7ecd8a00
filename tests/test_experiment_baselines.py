"""Experiment `baselines`: the debug run writes every metric, counts stay in the parameter band, every model
beats the chance level on the seen rooms; the baselines' batched predictions equal one walk at a time."""

import json
import re

import numpy as np
import pytest
import torch

from apclab import collect
from apclab.config import ModelConfig, preset
from apclab.envs.layouts import INFERENCE_ROOMS, load_rooms, select_rooms
from apclab.errors import ApclabError
from apclab.experiments import run_experiment
from apclab.experiments.baselines import (
    MODELS,
    adapt_k,
    apc_online,
    apc_predictor,
    future_accuracy,
)
from apclab.models.apc import APC
from apclab.models.baselines import (
    ContextEncoderModel,
    GRUWorldModel,
    gru_hidden_for_budget,
    gru_params,
    n_params,
)

pytestmark = pytest.mark.xdist_group("baselines")  # one worker runs the debug experiment the tests share


@pytest.fixture(scope="module")
def debug_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("baselines")
    run_experiment("baselines", out, cfg=preset("debug"), preset="debug", exp_overrides={})
    return out, json.loads((out / "metrics.json").read_text())


def test_debug_run_writes_every_metric(debug_run):
    out, m = debug_run
    for model in MODELS:
        for split in ("seen", "unseen"):
            assert 0.0 <= m[f"{model}_future_{split}"] <= 1.0
            curve = m[f"{model}_{split}_curve"]
            assert len(curve) == len(m["ks"]) and all(0.0 <= v <= 1.0 for v in curve)
            assert m[f"{model}_adapt_k_{split}"] in m["ks"]
        assert m[f"train_{model}_seconds"] > 0
    assert all(0.0 <= m[f"test_walks_in_training_share_{split}"] <= 1.0 for split in ("seen", "unseen"))
    assert (out / "future_accuracy_by_k.png").stat().st_size > 10_000
    assert "| model | parameters |" in (out / "summary.md").read_text()


def test_debug_run_curves_end_at_future_accuracy(debug_run):
    """At k = tau the curve is `future_next_state_accuracy` (for APC: evaluation.prediction_scores)."""
    _, m = debug_run
    assert m["ks"][-1] == m["params"]["tau"]
    for model in MODELS:
        for split in ("seen", "unseen"):
            assert m[f"{model}_{split}_curve"][-1] == pytest.approx(m[f"{model}_future_{split}"], abs=1e-6)


def test_debug_run_parameter_counts_within_band(debug_run):
    _, m = debug_run
    for model in ("gru", "encoder"):
        assert abs(m[f"{model}_params"] / m["apc_params"] - 1) <= 0.2, (model, m[f"{model}_params"])
    assert m["gru_params"] == gru_params(25, 4, m["gru_hidden"])


def test_debug_run_every_model_beats_chance_on_seen_rooms(debug_run):
    # chance is 1/25; on debug the models reach 0.45-0.7 (measured), so 0.25 leaves a wide margin
    _, m = debug_run
    for model in MODELS:
        assert m[f"{model}_future_seen"] > 1 / 25 + 0.2, (model, m[f"{model}_future_seen"])


def test_unseen_rooms_are_new():
    office = load_rooms(None, builtin="office.rooms")
    builtin = load_rooms()
    assert len(office) == 5 and all(r.shape == (5, 5) for r in office.values())
    assert office == load_rooms("examples/office.rooms")  # the asset is the example file
    assert not {r.free.tobytes() for r in office.values()} & {r.free.tobytes() for r in builtin.values()}


def test_gru_hidden_for_budget_is_closest():
    for budget in (5_000, 21_608, 249_936):
        h = gru_hidden_for_budget(budget, 25, 4)
        best = min(range(1, 600), key=lambda x: abs(gru_params(25, 4, x) - budget))
        assert h == best
        assert gru_params(25, 4, h) == n_params(GRUWorldModel(25, 4, h))


def test_adapt_k():
    assert adapt_k([0.2, 0.86, 0.95], (1, 5, 15), 0.95, 0.9) == 5  # 0.9 * 0.95 = 0.855
    assert adapt_k([0.2, 0.5], (1, 2), 1.0, 0.9) is None


@pytest.fixture(scope="module")
def walks():
    rooms = select_rooms(load_rooms(), INFERENCE_ROOMS, "t")
    return collect.rooms(rooms, 12, 6, seed=4)


@pytest.mark.parametrize("kind", ["gru", "encoder"])
def test_batched_prediction_equals_one_walk_at_a_time(walks, kind):
    torch.manual_seed(0)
    cfg = ModelConfig(d=8, hyper_hidden=32, hyper_layers=2, n_basis=8)
    model = GRUWorldModel(25, 4, 40) if kind == "gru" else ContextEncoderModel(cfg, 25, 4, 16)
    obs = torch.as_tensor(np.concatenate([walks.obs, walks.future_obs], 1), dtype=torch.float32)
    act = torch.as_tensor(np.concatenate([walks.actions, walks.future_actions], 1))
    k, tau = 3, walks.tau
    with torch.no_grad():
        batched = model.predict_after(obs[:, : k + 1], act[:, :k], obs[:, k : k + tau], act[:, k : k + tau])
        single = torch.cat([model.predict_after(obs[i : i + 1, : k + 1], act[i : i + 1, :k],
                                                obs[i : i + 1, k : k + tau], act[i : i + 1, k : k + tau])
                            for i in range(len(obs))])
    assert batched.shape == (len(obs), tau, 25)
    assert torch.allclose(batched, single, atol=1e-6, rtol=0)


def test_gru_continuation_equals_one_pass_over_the_whole_walk(walks):
    """Carrying h from the context into the continuation is the same as reading the walk in one go."""
    torch.manual_seed(0)
    model = GRUWorldModel(25, 4, 40)
    obs = torch.as_tensor(walks.obs, dtype=torch.float32)
    act = torch.as_tensor(walks.actions)
    k = 2
    with torch.no_grad():
        whole, _ = model.predict(obs[:, :-1], act)
        after = model.predict_after(obs[:, : k + 1], act[:, :k], obs[:, k:-1], act[:, k:])
    assert torch.allclose(whole[:, k:], after, atol=1e-6, rtol=0)


def test_future_accuracy_of_a_perfect_predictor_is_one(walks):
    def oracle(ctx_obs, ctx_act, s, a):  # reads the answer off the walk: the next states follow s
        i = ctx_obs.shape[1] - 1
        return full[:, i + 1 : i + 1 + s.shape[1]]

    full = torch.as_tensor(np.concatenate([walks.obs, walks.future_obs], 1), dtype=torch.float32)
    for k in (1, 4, walks.tau):
        assert future_accuracy(oracle, walks, k) == 1.0


def test_debug_run_gru_online_equals_its_future_accuracy(debug_run):
    """The GRU reads the continuation in both protocols: its online and its k = tau scores are one number."""
    _, m = debug_run
    for split in ("seen", "unseen"):
        assert m[f"gru_online_future_{split}"] == pytest.approx(m[f"gru_future_{split}"], abs=1e-6)
        assert len(m[f"apc_online_{split}_curve"]) == 2 * m["params"]["tau"] - 1


def test_encoder_online_equals_a_context_of_the_t_transitions_before(walks):
    torch.manual_seed(0)
    model = ContextEncoderModel(ModelConfig(d=8, hyper_hidden=32, hyper_layers=2, n_basis=8), 25, 4, 16)
    obs = torch.as_tensor(walks.obs, dtype=torch.float32)
    act = torch.as_tensor(walks.actions)
    with torch.no_grad():
        online = model.predict_online(obs, act)
        single = torch.cat([model.predict_online(obs[i : i + 1], act[i : i + 1]) for i in range(len(obs))])
        for t in range(1, walks.tau):
            after = model.predict_after(obs[:, : t + 1], act[:, :t], obs[:, t : t + 1], act[:, t : t + 1])
            assert torch.allclose(online[:, t], after[:, 0], atol=1e-6, rtol=0), t
    assert torch.allclose(online, single, atol=1e-6, rtol=0)


@pytest.mark.parametrize("name", ["debug", "small"])
def test_apc_online_equals_inference_over_the_t_transitions_before(walks, name):
    cfg = preset(name)
    torch.manual_seed(0)
    model = APC(cfg.model, 25, 4)
    obs = torch.as_tensor(walks.obs, dtype=torch.float32)
    act = torch.as_tensor(walks.actions)
    online = apc_online(model, cfg)(obs, act)
    after = apc_predictor(model, cfg)
    for t in (1, 3, walks.tau - 1):
        frozen = after(obs[:, : t + 1], act[:, :t], obs[:, t : t + 1], act[:, t : t + 1])
        assert torch.allclose(online[:, t], frozen[:, 0], atol=1e-6, rtol=0), t


@pytest.mark.parametrize("overrides, message", [
    ({"ks": [0, 5]}, "exp.ks: must be integers in 1..tau = 15"),
    ({"ks": [16]}, "exp.ks: must be integers in 1..tau = 15"),
    ({"adapt_fraction": 1.5}, "exp.adapt_fraction: must be in (0, 1]"),
    ({"encoder_hidden": 400}, "outside exp.param_band = 0.2 (change exp.encoder_hidden)"),
])
def test_bad_parameters_are_refused_by_name(tmp_path, overrides, message):
    with pytest.raises(ApclabError, match=re.escape(message)):
        run_experiment("baselines", tmp_path, cfg=preset("debug"), preset="debug", exp_overrides=overrides)

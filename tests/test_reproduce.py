"""`apclab reproduce`: what runs, what is skipped, what a failure looks like, and the report it writes.

One real debug-preset run of two quick experiments (module fixture, a few seconds) is copied into each test
that changes something, so every test starts from the same finished run.
"""

from __future__ import annotations

import base64
import importlib
import json
import re
import shutil
from dataclasses import replace
from pathlib import Path

import pytest

import apclab
from apclab import reproduce as rep
from apclab.cli import main
from apclab.config import preset
from apclab.errors import ApclabError
from apclab.experiments import EXPERIMENTS, module_name
from apclab.experiments import sweep_length as sweep_length_module
from apclab.reproduce import runner
from apclab.reproduce.report import _metrics_tables, figure_files, format_value, with_interval

pytestmark = pytest.mark.filterwarnings("ignore::FutureWarning")

QUICK = ["sweep-length", "zero-shot-transfer"]  # the two quickest experiments of the debug preset (~1 s each)


@pytest.fixture(scope="module")
def first(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce") / "out"
    result = rep.reproduce(out, "debug", QUICK)
    return out, result


@pytest.fixture
def copy(first, tmp_path) -> Path:
    out = tmp_path / "out"
    shutil.copytree(first[0], out)
    return out


def _statuses(result) -> dict[str, str]:
    return {o.name: o.status for o in result.outcomes}


def _sections(page: str) -> dict[str, str]:
    """experiment name -> data-status of its section in the report."""
    return dict(re.findall(r'<section id="exp-[^"]+" class="experiment" data-experiment="([^"]+)" '
                           r'data-status="([^"]+)"', page))


def test_first_run_runs_the_selection_and_stamps_each(first):
    out, result = first
    assert _statuses(result) == {n: ("ok" if n in QUICK else "not run") for n in EXPERIMENTS}
    for name in QUICK:
        stamp = json.loads((out / name / rep.STAMP).read_text())
        assert stamp["status"] == "ok" and stamp["seconds"] > 0
        assert stamp["key"]["preset"] == "debug" and stamp["key"]["code_hash"] == rep.code_version()["code_hash"]
        assert stamp["command"] == f"apclab experiment {name} --out {out / name} --preset debug"
        assert stamp["machine"]["cores"] >= 1 and stamp["machine"]["torch"] and stamp["machine"]["python"]
        assert (out / name / "metrics.json").is_file()
    record = json.loads((out / rep.RUN_RECORD).read_text())
    assert [o["name"] for o in record["outcomes"]] == list(EXPERIMENTS)
    assert result.report == out / "index.html"


def test_second_run_skips_everything(copy, monkeypatch):
    before = {n: (copy / n / "metrics.json").stat().st_mtime_ns for n in QUICK}
    monkeypatch.setattr(runner, "run_experiment", lambda *a, **k: pytest.fail("a current experiment was run"))
    result = rep.reproduce(copy, "debug", QUICK)
    assert [o.status for o in result.outcomes if o.name in QUICK] == ["skipped", "skipped"]
    assert {n: (copy / n / "metrics.json").stat().st_mtime_ns for n in QUICK} == before
    assert all(o.seconds > 0 for o in result.outcomes if o.name in QUICK)  # the time of the run that made them


def test_changing_a_param_reruns_that_one_only(copy, monkeypatch):
    original = sweep_length_module.params_for
    monkeypatch.setattr(sweep_length_module, "params_for", lambda p: replace(original(p), taus="3"))
    result = rep.reproduce(copy, "debug", QUICK)
    assert _statuses(result)["sweep-length"] == "ok"
    assert _statuses(result)["zero-shot-transfer"] == "skipped"
    metrics = json.loads((copy / "sweep-length" / "metrics.json").read_text())
    assert [row["tau"] for row in metrics["by_tau"]] == [3]  # run afresh: the old tau 2, 5 results are gone
    assert not (copy / "sweep-length" / "runs" / "tau2").exists()


def test_another_preset_or_code_version_reruns(copy, monkeypatch):
    out = copy
    key = rep.experiment_key("sweep-length", "debug", preset("debug"), rep.code_version())
    assert key["params"]["taus"] == "2,5" and key["config"]["model"]["d"] == preset("debug").model.d
    assert rep.is_current(out / "sweep-length", key)
    assert not rep.is_current(out / "sweep-length", {**key, "preset": "small"})
    assert not rep.is_current(out / "sweep-length", {**key, "code_hash": "0" * 64})
    ran = []

    def fake(name, d, cfg, preset, overrides, progress=None, log=None, seeds=1, models=None):
        ran.append(name)
        (d / "metrics.json").write_text("{}")

    monkeypatch.setattr(runner, "run_experiment", fake)
    monkeypatch.setattr(runner, "code_version", lambda: {"apclab_version": "9", "code_hash": "f" * 64, "files": 1})
    result = rep.reproduce(out, "debug", QUICK)
    assert ran == QUICK and [o.status for o in result.outcomes if o.name in QUICK] == ["ok", "ok"]


def test_code_version_hashes_every_source_file_and_asset(tmp_path, monkeypatch):
    pkg = tmp_path / "apclab"
    (pkg / "assets").mkdir(parents=True)
    (pkg / "__init__.py").write_text("x = 1\n")
    (pkg / "assets" / "a.rooms").write_text("[a]\n..\n")
    monkeypatch.setattr(apclab, "__file__", str(pkg / "__init__.py"))
    h0 = rep.code_version()["code_hash"]
    (pkg / "__pycache__").mkdir()
    (pkg / "__pycache__" / "x.pyc").write_bytes(b"cache")
    assert rep.code_version()["code_hash"] == h0  # caches do not count
    (pkg / "assets" / "a.rooms").write_text("[a]\n.#\n")
    h1 = rep.code_version()["code_hash"]
    assert h1 != h0
    (pkg / "new.py").write_text("")
    assert rep.code_version()["code_hash"] not in (h0, h1)
    assert rep.code_version()["files"] == 3


def test_a_failed_experiment_is_shown_failed_and_the_others_still_run(copy, monkeypatch, capsys):
    from apclab.experiments import one_shot

    def boom(ctx):
        raise RuntimeError("boom at step 3")

    monkeypatch.setattr(one_shot, "run", boom)
    rc = main(["reproduce", "--out", str(copy), "--preset", "debug", "--only", "one-shot", "sweep-length"])
    out, err = capsys.readouterr()
    assert rc == 1
    assert err.splitlines()[-1] == (f"apclab: reproduce: 1 of {len(EXPERIMENTS)} experiments failed (one-shot); "
                                    f"see {copy / 'index.html'}")
    assert "Traceback" not in err
    assert out.startswith(f"wrote {copy / 'index.html'}")
    stamp = json.loads((copy / "one-shot" / rep.STAMP).read_text())
    assert stamp["status"] == "failed" and stamp["error"] == "RuntimeError: boom at step 3"
    assert "boom" in stamp["traceback"]
    page = (copy / "index.html").read_text()
    assert _sections(page)["one-shot"] == "failed" and _sections(page)["sweep-length"] == "skipped"
    assert "RuntimeError: boom at step 3" in page
    # a later run of other experiments still shows it failed (same key); a run of it retries it
    result = rep.reproduce(copy, "debug", ["sweep-length"])
    assert _statuses(result)["one-shot"] == "failed"
    monkeypatch.undo()
    result = rep.reproduce(copy, "debug", ["one-shot"])
    assert _statuses(result)["one-shot"] == "ok"


def test_an_experiment_that_does_not_import_is_failed(copy, monkeypatch):
    monkeypatch.setitem(EXPERIMENTS, "no-such-module", "Fig. 4")
    result = rep.reproduce(copy, "debug", ["no-such-module", "sweep-length"])
    home = next(o for o in result.outcomes if o.name == "no-such-module")
    assert home.status == "failed"
    assert home.error == "ModuleNotFoundError: No module named 'apclab.experiments.no_such_module'"
    assert _statuses(result)["sweep-length"] == "skipped"
    page = (copy / "index.html").read_text()
    assert _sections(page)["no-such-module"] == "failed" and "no_such_module" in page


def test_an_interrupted_experiment_continues_in_place_a_stale_one_starts_afresh(copy, monkeypatch):
    cfg, code = preset("debug"), rep.code_version()
    found = {}

    def fake(name, d, cfg, preset, overrides, progress=None, log=None, seeds=1, models=None):
        found[name] = (d / "sentinel").exists()
        (d / "metrics.json").write_text("{}")

    monkeypatch.setattr(runner, "run_experiment", fake)
    for name, key in (("one-shot", rep.experiment_key("one-shot", "debug", cfg, code)),
                      ("clusters", {"stale": True})):
        (copy / name).mkdir()
        (copy / name / "sentinel").write_text("")
        (copy / name / rep.STAMP).write_text(json.dumps({"status": "running", "key": key}))
    result = rep.reproduce(copy, "debug", ["one-shot", "clusters"])
    assert found == {"one-shot": True, "clusters": False}
    assert [o.status for o in result.outcomes if o.name in found] == ["ok", "ok"]
    assert json.loads((copy / "one-shot" / rep.STAMP).read_text())["resumed"] is True


def test_refuses_a_directory_it_did_not_write_before_writing_anything(copy):
    (copy / "clusters").mkdir()
    (copy / "clusters" / "mine.txt").write_text("a user's file")
    before = (copy / "index.html").stat().st_mtime_ns
    with pytest.raises(ApclabError, match="holds files not written by apclab reproduce"):
        rep.reproduce(copy, "debug", ["sweep-length", "clusters"])
    assert (copy / "clusters" / "mine.txt").read_text() == "a user's file"
    assert (copy / "index.html").stat().st_mtime_ns == before
    with pytest.raises(ApclabError, match="--only nope: unknown experiment"):
        rep.select(["nope"])


def test_report_has_one_section_per_experiment_and_is_self_contained(first):
    out, _ = first
    page = (out / "index.html").read_text()
    assert list(_sections(page)) == list(EXPERIMENTS)
    assert re.search(r"<table class=\"summary\">.*</table>", page, re.S)
    images = re.findall(r'<img src="([^"]*)"', page)
    assert len(images) == sum(len(figure_files(out / n)) for n in QUICK) >= 2
    assert all(src.startswith("data:image/png;base64,") for src in images)
    files = [(out / n / f).read_bytes() for n in EXPERIMENTS if n in QUICK for f in figure_files(out / n)]
    assert [base64.b64decode(src.split(",", 1)[1]) for src in images] == files  # each figure whole, in order
    assert not re.search(r"(src|href)=\"(?!data:|#)", page)  # nothing fetched: only data URIs and anchors
    assert "<script" not in page and "<link" not in page and "http://" not in page and "https://" not in page
    for name in QUICK:
        assert f"apclab experiment {name} --out {out / name} --preset debug" in page
        module = importlib.import_module(module_name(name))
        assert module.CLAIM.replace("'", "&#x27;") in page
    assert "novel_valid_rooms" in page  # a metric of zero-shot-transfer
    assert not list(out.glob(".index.html.*"))  # the atomic write left no temporary file


def test_metric_values_are_shortened():
    assert format_value(0.123456) == "0.1235"
    assert format_value(12.34, "train_seconds") == "12.3 s"
    assert format_value([1, 2, 3]) == "[1, 2, 3]"
    assert format_value(list(range(10))) == "[0, 1, 2, …, 8, 9] (10 values)"
    assert format_value(True) == "true" and format_value(None) == "-"


def test_a_mean_over_seeds_is_shown_with_its_interval_and_seeds_in_one_row():
    m = {"acc": 0.56, "acc_seeds": [0.63, 0.555, 0.495], "acc_ci95": [0.392, 0.728], "by_t": [0.5, 0.6],
         "by_t_seeds": [[0.5, 0.6], [0.5, 0.6]], "one": 0.9, "one_ci95": None}
    assert with_interval(m, "acc") == "0.56 ± 0.168 [0.392, 0.728] (seeds 0.63, 0.555, 0.495)"
    assert with_interval(m, "one") == "0.9"  # one seed: no interval
    table, _ = _metrics_tables(m)
    assert "acc_seeds" not in table and "acc_ci95" not in table and "one_ci95" not in table
    assert "by_t_seeds" in table  # a curve's seeds are not a scalar's: they keep their row


def test_cli_reproduce_prints_where_the_report_is(copy, capsys):
    rc = main(["reproduce", "--out", str(copy), "--preset", "debug", "--only", *QUICK])
    out, err = capsys.readouterr()
    assert rc == 0
    assert out.strip().startswith(f"wrote {copy / 'index.html'}") and out.strip().endswith(
        f"2 skipped, {len(EXPERIMENTS) - 2} not run")
    assert "sweep-length: skipped" in err


def test_an_interrupt_still_writes_the_report_and_the_next_run_continues(copy, monkeypatch):
    def interrupted(name, d, cfg, preset, overrides, progress=None, log=None, seeds=1, models=None):
        (d / "sentinel").write_text("")
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "run_experiment", interrupted)
    with pytest.raises(KeyboardInterrupt):
        rep.reproduce(copy, "debug", ["one-shot", "sweep-length"])
    page = (copy / "index.html").read_text()
    assert _sections(page)["one-shot"] == "not run" and "the next run continues it in place" in page
    assert _sections(page)["sweep-length"] == "skipped"  # it came after the interrupt: its earlier results shown
    record = json.loads((copy / rep.RUN_RECORD).read_text())
    assert record["interrupted"] is True
    assert json.loads((copy / "one-shot" / rep.STAMP).read_text())["status"] == "running"
    monkeypatch.setattr(runner, "run_experiment", lambda name, d, *a, **k: (d / "metrics.json").write_text(
        json.dumps({"sentinel_kept": (d / "sentinel").exists()})))
    result = rep.reproduce(copy, "debug", ["one-shot"])
    assert _statuses(result)["one-shot"] == "ok"
    assert json.loads((copy / "one-shot" / "metrics.json").read_text()) == {"sentinel_kept": True}


def test_version_flag(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out == f"apclab {apclab.__version__}\n"


def test_jobs_run_in_processes_with_the_same_results(first, tmp_path):
    """--jobs 2: the same experiments in two spawned processes give the same metrics (timings aside)."""
    out, _ = first
    result = rep.reproduce(tmp_path / "par", "debug", QUICK, jobs=2)
    assert [o.status for o in result.outcomes if o.name in QUICK] == ["ok", "ok"]
    def untimed(v):
        if isinstance(v, dict):
            return {k: untimed(x) for k, x in v.items() if not k.endswith("seconds")}
        return [untimed(x) for x in v] if isinstance(v, list) else v

    for name in QUICK:
        a = json.loads((out / name / "metrics.json").read_text())
        b = json.loads((tmp_path / "par" / name / "metrics.json").read_text())
        assert untimed(a) == untimed(b)
    with pytest.raises(ApclabError, match="--jobs"):
        rep.reproduce(tmp_path / "bad", "debug", QUICK, jobs=0)


def test_report_says_whether_each_bar_was_met_and_marks_a_debug_run(copy, monkeypatch):
    """A green `ok` says the experiment ran; the bar badge says what its numbers say of the claim."""
    from apclab.reproduce.report import bar_status

    assert bar_status({"meets_bars": True}) == "bar met" and bar_status({"rises": False}) == "bar missed"
    assert bar_status({"meets_bars": True, "rises": False}) == "bar missed" and bar_status({"x": 1}) == "no bar"
    name = QUICK[0]
    m = json.loads((copy / name / "metrics.json").read_text())
    (copy / name / "metrics.json").write_text(json.dumps({**m, "meets_bars": False}))
    monkeypatch.setattr(runner, "run_experiment", lambda *a, **k: pytest.fail("a current experiment was run"))
    rep.reproduce(copy, "debug", QUICK)
    page = (copy / "index.html").read_text()
    assert re.search(rf'data-experiment="{name}" data-status="skipped" data-bar="bar missed"', page)
    assert "They are not results" in page  # the debug banner


def test_models_are_shared_under_the_code_version_and_earlier_codes_models_removed(first, copy):
    """OUT/.models/<code>/: each gridworld model the run trained, once (every experiment asking for the same one
    loads it); a rerun removes what earlier code trained."""
    out, _ = first
    code = rep.code_version()["code_hash"][:16]
    assert [d.name for d in (out / rep.MODELS).iterdir()] == [code]
    runs = [d for d in out.glob("*/runs/*") if (d / "checkpoints").is_dir()]
    entries = [d for d in (out / rep.MODELS / code).iterdir() if d.name != "locks"]
    assert runs and len(entries) == len(runs)  # the quick two ask for no model twice: one entry per run
    (copy / rep.MODELS / ("0" * 16)).mkdir()
    rep.reproduce(copy, "debug", QUICK)
    assert [d.name for d in (copy / rep.MODELS).iterdir()] == [code]

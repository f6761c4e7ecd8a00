"""`OUT/index.html`: the report of a `reproduce` run, one section per paper figure / experiment.

Each section puts the paper's claim in a sentence (the module's `CLAIM`) beside the figures the experiment drew,
then its metrics (scalars; lists shortened, lists of rows as tables), the command that regenerates it, the wall
time it took and the machine it ran on. A header sums up every experiment (status, time) and the machine.

The file is self-contained: figures are embedded as base64 `data:` URIs, the style sheet is inline, there is no
script and nothing is fetched from a network. It is written atomically (a temporary file renamed over it).
"""

from __future__ import annotations

import base64
import html
import json
import math
import re
from importlib import import_module
from pathlib import Path
from typing import Any

from apclab.experiments import EXPERIMENTS, module_name
from apclab.fileio import atomic_write_text
from apclab.reproduce.records import Outcome, Reproduction, command

TITLE = ("apclab: reproduction of Rao et al., <i>Learning Hierarchical Abstractions of Complex Dynamics using "
         "Active Predictive Coding</i>")
HIDDEN = ("config", "params", "preset")  # in metrics.json but not metrics: shown apart
LIST_SHOWN = 6  # a list longer than this is shortened to its first and last values
ROWS_SHOWN = 30  # rows of a list-of-rows metric (sweep-length's by_tau) shown in full up to this many

STYLE = """
body { font-family: system-ui, -apple-system, "DejaVu Sans", sans-serif; margin: 0 auto; max-width: 1280px;
       padding: 1em 2em; color: #1b1b1b; line-height: 1.4; }
h1 { font-size: 1.5em; } h2 { font-size: 1.25em; margin-bottom: 0.2em; }
table { border-collapse: collapse; font-size: 0.88em; margin: 0.4em 0; }
th, td { border: 1px solid #ccc; padding: 0.15em 0.5em; text-align: left; vertical-align: top; }
th { background: #f2f2f2; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
code, pre { background: #f5f5f5; padding: 0.1em 0.3em; font-size: 0.9em; }
pre { padding: 0.5em; overflow-x: auto; white-space: pre-wrap; }
section { border-top: 2px solid #ddd; padding: 0.5em 0 1em; }
.status { font-weight: 600; padding: 0 0.4em; border-radius: 3px; }
.status-ok { background: #d8f5d8; color: #145214; } .status-skipped { background: #dde9f8; color: #123d70; }
.status-failed { background: #f8d8d8; color: #7a1010; } .status-not-run { background: #eee; color: #555; }
.status-bar-met { background: #d8f5d8; color: #145214; } .status-bar-missed { background: #f8e6c8; color: #6b3d00; }
.status-no-bar { background: #eee; color: #555; }
.banner { background: #fff3cd; border: 1px solid #e0c36b; padding: 0.5em 0.8em; font-weight: 600; }
.claim { font-size: 1.05em; border-left: 4px solid #7a9cc6; padding-left: 0.7em; margin: 0.5em 0; }
.row { display: flex; flex-wrap: wrap; gap: 1.5em; align-items: flex-start; }
.text { flex: 1 1 380px; min-width: 320px; } .wide { overflow-x: auto; }
.figures { flex: 2 1 520px; display: flex; flex-wrap: wrap; gap: 0.8em; }
figure { margin: 0; } figure img { max-width: 100%; max-height: 460px; border: 1px solid #eee; }
figcaption { font-size: 0.8em; color: #555; } .error { color: #7a1010; } .muted { color: #666; font-size: 0.88em; }
"""


def write_report(result: Reproduction) -> Path:
    """Write `result.out/index.html` (atomically) and return its path."""
    path = result.out / "index.html"
    text = render(result)
    atomic_write_text(path, text)
    return path


def render(result: Reproduction) -> str:
    sections = "\n".join(_section(result, o) for o in result.outcomes)
    return (f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">\n'
            f"<title>apclab reproduce: preset {_e(result.preset)}</title>\n<style>{STYLE}</style>\n</head>\n"
            f'<body>\n<header>\n<h1>{TITLE}</h1>\n{_header(result)}\n</header>\n<main>\n{sections}\n</main>\n'
            f"</body>\n</html>\n")


# --- header ---------------------------------------------------------------------------------------------------


def _header(r: Reproduction) -> str:
    counts = {s: sum(o.status == s for o in r.outcomes) for s in ("ok", "skipped", "failed", "not run")}
    summary = ", ".join(f"{n} {s}" for s, n in counts.items() if n)
    only = f", only {', '.join(r.only)}" if r.only else ""
    interrupted = ' <span class="status status-failed">interrupted</span>' if r.interrupted else ""
    banner = ('<p class="banner">Preset <code>debug</code>: every number on this page comes from models trained '
              'for seconds, to test the pipeline. They are not results; run <code>--preset small</code> or '
              '<code>paper</code> for those.</p>\n' if r.preset == "debug" else "")
    rows = []
    for o in r.outcomes:
        what = EXPERIMENTS[o.name]
        rows.append(f'<tr><td><a href="#{_anchor(o.name)}">{_e(o.name)}</a></td><td>{_e(what)}</td>'
                    f"<td>{_status(o.status)}{_bar_badge(r, o)}</td><td class=\"num\">{_seconds(o.seconds)}</td></tr>")
    total = sum(o.seconds or 0.0 for o in r.outcomes if o.status in ("ok", "skipped", "failed"))
    return (f"{banner}<p>Preset <code>{_e(r.preset)}</code>{_e(only)}; apclab {_e(r.code['apclab_version'])}, code "
            f"<code>{_e(r.code['code_hash'][:12])}</code>; started {_e(r.started)}; this run took "
            f"{_seconds(r.seconds)}{interrupted}. Experiments: {_e(summary)}.</p>\n"
            f"<p>Regenerate everything: <code>apclab reproduce --out {_e(str(r.out))} --preset "
            f"{_e(r.preset)}</code> (experiments whose results are current are skipped).</p>\n"
            f'<table class="summary"><tr><th>experiment</th><th>paper result</th><th>status</th>'
            f"<th>time</th></tr>\n" + "\n".join(rows) +
            f'\n<tr><td colspan="3">all shown results</td><td class="num">{_seconds(total)}</td></tr></table>\n'
            f"<p><b>Machine of this run</b>: {_machine(r.machine)}</p>")


def _machine(m: dict | None) -> str:
    if not m:
        return "unknown"
    parts = [f"{m.get('cpu', '?')}", f"{m.get('cores', '?')} cores ({m.get('cores_usable', '?')} usable)"]
    if m.get("memory_gib"):
        parts.append(f"{m['memory_gib']} GiB memory")
    parts.append(f"torch {m.get('torch', '?')} ({m.get('torch_threads', '?')} threads)")
    parts.append(f"Python {m.get('python', '?')}")
    if m.get("OMP_NUM_THREADS"):
        parts.append(f"OMP_NUM_THREADS={m['OMP_NUM_THREADS']}")
    if m.get("platform"):
        parts.append(m["platform"])
    return _e(", ".join(parts))


# --- one experiment -------------------------------------------------------------------------------------------


# metrics an experiment computes to say whether its claim's bar was met (within_ceiling: a check of the score itself)
BAR_FLAGS = ("meets_bars", "rises", "within_ceiling", "s2_beats_raw", "ratio_grows_with_rooms",
             "ratio_grows_with_room_side")


def bar_status(metrics: dict) -> str:
    """`bar met`, `bar missed` (any flag of BAR_FLAGS false), or `no bar` (the experiment states none): what the
    numbers say of the claim, beside whether the experiment ran."""
    flags = [metrics[k] for k in BAR_FLAGS if isinstance(metrics.get(k), bool)]
    if not flags:
        return "no bar"
    return "bar met" if all(flags) else "bar missed"


def _bar_badge(r: Reproduction, o: Outcome) -> str:
    if o.status not in ("ok", "skipped"):
        return ""
    return " " + _status(bar_status(_read_json(r.out / o.name / "metrics.json")))


def _section(r: Reproduction, o: Outcome) -> str:
    d = r.out / o.name
    what = EXPERIMENTS[o.name]
    claim = _claim(o.name)
    bar = bar_status(_read_json(d / "metrics.json")) if o.status in ("ok", "skipped") else ""
    badge = f" {_status(bar)}" if bar else ""
    head = (f'<section id="{_anchor(o.name)}" class="experiment" data-experiment="{_e(o.name)}" '
            f'data-status="{_e(o.status)}" data-bar="{_e(bar)}">\n<h2>{_e(o.name)} {_status(o.status)}{badge}</h2>\n'
            f'<p class="muted">{_e(what)}</p>\n')
    text = [f'<p class="claim">{_e(claim)}</p>']
    figures, wide = "", ""
    if o.status in ("ok", "skipped"):
        metrics = _read_json(d / "metrics.json")
        table, wide = _metrics_tables(metrics)
        text.append(table)
        figs = figure_files(d)
        figures = "".join(_figure(d / f) for f in figs)
        if not figs:
            text.append('<p class="muted">This experiment drew no figure.</p>')
        extra = _details("parameters and model config",
                         json.dumps({"params": metrics.get("params"), "config": metrics.get("config")}, indent=1))
        text.append(extra)
    else:
        if o.error:
            text.append(f'<p class="error"><b>Error</b>: {_e(o.error)}</p>')
            tb = (o.stamp or {}).get("traceback")
            if tb:
                text.append(_details("traceback", tb))
        if o.note:
            text.append(f'<p class="muted">Not run: {_e(o.note)}.</p>')
    stamp = o.stamp or {}
    text.append(f"<p>Regenerate: <code>{_e(command(o.name, r.out, r.preset))}</code></p>")
    if o.seconds is not None:
        when = "this run" if o.status in ("ok", "failed") and stamp.get("finished", "") >= r.started else \
            f"an earlier run, finished {stamp.get('finished', '?')}"
        resumed = " (continued an interrupted run)" if stamp.get("resumed") else ""
        host = "the machine of this run (above)" if stamp.get("machine") == r.machine else \
            _machine(stamp.get("machine"))
        text.append(f"<p>Time: <b>{_seconds(o.seconds)}</b> wall, in {_e(when)}{resumed}; machine: {host}</p>")
    body = "\n".join(text)
    figures = f'\n<div class="figures">{figures}</div>' if figures else ""
    wide = f'\n<div class="wide">{wide}</div>' if wide else ""
    return f'{head}<div class="row">\n<div class="text">\n{body}\n</div>{figures}\n</div>{wide}\n</section>'



def _claim(name: str) -> str:
    try:
        return import_module(module_name(name)).CLAIM
    except Exception as e:  # noqa: BLE001 - a module that does not import still gets its section
        return f"(the claim could not be read: {type(e).__name__}: {e})"


def figure_files(d: Path) -> list[str]:
    """The PNG figures of an experiment: those its summary.md shows, in that order, else every PNG in `d`."""
    summary = d / "summary.md"
    named: list[str] = []
    if summary.is_file():
        for f in re.findall(r"!\[[^\]]*\]\(([^)\s]+\.png)\)", summary.read_text(encoding="utf-8")):
            if f not in named and (d / f).is_file() and "/" not in f:
                named.append(f)
    return named or sorted(p.name for p in d.glob("*.png"))


def _figure(path: Path) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return (f'<figure><img src="data:image/png;base64,{data}" alt="{_e(path.name)}">'
            f"<figcaption>{_e(path.name)}</figcaption></figure>")


def _metrics_tables(metrics: dict) -> tuple[str, str]:
    """The scalar metrics (lists shortened) as one table; each list-of-rows metric as a table of its own."""
    rows, tables = [], []
    for key, value in metrics.items():
        if key in HIDDEN or _beside_its_mean(key, metrics):
            continue
        if _is_rows(value):
            tables.append(f"<p><b>{_e(key)}</b></p>{_rows_table(value)}")
        else:
            rows.append(f'<tr><td>{_e(key)}</td><td class="num">{_e(with_interval(metrics, key))}</td></tr>')
    table = f'<table class="metrics"><tr><th>metric</th><th>value</th></tr>{"".join(rows)}</table>' if rows else ""
    return table, "".join(tables)


def _beside_its_mean(key: str, metrics: dict) -> bool:
    """`M_seeds` and `M_ci95` of a scalar `M` over seeds: shown in M's row (`with_interval`), not in rows of
    their own."""
    for suffix in ("_seeds", "_ci95"):
        mean = key.removesuffix(suffix)
        if key.endswith(suffix) and isinstance(metrics.get(mean), int | float) and not isinstance(metrics[mean], bool):
            return True
    return False


def with_interval(metrics: dict, key: str) -> str:
    """Metric `key` formatted, and for a mean over seeds its 95% interval and the seeds' values beside it:
    `0.56 ± 0.17 [0.39, 0.73] (seeds 0.63, 0.555, 0.495)`."""
    text = format_value(metrics[key], key)
    ci, seeds = metrics.get(f"{key}_ci95"), metrics.get(f"{key}_seeds")
    if isinstance(ci, list) and len(ci) == 2 and all(isinstance(x, int | float) for x in ci):
        text += f" ± {format_value((ci[1] - ci[0]) / 2)} [{format_value(ci[0])}, {format_value(ci[1])}]"
    if isinstance(seeds, list) and seeds and isinstance(metrics[key], int | float):
        text += f" (seeds {', '.join(format_value(x) for x in seeds)})"
    return text


def _is_rows(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _rows_table(rows: list[dict]) -> str:
    cols: list[str] = []
    for row in rows:
        cols += [k for k in row if k not in cols]
    head = "".join(f"<th>{_e(c)}</th>" for c in cols)
    body = "".join("<tr>" + "".join(f'<td class="num">{_e(format_value(row.get(c, ""), c))}</td>' for c in cols)
                   + "</tr>" for row in rows[:ROWS_SHOWN])
    more = f'<p class="muted">({len(rows) - ROWS_SHOWN} more rows in metrics.json)</p>' \
        if len(rows) > ROWS_SHOWN else ""
    return f"<table><tr>{head}</tr>{body}</table>{more}"


def format_value(v: Any, key: str = "") -> str:
    """A metric as a short string: floats to 4 significant digits, seconds to 0.1 s, long lists shortened."""
    if isinstance(v, bool) or v is None:
        return str(v).lower() if isinstance(v, bool) else "-"
    if isinstance(v, float):
        if key.endswith("_seconds"):
            return f"{v:.1f} s"
        return f"{v:.4g}" if math.isfinite(v) else str(v)
    if isinstance(v, int | str):
        return str(v)
    if isinstance(v, list):
        if len(v) <= LIST_SHOWN:
            return "[" + ", ".join(format_value(x) for x in v) + "]"
        shown = [format_value(x) for x in v[:3]] + ["…"] + [format_value(x) for x in v[-2:]]
        return "[" + ", ".join(shown) + f"] ({len(v)} values)"
    if isinstance(v, dict):
        return ", ".join(f"{k}: {format_value(x, str(k))}" for k, x in v.items())
    return str(v)


# --- small pieces ---------------------------------------------------------------------------------------------


def _read_json(path: Path) -> dict:
    try:
        value = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return value if isinstance(value, dict) else {}


def _details(summary: str, text: str) -> str:
    return f"<details><summary>{_e(summary)}</summary><pre>{_e(text)}</pre></details>"


def _status(status: str) -> str:
    return f'<span class="status status-{status.replace(" ", "-")}">{_e(status)}</span>'


def _seconds(s: float | None) -> str:
    if s is None:
        return "-"
    return f"{s:.1f} s" if s < 120 else f"{s / 60:.1f} min"


def _anchor(name: str) -> str:
    return f"exp-{name}"


def _e(s: Any) -> str:
    return html.escape(str(s), quote=True)

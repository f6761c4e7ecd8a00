"""The `home-clusters` runs of several homes and seeds as one table: each home's headline numbers over its seeds.

    python scripts/home_table.py RUN_DIR ... [--json]

RUN_DIR: the `--out` of a `home-clusters` run (its metrics.json and home.json). Runs are grouped by the home file
they ran on (home.json; the built-in home when it names none); each group's seeds must be distinct and share one
config apart from `train.seed` and `train.threads` (a key one run lacks, added since, is not compared), or the
script stops and names the run and the key. For each home: the number of
seeds, and for `ari`, `room_accuracy`, the next frame's margin over copying the last one (`psnr_causal -
psnr_copy_last_frame`, dB) and the k = 5 rollout's (`rollout_psnr["5"] - rollout_psnr_copy["5"]`): the mean and
the 95% interval over the seeds (`apclab.experiments.seeds.interval`, Student's t; none for one seed), beside
the no-model baselines on the same episodes (5-NN and KMeans on the raw colour histogram and the raw first
frame: the best of the two) and how many seeds met every bar (`meets_bars`). Prints a markdown table, or with
--json one object per home with every seed's values.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from apclab.experiments.seeds import interval

# Which homes settings were chosen on (docs/experiments/home-clusters.md): the others are test homes.
VALIDATION = {"built-in", "annex", "townhouse"}


def _home(run: Path) -> str:
    path = json.loads((run / "home.json").read_text()).get("home")
    return "built-in" if path in (None, "builtin") else Path(path).name.removesuffix(".home.toml")


def _values(m: dict) -> dict[str, float]:
    return {
        "ari": m["ari"],
        "room_accuracy": m["room_accuracy"],
        "next_frame_margin_db": m["psnr_causal"] - m["psnr_copy_last_frame"],
        "rollout_5_margin_db": m["rollout_psnr"]["5"] - m["rollout_psnr_copy"]["5"],
        "raw_room_accuracy": max(m["room_accuracy_raw_colours"], m["room_accuracy_raw_first_frame"]),
        "raw_ari": max(m["ari_raw_colours"], m["ari_raw_first_frame"]),
        "meets_bars": float(bool(m["meets_bars"])),
    }


def _differs(a: dict, b: dict, where: str = "") -> str | None:
    """The first config key whose values differ, apart from the seed and the thread count; a key only one of
    the two has (added to the config after the other run) is not compared."""
    for key in a.keys() & b.keys():
        name = where + key
        if name in ("train.seed", "train.threads"):
            continue
        if isinstance(a[key], dict) and isinstance(b[key], dict):
            found = _differs(a[key], b[key], name + ".")
            if found:
                return found
        elif a[key] != b[key]:
            return name
    return None


def homes(runs: list[Path]) -> dict[str, dict]:
    """Each home's seeds and, per value, its seeds' list, mean and interval."""
    groups: dict[str, list[tuple[int, dict, Path]]] = {}
    for run in runs:
        m = json.loads((run / "metrics.json").read_text())
        groups.setdefault(_home(run), []).append((m["config"]["train"]["seed"], m, run))
    out = {}
    for home, members in groups.items():
        members.sort(key=lambda x: x[0])
        seeds = [s for s, _, _ in members]
        if len(set(seeds)) < len(seeds):
            sys.exit(f"home_table.py: {home}: seed {seeds} given twice")
        for _, m, run in members[1:]:
            key = _differs(members[0][1]["config"], m["config"])
            if key:
                sys.exit(f"home_table.py: {run}: {key} differs from {members[0][2]}'s (only train.seed may)")
        per = [_values(m) for _, m, _ in members]
        row: dict = {"home": home, "role": "validation" if home in VALIDATION else "test", "seeds": seeds,
                     "runs": [str(r) for _, _, r in members]}
        for key in per[0]:
            vals = [p[key] for p in per]
            row[key] = {"mean": sum(vals) / len(vals), "seeds": vals, "ci95": interval(vals)}
        out[home] = row
    return out


def _cell(v: dict, digits: int, signed: bool = False) -> str:
    f = f"{{:{'+' if signed else ''}.{digits}f}}"
    text = f.format(v["mean"])
    if v["ci95"] is not None:
        text += " [" + ", ".join(f.format(x) for x in v["ci95"]) + "]"
    return text


def table(rows: dict[str, dict]) -> str:
    lines = ["| home | seeds | `ari` | no model | `room_accuracy` | no model | next frame over copying, dB | "
             "k = 5 over copying, dB | every bar |",
             "|---|---|---|---|---|---|---|---|---|"]
    order = sorted(rows.values(), key=lambda r: (r["role"] != "validation", r["home"]))
    for r in order:
        met = int(sum(r["meets_bars"]["seeds"]))
        lines.append(
            f"| {r['home']} ({r['role']}) | {len(r['seeds'])} | {_cell(r['ari'], 3)} | {r['raw_ari']['mean']:.3f} | "
            f"{_cell(r['room_accuracy'], 3)} | {r['raw_room_accuracy']['mean']:.3f} | "
            f"{_cell(r['next_frame_margin_db'], 2, True)} | {_cell(r['rollout_5_margin_db'], 2, True)} | "
            f"{met} of {len(r['seeds'])} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path, metavar="RUN_DIR")
    ap.add_argument("--json", action="store_true", help="one JSON object per home instead of the table")
    args = ap.parse_args()
    for run in args.runs:
        for name in ("metrics.json", "home.json"):
            if not (run / name).is_file():
                sys.exit(f"home_table.py: {run}: no {name} (not a finished home-clusters run)")
    rows = homes(args.runs)
    if args.json:
        for r in rows.values():
            print(json.dumps(r))
    else:
        print(table(rows))


if __name__ == "__main__":
    main()

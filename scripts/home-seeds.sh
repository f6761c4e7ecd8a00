#!/usr/bin/env bash
# home-clusters over training seeds, two at a time with one torch thread each (on 2 cores, 1.85 updates/s each
# against about 3 for one run with both threads), every seed on the same collected episodes.
# Usage: bash scripts/home-seeds.sh HOME OUTDIR [SEEDS]     HOME: a home file or `builtin`; SEEDS default "0 1 2"
#   e.g. bash scripts/home-seeds.sh examples/cottage.home.toml runs/cottage      (about 50 minutes on 2 cores)
# Seed K runs `apclab experiment home-clusters --set train.seed=K` into OUTDIR/seed-K (what `--seeds N` runs one
# after another); the first seed collects the episodes and the others read them (OUTDIR/seed-K/data is a link).
# OUTDIR/metrics.json: every headline metric as its mean over the seeds with `_seeds` and `_ci95` beside it
# (`apclab.experiments.seeds.aggregate`, as `--seeds` writes it), plus `psnr_causal_minus_copy` and, per k,
# `rollout_minus_copy`: the bars' margins, seed by seed. EXTRA="--preset debug" (or more --set) is passed on.
set -euo pipefail
home=${1:?usage: home-seeds.sh HOME OUTDIR [SEEDS]}
out=${2:?usage: home-seeds.sh HOME OUTDIR [SEEDS]}
read -r -a seeds <<< "${3:-0 1 2}"
A=${APCLAB:-.venv/bin/apclab}
PY=${PYTHON:-$(dirname "$A")/python}
mkdir -p "$out"
run() {  # seed: the experiment into OUTDIR/seed-K, its log beside it
  OMP_NUM_THREADS=1 "$A" experiment home-clusters --out "$out/seed-$1" --set "exp.home=$home" \
    --set "train.seed=$1" ${EXTRA:-} > "$out/seed-$1.log" 2>&1
}
first=${seeds[0]}
run "$first" &
pids=($!)
until grep -q "training the image model" "$out/seed-$first.log" 2>/dev/null; do  # its episodes are collected
  kill -0 "${pids[0]}" 2>/dev/null || { wait "${pids[0]}"; exit 1; }
  sleep 5
done
for k in "${seeds[@]:1}"; do
  mkdir -p "$out/seed-$k"
  ln -sfn "$(cd "$out/seed-$first" && pwd)/data" "$out/seed-$k/data"
  if (( ${#pids[@]} >= 2 )); then wait "${pids[0]}"; pids=("${pids[@]:1}"); fi  # two at a time
  run "$k" &
  pids+=($!)
done
for p in "${pids[@]}"; do wait "$p"; done
"$PY" - "$out" "${seeds[@]}" <<'PY'
import json
import sys
from pathlib import Path

from apclab.experiments.seeds import aggregate, interval

out, seeds = Path(sys.argv[1]), sys.argv[2:]
per = [json.loads((out / f"seed-{k}" / "metrics.json").read_text()) for k in seeds]
agg = aggregate(per)
gap = [m["psnr_causal"] - m["psnr_copy_last_frame"] for m in per]
agg.update({"psnr_causal_minus_copy": sum(gap) / len(gap), "psnr_causal_minus_copy_seeds": gap,
            "psnr_causal_minus_copy_ci95": interval(gap), "seed_dirs": [f"seed-{k}" for k in seeds]})
roll = {k: [m["rollout_psnr"][k] - m["rollout_psnr_copy"][k] for m in per] for k in per[0]["rollout_psnr"]}
agg["rollout_minus_copy_seeds"] = roll
agg["rollout_minus_copy_ci95"] = {k: interval(v) for k, v in roll.items()}
(out / "metrics.json").write_text(json.dumps(agg, indent=1))
for key in ("ari", "room_accuracy", "psnr_causal", "psnr_copy_last_frame", "psnr_causal_minus_copy"):
    print(f"{key}: {agg[key]:.3f} seeds {[round(v, 3) for v in agg[key + '_seeds']]} ci95 {agg[key + '_ci95']}")
print("meets_bars on every seed:", agg["meets_bars"], agg["meets_bars_seeds"])
PY

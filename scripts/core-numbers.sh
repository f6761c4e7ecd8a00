#!/usr/bin/env bash
# The numbers of docs/core.md: collect -> train (small preset) -> evaluate, as a user would run them.
# Held-out walks: validation (seed 2, the walks the small preset was chosen on) and test (seed 5, no choice saw
# them); evaluate scores the test walks and prints the validation ones beside them as val_*.
# Usage: bash scripts/core-numbers.sh [OUTDIR] [RUN ...]   (RUN: builtin-basis builtin-rnn builtin-patch
# office-basis minigrid; default all, about 12 minutes on 2 AMD EPYC cores)
# SEEDS="0 1 2" trains each RUN once per training seed K (train.seed = K; the walks are the same), into
# OUTDIR/RUN (K = 0) and OUTDIR/RUN-seedK, and writes OUTDIR/seeds.json: each RUN's metrics as their mean over
# the seeds with the per-seed values and the 95% interval (`apclab.experiments.seeds.aggregate`).
set -euo pipefail
out=${1:-runs/core}
mkdir -p "$out"
A=${APCLAB:-.venv/bin/apclab}
shift || true
want=" ${*:-builtin-basis builtin-rnn builtin-patch office-basis minigrid} "
seeds=${SEEDS:-0}
run() {  # name, data prefix, extra train args...
  local name=$1 d=$2; shift 2
  [[ $want == *" $name "* ]] || return 0
  local k dir t0 secs
  for k in $seeds; do
    dir="$out/$name"; [[ $k == 0 ]] || dir="$out/$name-seed$k"
    t0=$SECONDS
    $A train --data "$d-train.npz" --preset small --out "$dir" --set "train.seed=$k" "$@" 2>/dev/null
    secs=$((SECONDS - t0))
    $A evaluate --run "$dir" --data "$d-test.npz" --val-data "$d-val.npz" --json | python3 -c "import json,sys; \
m=json.load(sys.stdin); m['train_seconds']=$secs; m['train_seed']=$k; print(json.dumps({'$name': m}))" \
      | tee -a "$out/results.jsonl"
  done
}
walks() {  # data prefix, training walks, held-out walks, collect args...
  local d=$1 n=$2 m=$3; shift 3
  $A collect "$@" --episodes "$n" --seed 1 --force --out "$d-train.npz" 2>/dev/null
  $A collect "$@" --episodes "$m" --seed 2 --force --out "$d-val.npz" 2>/dev/null
  $A collect "$@" --episodes "$m" --seed 5 --force --out "$d-test.npz" 2>/dev/null
}
: > "$out/results.jsonl"
if [[ $want == *" builtin-basis "* || $want == *" builtin-rnn "* ]]; then walks "$out/builtin" 20000 2000 --length 15; fi
run builtin-basis "$out/builtin"
run builtin-rnn "$out/builtin" --set model.variant=rnn
if [[ $want == *" builtin-patch "* ]]; then walks "$out/patch" 20000 2000 --obs patch --length 15; fi
run builtin-patch "$out/patch"
if [[ $want == *" office-basis "* ]]; then walks "$out/office" 20000 2000 --rooms examples/office.rooms --length 15; fi
run office-basis "$out/office"
if [[ $want == *" minigrid "* ]]; then
  walks "$out/minigrid" 4000 400 --gym-env MiniGrid-Empty-5x5-v0 --gym-env MiniGrid-FourRooms-v0 --length 10
fi
run minigrid "$out/minigrid" --set train.episodes=32000
if [[ $seeds != 0 ]]; then  # every RUN over its seeds, as the experiments' --seeds aggregate them
  ${PYTHON:-$(dirname "$A")/python} - "$out" <<'PY'
import json, sys
from collections import defaultdict
from pathlib import Path
from apclab.experiments.seeds import aggregate
out = Path(sys.argv[1])
runs = defaultdict(list)
for line in (out / "results.jsonl").read_text().splitlines():
    (name, m), = json.loads(line).items()
    runs[name].append(m)
summary = {name: {**aggregate([{k: v for k, v in m.items() if k != "train_seed"} for m in ms]),
                  "train_seeds": [m["train_seed"] for m in ms]} for name, ms in runs.items()}
(out / "seeds.json").write_text(json.dumps(summary, indent=1))
for name, m in summary.items():
    print(name, {k: round(m[k], 4) for k in ("room_accuracy", "next_state_accuracy", "ari") if k in m},
          {k: m.get(f"{k}_ci95") for k in ("room_accuracy", "next_state_accuracy")})
PY
fi

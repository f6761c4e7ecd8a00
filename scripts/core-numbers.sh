#!/usr/bin/env bash
# The numbers of docs/core.md: collect -> train (small preset) -> evaluate, as a user would run them.
# Usage: bash scripts/core-numbers.sh [OUTDIR]   (about 12 minutes on 2 CPU cores)
set -euo pipefail
out=${1:-runs/core}
mkdir -p "$out"
A=${APCLAB:-.venv/bin/apclab}
run() {  # name, train-data, test-data, extra train args...
  local name=$1 tr=$2 te=$3; shift 3
  local t0=$SECONDS
  $A train --data "$tr" --preset small --out "$out/$name" "$@" 2>/dev/null
  local secs=$((SECONDS - t0))
  $A evaluate --run "$out/$name" --data "$te" --json | python3 -c "import json,sys; m=json.load(sys.stdin); \
m['train_seconds']=$secs; print(json.dumps({'$name': m}))" | tee -a "$out/results.jsonl"
}
: > "$out/results.jsonl"
$A collect --episodes 20000 --length 15 --seed 1 --force --out "$out/builtin-train.npz"
$A collect --episodes 2000 --length 15 --seed 2 --force --out "$out/builtin-test.npz"
run builtin-basis "$out/builtin-train.npz" "$out/builtin-test.npz"
run builtin-rnn "$out/builtin-train.npz" "$out/builtin-test.npz" --set model.variant=rnn
$A collect --obs patch --episodes 20000 --length 15 --seed 1 --force --out "$out/patch-train.npz"
$A collect --obs patch --episodes 2000 --length 15 --seed 2 --force --out "$out/patch-test.npz"
run builtin-patch "$out/patch-train.npz" "$out/patch-test.npz"
$A collect --rooms examples/office.rooms --episodes 20000 --length 15 --seed 1 --force --out "$out/office-train.npz"
$A collect --rooms examples/office.rooms --episodes 2000 --length 15 --seed 2 --force --out "$out/office-test.npz"
run office-basis "$out/office-train.npz" "$out/office-test.npz"
$A collect --gym-env MiniGrid-Empty-5x5-v0 --gym-env MiniGrid-FourRooms-v0 --episodes 4000 --length 10 --seed 1 \
  --force --out "$out/minigrid-train.npz" 2>/dev/null
$A collect --gym-env MiniGrid-Empty-5x5-v0 --gym-env MiniGrid-FourRooms-v0 --episodes 400 --length 10 --seed 2 \
  --force --out "$out/minigrid-test.npz" 2>/dev/null
run minigrid "$out/minigrid-train.npz" "$out/minigrid-test.npz" --set train.episodes=32000

#!/usr/bin/env bash
# The external-environments tables of docs/core.md: Gymnasium envs nobody in this project wrote, one context per
# env id, collect -> train (small preset) -> evaluate on held-out walks (another seed), as a user would run them.
# MiniGrid views one-hot (collect's default --gym-encoding): 980 values a view, too many for the basis variant's
# K x A x n x n matrices (0.86 GB at K = 32), so the embedding-RNN variant (eq. 11-13) learns them.
# MiniWorld envs are image contexts: collect writes a frames dataset (64x64 RGB-D), the image model learns it.
# `minigrid-basis`: the same five envs learnt by the basis variant (eq. 8-10) at K = 4 (4 x 7 x 980 x 980
# matrices, 108 MB; fixed before any run, nothing tuned), scored on the test walks with validation walks
# (seed 3) beside them.
# `minigrid-identity`: the same, M_k started at the identity (model.basis_init = identity).
# Usage: bash scripts/external-envs.sh [OUTDIR] [minigrid|minigrid-basis|minigrid-identity|miniworld|all]
#   (minigrid about 13 minutes on 2 Xeon cores; miniworld about 2 hours, most of it evaluate)
set -euo pipefail
out=${1:-runs/external}
part=${2:-all}
mkdir -p "$out"
A=${APCLAB:-.venv/bin/apclab}

if [[ $part == minigrid || $part == all ]]; then
MINIGRID=(MiniGrid-Empty-8x8-v0 MiniGrid-FourRooms-v0 MiniGrid-DoorKey-8x8-v0 MiniGrid-LavaGapS7-v0
          MiniGrid-SimpleCrossingS9N1-v0)
ids=()
for e in "${MINIGRID[@]}"; do ids+=(--gym-env "$e"); done
t0=$SECONDS
$A collect "${ids[@]}" --episodes 5000 --length 10 --seed 1 --force --out "$out/minigrid5-train.npz" 2>/dev/null
$A collect "${ids[@]}" --episodes 1000 --length 10 --seed 2 --force --out "$out/minigrid5-test.npz" 2>/dev/null
collect_s=$((SECONDS - t0))
t0=$SECONDS
$A train --data "$out/minigrid5-train.npz" --preset small --set model.variant=rnn --set train.episodes=40000 \
  --out "$out/minigrid5" 2>/dev/null
train_s=$((SECONDS - t0))
$A evaluate --run "$out/minigrid5" --data "$out/minigrid5-test.npz" --json | python3 -c "import json,sys; \
m=json.load(sys.stdin); m['collect_seconds']=$collect_s; m['train_seconds']=$train_s; \
print(json.dumps({'minigrid5': m}))" | tee -a "$out/results.jsonl"
fi

if [[ $part == minigrid-basis || $part == all ]]; then
ids=()
for e in MiniGrid-Empty-8x8-v0 MiniGrid-FourRooms-v0 MiniGrid-DoorKey-8x8-v0 MiniGrid-LavaGapS7-v0 \
         MiniGrid-SimpleCrossingS9N1-v0; do ids+=(--gym-env "$e"); done
t0=$SECONDS
for split in train:5000:1 val:1000:3 test:1000:2; do
  IFS=: read -r name n seed <<< "$split"
  [[ -f "$out/minigrid5-$name.npz" ]] || \
    $A collect "${ids[@]}" --episodes "$n" --length 10 --seed "$seed" --out "$out/minigrid5-$name.npz" 2>/dev/null
done
collect_s=$((SECONDS - t0))
t0=$SECONDS
$A train --data "$out/minigrid5-train.npz" --preset small --set model.n_basis=4 --set train.episodes=40000 \
  --out "$out/minigrid5-basis" 2>/dev/null
train_s=$((SECONDS - t0))
$A evaluate --run "$out/minigrid5-basis" --data "$out/minigrid5-test.npz" --val-data "$out/minigrid5-val.npz" --json \
  | python3 -c "import json,sys; m=json.load(sys.stdin); m['collect_seconds']=$collect_s; \
m['train_seconds']=$train_s; print(json.dumps({'minigrid5-basis': m}))" | tee -a "$out/results.jsonl"
fi

if [[ $part == minigrid-identity || $part == all ]]; then
# the basis variant as minigrid-basis, its matrices started at the identity (model.basis_init = identity: the
# untrained mixture copies the view), scored with the same validation walks beside the test walks; one training
# run per seed of SEEDS (default 0; the docs' table: SEEDS="0 1 2")
[[ -f "$out/minigrid5-train.npz" && -f "$out/minigrid5-val.npz" && -f "$out/minigrid5-test.npz" ]] || \
  { echo "run the minigrid-basis part first (its walks)" >&2; exit 2; }
for seed in ${SEEDS:-0}; do
  run="$out/minigrid5-identity"; [[ $seed == 0 ]] || run="$run-seed$seed"
  t0=$SECONDS
  $A train --data "$out/minigrid5-train.npz" --preset small --set model.n_basis=4 --set model.basis_init=identity \
    --set train.episodes=40000 --seed "$seed" --out "$run" 2>/dev/null
  train_s=$((SECONDS - t0))
  $A evaluate --run "$run" --data "$out/minigrid5-test.npz" --val-data "$out/minigrid5-val.npz" --json \
    | python3 -c "import json,sys; m=json.load(sys.stdin); m['train_seconds']=$train_s; m['seed']=$seed; \
print(json.dumps({'minigrid5-identity': m}))" | tee -a "$out/results.jsonl"
done
fi

if [[ $part == miniworld || $part == all ]]; then
MINIWORLD=(MiniWorld-OneRoom-v0 MiniWorld-Hallway-v0 MiniWorld-FourRooms-v0 MiniWorld-TMaze-v0
           MiniWorld-Sidewalk-v0)
ids=()
for e in "${MINIWORLD[@]}"; do ids+=(--gym-env "$e"); done
rm -rf "$out/miniworld5-train.frames" "$out/miniworld5-test.frames"
t0=$SECONDS
$A collect "${ids[@]}" --episodes 1500 --length 10 --seed 1 --out "$out/miniworld5-train.frames" 2>/dev/null
$A collect "${ids[@]}" --episodes 500 --length 10 --seed 2 --out "$out/miniworld5-test.frames" 2>/dev/null
collect_s=$((SECONDS - t0))
t0=$SECONDS
$A train --data "$out/miniworld5-train.frames" --preset small --out "$out/miniworld5" 2>/dev/null
train_s=$((SECONDS - t0))
$A evaluate --run "$out/miniworld5" --data "$out/miniworld5-test.frames" --json | python3 -c "import json,sys; \
m=json.load(sys.stdin); m['collect_seconds']=$collect_s; m['train_seconds']=$train_s; \
print(json.dumps({'miniworld5': m}))" | tee -a "$out/results.jsonl"
fi

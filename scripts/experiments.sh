#!/usr/bin/env bash
# Run every gridworld experiment with its default preset into OUTDIR/<name>; prints each one's time.
set -euo pipefail
out=${1:-runs/experiments}
shift || true
A=${APCLAB:-.venv/bin/apclab}
for name in ${EXPERIMENTS:-clusters inference-trajectories one-shot zero-shot-transfer sweep-length sweep-dim variants}; do
  t0=$SECONDS
  $A experiment "$name" --out "$out/$name" "$@" 2>/dev/null | tail -1
  echo "$name: $((SECONDS - t0)) s"
done

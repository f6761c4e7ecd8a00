#!/usr/bin/env bash
# The image model's `paper` preset (64x64 RGB-D, ResNet-18 widths: 64 channels, 2 blocks per stage, s_t of 256)
# on one CUDA GPU: collect the home's episodes, train, evaluate, in under 10 minutes; writes DIR/metrics.json.
#
#   bash scripts/gpu-paper.sh [DIR] [HOME]        # DIR: runs/gpu-paper; HOME: builtin or a home file
#
# EPOCHS (default 20; the paper trains 500, far past a 10-minute budget) and WORKERS (collection processes,
# default 8) may be set in the environment. Training runs under bf16 autocast with 4 DataLoader workers
# reading the next minibatches. The lower level reads depth, s2 pools by max and the VICReg term is on (weight
# 16), as in the `small` preset (docs/experiments/home-clusters.md says why). Needs a CUDA build of torch
# and headless OpenGL (EGL).
set -euo pipefail
DIR=${1:-runs/gpu-paper}
HOME_FILE=${2:-builtin}
BIN=${BIN:-.venv/bin}
"$BIN/python" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 'gpu-paper: no CUDA device (torch ' + torch.__version__ + ')')"
exec "$BIN/apclab" experiment home-clusters --preset paper --out "$DIR" \
  --set exp.home="$HOME_FILE" --set exp.device=cuda --set exp.workers="${WORKERS:-8}" \
  --set vision.epochs="${EPOCHS:-20}" --set vision.bf16=true --set vision.loader_workers=4 \
  --set vision.lower_input=depth --set vision.context_pool=max --set vision.vicreg_weight=16

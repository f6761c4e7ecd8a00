#!/usr/bin/env bash
# The wheel outside the repository: build it, install it into a fresh venv, and from an empty directory run
# `apclab --version`, `apclab demo --preset debug` and `apclab reproduce --preset debug --only clusters` (the
# README's library example runs in tests/test_readme.py). .ci/run calls it after `make test`; it needs its .venv.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
"$root/.venv/bin/python" -m build --wheel --no-isolation --outdir "$work/dist" "$root" >/dev/null
rm -rf "$root/build"
python3 -m venv "$work/venv"
"$work/venv/bin/pip" install --quiet --upgrade pip
"$work/venv/bin/pip" install --quiet torch==2.13.0  # the CPU build (README: installation)
"$work/venv/bin/pip" install --quiet "$work"/dist/apclab-*.whl
mkdir "$work/empty"
cd "$work/empty"
A="$work/venv/bin/apclab"
test "$("$A" --version)" = "apclab $("$root/.venv/bin/python" -c 'import apclab; print(apclab.__version__)')"
"$A" demo --preset debug --out demo >/dev/null
test -s demo/metrics.json && test -s demo/s2_pca.png
"$A" reproduce --preset debug --only clusters --out repro >/dev/null 2>&1
grep -q '"status": "ok"' repro/clusters/stamp.json
echo "wheel: installed in a fresh venv; --version, demo and reproduce --only clusters ran from an empty directory"

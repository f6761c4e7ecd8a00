#!/usr/bin/env bash
# The wheel outside the repository: build it, install it into a fresh venv, and from an empty directory run
# `apclab --version`, `apclab demo --preset debug`, `apclab reproduce --preset debug --only clusters` and the
# README's library example (debug preset). .ci/run calls it after `make test`; it needs `make test`'s .venv.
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
"$work/venv/bin/python" - "$root/README.md" <<'PY'
import re, sys
text = open(sys.argv[1]).read()
code = re.search(r"```python\n(.*?)```", text[text.index("## The library"):], re.S).group(1)
exec(compile(code.replace('preset("small")', 'preset("debug")'), "README.md", "exec"), {"__name__": "__main__"})
PY
echo "wheel: installed in a fresh venv, demo, reproduce --only clusters and the README example ran from an empty directory"

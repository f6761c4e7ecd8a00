"""The report in a real browser: headless Chromium (Debian's `chromium`, which `.ci/run` installs) opens the
`index.html` of a debug-preset `reproduce` of three quick experiments, every image must have decoded
(`naturalWidth > 0`) and every experiment's section must be there; a screenshot is saved beside it
(`<pytest tmp>/test_report_in_headless_chromi0/report.png`). Skipped, with the reason, where chromium is not
installed.

Chromium runs with a fresh profile and no network features (no sync, no component updates, no background
networking, no QUIC); the report needs none: its figures are `data:` URIs.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

from apclab import reproduce as rep
from apclab.experiments import EXPERIMENTS
from apclab.reproduce.report import figure_files

pytestmark = pytest.mark.filterwarnings("ignore::FutureWarning")

CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").is_file() else None)
QUICK = ["one-shot", "sweep-length", "zero-shot-transfer"]
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync", "--hide-scrollbars"]
# Added to a copy of the report only: once the page has loaded, mark <body> with how many images decoded. (A PNG
# cut short still decodes, partly, in a browser: test_reproduce checks that each embedded image is its whole file.)
CHECK = """<script>
window.addEventListener("load", () => {  // synchronous: at "load" every image has loaded or failed
  const imgs = Array.from(document.images);
  const decoded = imgs.filter(i => i.complete && i.naturalWidth > 0).length;
  document.body.setAttribute("data-images-loaded", decoded + "/" + imgs.length);
});
</script>"""


def _chromium(*args: str) -> subprocess.CompletedProcess:
    with tempfile.TemporaryDirectory() as profile:
        return subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={profile}", *args], capture_output=True,
                              text=True, timeout=120)


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install -y chromium; .ci/run "
                    "installs it)")
def test_report_in_headless_chromium(tmp_path):
    out = tmp_path / "out"
    rep.reproduce(out, "debug", QUICK)
    report = out / "index.html"
    checked = tmp_path / "checked.html"
    checked.write_text(report.read_text().replace("</body>", CHECK + "\n</body>"))

    dom = _chromium("--virtual-time-budget=10000", "--dump-dom", checked.as_uri())
    assert dom.returncode == 0, dom.stderr[-2000:]
    expected = sum(len(figure_files(out / n)) for n in QUICK)
    assert expected >= 3
    marker = re.search(r'<body[^>]*data-images-loaded="(\d+)/(\d+)"', dom.stdout)
    assert marker, "the page's load handler did not run"
    assert marker.groups() == (str(expected), str(expected)), "an image did not load"
    sections = dict(re.findall(r'<section id="exp-[^"]+" class="experiment" data-experiment="([^"]+)" '
                               r'data-status="([^"]+)"', dom.stdout))
    assert sections == {n: ("ok" if n in QUICK else "not run") for n in EXPERIMENTS}

    shot = tmp_path / "report.png"
    run = _chromium("--window-size=1280,2600", f"--screenshot={shot}", report.as_uri())
    assert run.returncode == 0, run.stderr[-2000:]
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 50_000


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install -y chromium; .ci/run "
                    "installs it)")
def test_the_check_sees_a_broken_image(tmp_path):
    """The marker counts only images that decode: bytes that are no image are not counted (so the test above can
    fail)."""
    page = tmp_path / "p.html"
    good = (Path(__file__).parents[1] / "docs" / "img" / "demo_s2_pca.png").read_bytes()
    import base64

    uris = [base64.b64encode(b).decode() for b in (good, b"not a png", good[:16] + b"\0" * 64)]
    imgs = "".join(f'<img src="data:image/png;base64,{u}">' for u in uris)
    page.write_text(f"<!DOCTYPE html><html><body>{imgs}{CHECK}</body></html>")
    dom = _chromium("--virtual-time-budget=10000", "--dump-dom", page.as_uri())
    assert re.search(r'data-images-loaded="1/3"', dom.stdout), dom.stdout[:300]

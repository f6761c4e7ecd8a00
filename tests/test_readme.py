"""The README's library example runs as written, with the `debug` preset in place of `small` (seconds, not minutes)."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import pytest

README = Path(__file__).parents[1] / "README.md"

pytestmark = pytest.mark.filterwarnings("ignore::FutureWarning")


def readme_example() -> str:
    """The ```python block of the README's "The library" section."""
    text = README.read_text()
    section = text[text.index("## The library"):]
    match = re.search(r"```python\n(.*?)```", section, re.S)
    assert match, "the README's library section has no python example"
    return match.group(1)


def test_readme_example_runs_with_the_debug_preset(tmp_path, monkeypatch):
    code = readme_example()
    assert code.count('preset("small")') == 1
    monkeypatch.chdir(tmp_path)  # the example writes its run directory `run/` into the working directory
    namespace: dict = {}
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        exec(compile(code.replace('preset("small")', 'preset("debug")'), str(README), "exec"), namespace)
    cfg = namespace["cfg"]
    assert namespace["s2"].shape == (cfg.model.d,)  # s2 inferred online after the walk's 15 transitions
    assert (tmp_path / "run" / "checkpoints").is_dir()
    assert len(namespace["memory"].places) >= 2  # the exploration found rooms beyond the first
    assert namespace["plan"] is not None
    assert re.fullmatch(r"\d+ abstract actions, \d+ model evaluations, \d+ primitive steps, every subgoal "
                        r"reached: (True|False)\n", printed.getvalue()), printed.getvalue()

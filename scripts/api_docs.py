"""Build apclab's HTML API reference with pdoc: the public modules below, from their docstrings, into `site/api/`.

    python scripts/api_docs.py [OUT]        # `make docs`; OUT defaults to site/api

Exits 1, listing them, on any warning raised while pdoc imports the modules, reads their docstrings and type
annotations and renders the pages (an annotation it cannot resolve, a module it cannot import, a bad link), so
that CI keeps the reference clean. docs/api.md says what each module is for; tests/test_api_docs.py builds it.
"""

from __future__ import annotations

import re
import sys
import time
import warnings
from pathlib import Path

# The modules a user calls from Python (the README's library example, docs/, benchmarks/), one line each.
# Packages are documented as their own page only: their other submodules are not public API.
PUBLIC_MODULES: dict[str, str] = {
    "apclab": "the package: `__version__`, `ApclabError`, the Gymnasium ids `apclab/GridRoom-v0` and "
              "`apclab/GridWorld-v0`",
    "apclab.config": "frozen config dataclasses and the presets (`preset`, `parse_set`, `Config`, `InferenceConfig`)",
    "apclab.errors": "`ApclabError` (every bad input), `ApclabWarning`, `Interrupted`, `Stopped`",
    "apclab.envs.layouts": "rooms and world files (`load_rooms`, `load_world`, `select_rooms`, `Room`, `World`)",
    "apclab.envs.gridworld": "the vectorized gridworld (`Layout`) and its Gymnasium env (`GridEnv`)",
    "apclab.envs.context_goal": "a goal whose side depends on a room the observation does not show (`ContextGoalEnv`)",
    "apclab.envs.gym_adapter": "Gymnasium env ids as contexts as collection makes them (`make`, MiniGrid one-hot "
                               "views; `make_miniworld`)",
    "apclab.data": "the `.npz` dataset of random walks (`Dataset`)",
    "apclab.collect": "random walks from rooms, worlds, floors, Gymnasium envs and the 3D home (`rooms`, `world`, "
                      "`floors`, `gym`, `gym_frames`, `home`)",
    "apclab.models.apc": "the two-level APC world model (`APC`)",
    "apclab.models.abstract": "abstract actions, the subgoal policy and the abstract transition model f2 (`fit_f2`)",
    "apclab.inference": "`s2` from prediction errors: batched (`infer`, `S2Inference`) and online "
                        "(`OnlineInference`)",
    "apclab.training": "learning (eq. 1-4) into a run directory (`train`, `load_run`)",
    "apclab.evaluation": "the metrics of `apclab evaluate` (`evaluate`)",
    "apclab.agents.learn": "the subgoal policy, learned through the model (`learn_policy`)",
    "apclab.agents.hierarchy": "exploration and planning over abstract actions (`explore`, `Planner`)",
    "apclab.agents.options": "abstract actions learned as inferred `a2` (`OptionNet`, `infer_a2`, `fit_options`, "
                             "`OptionPlanner`)",
    "apclab.envs.building": "floors (worlds of one-cell rooms) and buildings of floors, one level up "
                            "(`random_floor`, `Building`)",
    "apclab.wrappers": "`S2Observation`: a Gymnasium wrapper that appends the online `s2` to each observation",
    "apclab.vision.frames": "the chunked frames dataset of the image model (`open_frames`, `frames_hash`)",
    "apclab.vision.training": "the image model's trainer (`train_vision`, `load_vision_run`)",
    "apclab.reproduce": "every paper experiment and the HTML report (`reproduce`)",
}

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "site" / "api"


def specs(modules: list[str]) -> list[str]:
    """pdoc module specs for exactly `modules`: pdoc adds every submodule of a package it is given, so each
    package is followed by a pattern that drops its submodules again (a later, listed submodule is added back)."""
    out: list[str] = []
    for name in sorted(modules, key=lambda m: m.count(".")):
        out += [name, "!" + re.escape(name) + r"\..*"]
    return out


def build(out: Path, modules: list[str] | None = None) -> list[str]:
    """Render the reference of `modules` (default: `PUBLIC_MODULES`) into `out`; returns every warning raised
    meanwhile, as `Category: message` lines (empty: a clean build)."""
    import pdoc
    import pdoc.render

    names = list(PUBLIC_MODULES) if modules is None else modules
    pdoc.render.configure(docformat="markdown", show_source=False, search=True,
                          footer_text=f"apclab API reference ({len(names)} public modules)")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pdoc.pdoc(*specs(names), output_directory=out)
    return [f"{w.category.__name__}: {w.message} ({w.filename}:{w.lineno})" for w in caught]


def main(argv: list[str]) -> int:
    """`api_docs.py [OUT]`: build into OUT (default site/api); 1 on any warning, 0 otherwise."""
    import argparse

    parser = argparse.ArgumentParser(prog="api_docs.py", description=__doc__.split("\n")[0])
    parser.add_argument("out", nargs="?", type=Path, default=DEFAULT_OUT, help="output folder (default site/api)")
    out = parser.parse_args(argv).out
    t0 = time.perf_counter()
    problems = build(out)
    seconds = time.perf_counter() - t0
    if problems:
        print(f"api-docs: {len(problems)} warning(s) while building the API reference:", file=sys.stderr)
        for p in problems:
            print(f"  {p}", file=sys.stderr)
        return 1
    print(f"api-docs: {len(PUBLIC_MODULES)} modules -> {out / 'index.html'} ({seconds:.1f} s, no warnings)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""The API reference (docs/api.md): every public function and method of the documented modules has complete type
annotations, and pdoc builds the reference of those modules without a warning."""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import tomllib
from functools import cached_property
from pathlib import Path
from types import ModuleType

import pytest

import apclab

ROOT = Path(__file__).resolve().parents[1]


def _script() -> ModuleType:
    spec = importlib.util.spec_from_file_location("api_docs", ROOT / "scripts" / "api_docs.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


API_DOCS = _script()
PUBLIC = list(API_DOCS.PUBLIC_MODULES)

# Public callables not yet annotated, each in a file another change owns at the moment. The test fails on any
# offender not listed here, and on an entry here that is annotated now (remove it then).
KNOWN_GAPS: set[str] = set()


def _public_members(mod: ModuleType) -> list[tuple[str, object]]:
    """What the module documents: its `__all__`, else the public names it defines itself."""
    names = getattr(mod, "__all__", None)
    if names is not None:
        return [(n, getattr(mod, n)) for n in names]
    return [(n, v) for n, v in vars(mod).items()
            if not n.startswith("_") and getattr(v, "__module__", None) == mod.__name__]


def _callables(mod: ModuleType) -> list[tuple[str, object, bool]]:
    """(qualified name, function, is __init__) of each public function and public method (properties' getters
    included) of each public class."""
    out: list[tuple[str, object, bool]] = []
    for name, obj in _public_members(mod):
        if inspect.isfunction(obj):
            out.append((f"{mod.__name__}.{name}", obj, False))
        elif inspect.isclass(obj):
            for attr, v in vars(obj).items():
                if attr.startswith("_") and attr != "__init__":
                    continue
                if isinstance(v, staticmethod | classmethod):
                    v = v.__func__
                elif isinstance(v, property):
                    v = v.fget
                elif isinstance(v, cached_property):
                    v = v.func
                if inspect.isfunction(v) and not (attr == "__init__" and "__create_fn__" in v.__qualname__):
                    out.append((f"{mod.__name__}.{name}.{attr}", v, attr == "__init__"))
    return out


def _missing(fn: object, is_init: bool) -> list[str]:
    """The parameters (not self or cls) without an annotation, and `return` if it has none (not asked of
    `__init__`, whose return is None by definition)."""
    sig = inspect.signature(fn)
    params = list(sig.parameters.values())
    if params and params[0].name in ("self", "cls"):
        params = params[1:]
    missing = [p.name for p in params if p.annotation is inspect.Parameter.empty]
    if not is_init and sig.return_annotation is inspect.Signature.empty:
        missing.append("return")
    return missing


def test_public_functions_are_annotated():
    found = set()
    checked = 0
    for name in PUBLIC:
        for qualname, fn, is_init in _callables(importlib.import_module(name)):
            checked += 1
            missing = _missing(fn, is_init)
            if missing:
                found.add(f"{qualname}: {', '.join(missing)}")
    assert checked > 100, f"only {checked} public callables found: the walk is broken"
    new, fixed = sorted(found - KNOWN_GAPS), sorted(KNOWN_GAPS - found)
    assert not new, "public callables missing type annotations:\n" + "\n".join(new)
    assert not fixed, "annotated now, remove from KNOWN_GAPS:\n" + "\n".join(fixed)


def test_annotation_walk_finds_offenders():
    """The check itself: a module with an unannotated parameter and return is reported."""
    mod = ModuleType("fake_api")

    def ok(x: int) -> int:
        return x

    def bad(x, *, y: int = 0, **kw):
        return x

    class Thing:
        def __init__(self, a: int):
            self.a = a

        def method(self, b):
            return b

        @property
        def value(self):
            return self.a

    for obj in (ok, bad, Thing):
        obj.__module__ = "fake_api"
        setattr(mod, obj.__name__, obj)
    found = {q: _missing(fn, init) for q, fn, init in _callables(mod) if _missing(fn, init)}
    assert found == {"fake_api.bad": ["x", "kw", "return"], "fake_api.Thing.method": ["b", "return"],
                     "fake_api.Thing.value": ["return"]}


@pytest.fixture(scope="module")
def built(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[str]]:
    out = tmp_path_factory.mktemp("api")
    return out, API_DOCS.build(out)


def test_docs_build_without_warnings(built: tuple[Path, list[str]]):
    _, problems = built
    assert not problems, "pdoc warned:\n" + "\n".join(problems)


def test_docs_pages(built: tuple[Path, list[str]]):
    out, _ = built
    assert (out / "index.html").is_file() and (out / "search.js").is_file()
    pages = {name: out / (name.replace(".", "/") + ".html") for name in PUBLIC}
    missing = [str(p) for p in pages.values() if not p.is_file()]
    assert not missing, f"module pages not written: {missing}"
    text = {name: p.read_text(encoding="utf-8") for name, p in pages.items()}
    for module, names in {
        "apclab.wrappers": ["S2Observation", "S2Observation.from_run"],
        "apclab.inference": ["OnlineInference", "OnlineInference.observe", "S2Inference"],
        "apclab.training": ["train", "load_run"],
        "apclab.agents.hierarchy": ["Planner", "Planner.plan", "explore", "OptionOutcome"],
        "apclab.config": ["preset", "InferenceConfig"],
        "apclab.collect": ["rooms", "gym"],
        "apclab.reproduce": ["reproduce"],
    }.items():
        for n in names:
            assert f'id="{n}"' in text[module], f"{n} is not documented on the page of {module}"
    # The package page lists (and links) every public module: pdoc shows a package's submodules only where its
    # __all__ names them, so apclab's docstring does.
    for name in PUBLIC[1:]:
        assert name.replace(".", "/") + ".html" in text["apclab"], f"apclab.html does not link {name}"
    # Submodules of a documented package are not public API and get no page.
    assert not (out / "apclab" / "reproduce" / "runner.html").exists()
    assert not (out / "apclab" / "experiments").exists()


def test_module_list_is_documented():
    doc = (ROOT / "docs" / "api.md").read_text(encoding="utf-8")
    assert "make docs" in doc and "site/api/index.html" in doc
    for name in PUBLIC:
        assert f"`{name}`" in doc, f"docs/api.md does not list {name}"
        assert name == "apclab" or f"`{name}`" in (apclab.__doc__ or ""), f"apclab's docstring does not list {name}"


def test_py_typed_ships():
    assert (ROOT / "src" / "apclab" / "py.typed").is_file()
    data = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    assert "py.typed" in data["tool"]["setuptools"]["package-data"]["apclab"]

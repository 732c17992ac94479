"""The documentation site (issue 17): tutorials run, public names documented, strict build.

* Every ```python block of each tutorial under docs/tutorials/ runs, in order,
  in one namespace per tutorial, in a temporary folder, with a *size knob*
  exactly like tests/test_readme.py's: literal sizes (seeds, optimiser steps)
  are replaced by small ones textually, and every replacement must match, so
  the table cannot rot. A tutorial that stops working fails CI.
* The python blocks of the other pages run too (but those of ``UNRUN_PAGES``).
* Every name in ``ibvs_jax.__all__`` has a docstring of its own, naming each of
  its arguments; the API reference's table lists every one of them.
* ``mkdocs build --strict`` succeeds (no broken link, anchor or reference) and
  takes well under a minute.

``python tests/test_docs.py docs/tutorials/NAME.md`` runs one tutorial at full
size in the current folder (what made the figures the tutorials show).
"""

from __future__ import annotations

import ast
import inspect
import os
import pathlib
import re
import subprocess
import sys
import time
import types

import pytest

from test_readme import python_blocks

ROOT = pathlib.Path(__file__).resolve().parents[1]
TUTORIAL_DIR = ROOT / "docs" / "tutorials"

#: tutorial → {full size: test size}. Each listed pattern must occur in that tutorial.
SIZE_KNOBS = {
    "quickstart.md": {"n_seeds=64": "n_seeds=2"},
    "tuning.md": {"steps=40": "steps=2", "n_seeds=16": "n_seeds=2", "val_seeds=32": "val_seeds=2",
                  "test_seeds=64": "test_seeds=2"},
    "monte_carlo.md": {"N_SEEDS = 64": "N_SEEDS = 2"},
}

#: Reference pages whose python blocks are not run here, with the reason. Every other page's
#: blocks run as written, in order, in one namespace per page (they are small).
UNRUN_PAGES = {
    "index.md": "the README's quick start, which tests/test_readme.py runs",
    "monte_carlo.md": "the calls of the README's quick start (monte_carlo, seed_keys, value_and_grad(loss))",
    "tuning.md": "tune(steps=100): the README's quick start runs the same call at 2 steps",
    "cluster.md": "calls made in several processes (10**6 seeds); tests/test_distributed.py runs them in two",
    "schedules.md": "two 60-step tunings on the full horizon (minutes); the schedules study makes the same calls "
                    "at the full level (python experiments/schedules.py)",
}

#: Arguments a public callable may leave undocumented, with the reason. Keep it empty.
UNDOCUMENTED_ARGS: dict = {}  # name -> arguments allowed without a mention in its docstring (none today)


def tutorial_blocks(page: str) -> list[tuple[int, str]]:
    return python_blocks((TUTORIAL_DIR / page).read_text())


def shrink(code: str, knob: dict[str, str]) -> str:
    for big, small in knob.items():
        code = code.replace(big, small)
    return code


def run_tutorial(page: str, knob: dict[str, str]) -> dict:
    """Execute the tutorial's python blocks in order in one namespace (in the current folder)."""
    ns = {"__name__": f"tutorial_{pathlib.Path(page).stem}"}
    for line, code in tutorial_blocks(page):
        exec(compile(shrink(code, knob), f"docs/tutorials/{page}:{line}", "exec"), ns)  # noqa: S102
    return ns


# --------------------------------------------------------------------------- tutorials


def test_every_tutorial_has_a_knob_that_matches():
    pages = sorted(p.name for p in TUTORIAL_DIR.glob("*.md"))
    assert pages == sorted(SIZE_KNOBS), "every tutorial needs a SIZE_KNOBS entry (and only tutorials)"
    for page, knob in SIZE_KNOBS.items():
        text = "\n".join(code for _, code in tutorial_blocks(page))
        assert text, f"{page} has no python block"
        unused = [k for k in knob if k not in text]
        assert not unused, f"SIZE_KNOBS[{page!r}] entries the tutorial no longer uses (update the table): {unused}"


@pytest.mark.tutorial  # in CI (the README test command); alone: pytest -m tutorial tests/test_docs.py
@pytest.mark.parametrize("page", sorted(SIZE_KNOBS))
def test_tutorial_runs(page, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the tutorials write their figures into the current folder
    import matplotlib.pyplot as plt

    t0 = time.perf_counter()
    try:
        run_tutorial(page, SIZE_KNOBS[page])
    finally:
        plt.close("all")
    print(f"{page}: {time.perf_counter() - t0:.1f} s at reduced size")
    figures = sorted(p.name for p in tmp_path.glob("*.png"))
    shown = re.findall(r"!\[[^\]]*\]\(\.\./img/tutorials/([^)]+)\)", (TUTORIAL_DIR / page).read_text())
    missing = [f for f in shown if f not in figures]
    assert not missing, f"{page} shows figures its code did not write: {missing}"


def _pages_with_blocks() -> list[str]:
    return sorted(p.name for p in (ROOT / "docs").glob("*.md") if python_blocks(p.read_text()))


def test_unrun_pages_have_blocks():
    stale = sorted(set(UNRUN_PAGES) - set(_pages_with_blocks()))
    assert not stale, f"UNRUN_PAGES lists pages without python blocks (remove them): {stale}"


@pytest.mark.parametrize("page", [p for p in _pages_with_blocks() if p not in UNRUN_PAGES])
def test_reference_page_blocks_run(page, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ns = {"__name__": f"docs_{pathlib.Path(page).stem}"}
    for line, code in python_blocks((ROOT / "docs" / page).read_text()):
        exec(compile(code, f"docs/{page}:{line}", "exec"), ns)  # noqa: S102


# --------------------------------------------------------------------------- docstrings


def _public():
    import ibvs_jax

    return ibvs_jax, list(ibvs_jax.__all__)


def _defining_modules() -> dict[str, str]:
    """name → module it is imported from in ibvs_jax/__init__.py (``from .sim import DEFAULTS``)."""
    tree = ast.parse((ROOT / "ibvs_jax" / "__init__.py").read_text())
    out = {}
    for node in tree.body:
        if isinstance(node, ast.ImportFrom) and node.level == 1:
            for alias in node.names:
                out[alias.asname or alias.name] = f"ibvs_jax.{node.module}" if node.module else f"ibvs_jax.{alias.name}"
    return out


def _data_doc(module_name: str, name: str) -> str:
    """The ``#:`` comment block above ``name = ...`` in the module's source, or the string after it."""
    import importlib

    lines = inspect.getsource(importlib.import_module(module_name)).splitlines()
    for i, line in enumerate(lines):
        if re.match(rf"{re.escape(name)}\s*(:[^=]*)?=", line):
            block, j = [], i - 1
            while j >= 0 and lines[j].lstrip().startswith("#:"):
                block.insert(0, lines[j].lstrip()[2:].strip())
                j -= 1
            if block:
                return " ".join(block)
    tree = ast.parse("\n".join(lines))
    for a, b in zip(tree.body, tree.body[1:]):
        targets = a.targets if isinstance(a, ast.Assign) else [a.target] if isinstance(a, ast.AnnAssign) else []
        if any(isinstance(t, ast.Name) and t.id == name for t in targets):
            if isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str):
                return b.value.value
    return ""


def _own_doc(obj) -> str:
    """The object's own docstring: not an inherited one, not the signature dataclasses / NamedTuple write."""
    doc = obj.__doc__ if isinstance(obj, types.ModuleType) or inspect.isclass(obj) else inspect.getdoc(obj)
    doc = (doc or "").strip()
    if inspect.isclass(obj) and doc.startswith(f"{obj.__name__}("):
        return ""  # auto-generated
    return doc


def test_all_lists_exactly_what_init_imports():
    ij, names = _public()
    assert len(names) == len(set(names)), "duplicates in __all__"
    imported = set(_defining_modules())
    assert set(names) == imported, (sorted(imported - set(names)), sorted(set(names) - imported))
    for name in names:
        assert hasattr(ij, name), name


def test_every_public_name_has_a_docstring():
    ij, names = _public()
    where = _defining_modules()
    missing = []
    for name in names:
        obj = getattr(ij, name)
        if isinstance(obj, types.ModuleType) or callable(obj):
            doc = _own_doc(obj)
        else:  # data (DEFAULTS, CONTROLLERS): documented in the source where it is defined
            doc = _data_doc(where[name], name)
        if len(doc) < 30:
            missing.append(f"{name} ({doc!r})")
    assert not missing, f"public names without a docstring: {missing}"


def test_every_argument_of_a_public_callable_is_documented():
    ij, names = _public()
    gaps = []
    for name in names:
        obj = getattr(ij, name)
        if isinstance(obj, types.ModuleType) or not callable(obj) or (
                inspect.isclass(obj) and issubclass(obj, BaseException)):
            continue
        doc = _own_doc(obj)
        params = [p for p in inspect.signature(obj).parameters.values()
                  if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD) and p.name != "self"]
        for p in params:
            if p.name in UNDOCUMENTED_ARGS.get(name, ()):
                continue
            if not re.search(rf"(?<![\w.]){re.escape(p.name)}\b", doc):
                gaps.append(f"{name}({p.name})")
    assert not gaps, f"arguments / fields not named in their docstring: {gaps}"
    for name, args in UNDOCUMENTED_ARGS.items():  # an exception that is no longer needed must go
        doc = _own_doc(getattr(ij, name))
        documented = [a for a in args if re.search(rf"(?<![\w.]){re.escape(a)}\b", doc)]
        assert not documented, f"UNDOCUMENTED_ARGS[{name!r}]: {documented} are documented now; remove them"


def test_api_reference_lists_every_public_name():
    _, names = _public()
    text = (ROOT / "docs" / "api" / "index.md").read_text()
    listed = set(re.findall(r"\[`(\w+)`\]\[ibvs_jax\.", text))
    assert set(names) <= listed, f"docs/api/index.md does not list: {sorted(set(names) - listed)}"


# --------------------------------------------------------------------------- the site


def test_mkdocs_build_strict(tmp_path):
    from conftest import require

    for module in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python"):
        require(module)  # skipped without the docs extra on a developer's machine; fails in CI
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1", PYTHONPATH=os.pathsep.join(
        [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"),
         "-d", str(tmp_path / "site")],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{proc.stdout}\n{proc.stderr}"
    assert (tmp_path / "site" / "index.html").is_file()
    assert (tmp_path / "site" / "api" / "sim" / "index.html").is_file()


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python tests/test_docs.py docs/tutorials/NAME.md  (runs it at full size here)")
    run_tutorial(pathlib.Path(sys.argv[1]).name, {})

"""The package as users import it: ``from cfc_jax import *`` gives the public names and no
others, importing the package and its command line leaves matplotlib's backend alone, type
information ships, and the command line's choices are the library's; the package's layout
keeps its rules (no import cycle, no private name imported across modules, no function over
100 lines of code, no history in the product)."""

import ast
import os
import re
import textwrap

from helpers import run_python

import cfc_jax

SURFACE = textwrap.dedent(
    """
    import matplotlib
    matplotlib.use("svg")
    import cfc_jax, cfc_jax._plots, cfc_jax.cli
    assert matplotlib.get_backend() == "svg", matplotlib.get_backend()
    ns = {}
    exec("from cfc_jax import *", ns)
    assert "importlib" not in ns and "simulate" in ns and "settled" in ns
    assert all(hasattr(cfc_jax, n) for n in cfc_jax.__all__)
    print("ok")
    """
)


def test_package_surface():
    proc = run_python(SURFACE, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr
    assert os.path.exists(os.path.join(os.path.dirname(cfc_jax.__file__), "py.typed"))
    assert cfc_jax.reduced_normal_rate.__module__ == "cfc_jax._closed_loop"
    from cfc_jax.cli import _scenario

    assert _scenario.MODEL_CHOICES[:-1] == tuple(cfc_jax.MODELS) and _scenario.AGGREGATES == ("mean", "worst", "cvar")


PACKAGE = os.path.dirname(cfc_jax.__file__)
REPO = os.path.dirname(PACKAGE)


def _modules():
    """``{module name: parsed source}`` of every module of the package."""
    out = {}
    for folder, _, files in os.walk(PACKAGE):
        for f in files:
            if f.endswith(".py"):
                path = os.path.join(folder, f)
                rel = os.path.relpath(path, REPO)[:-3].replace(os.sep, ".")
                name = rel[: -len(".__init__")] if rel.endswith(".__init__") else rel
                with open(path, encoding="utf-8") as fh:
                    out[name] = (ast.parse(fh.read()), f == "__init__.py")
    return out


def _imports(modules):
    """``{module: {(imported module, name or None), ...}}``: every relative import, at module
    level or inside a function."""
    edges = {}
    for name, (tree, is_pkg) in modules.items():
        pkg = name.split(".") if is_pkg else name.split(".")[:-1]
        found = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level:
                base = pkg[: len(pkg) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    found.add((sub, None) if sub in modules else (target, alias.name))
        edges[name] = found
    return edges


def test_no_import_cycle_and_no_private_name_across_modules():
    modules = _modules()
    edges = _imports(modules)
    private = sorted(f"{m} imports {t}.{n}" for m, found in edges.items() for t, n in found
                     if n is not None and n.startswith("_") and not n.startswith("__"))
    assert not private, private
    # a cycle through any import (the package's own __init__ re-exports are not edges back)
    graph = {m: {t for t, _ in found if t in modules and not modules[t][1]} for m, found in edges.items()}
    state = {}

    def visit(m, path):
        state[m] = "open"
        for t in graph[m]:
            assert state.get(t) != "open", " -> ".join(path + [t])
            if t not in state:
                visit(t, path + [t])
        state[m] = "done"

    for m in graph:
        if m not in state:
            visit(m, [m])


def test_no_function_longer_than_100_lines_of_code():
    long = []
    for name, (tree, _) in _modules().items():
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                body = node.body
                if isinstance(body[0], ast.Expr) and isinstance(getattr(body[0], "value", None), ast.Constant):
                    body = body[1:]  # the docstring
                if body and body[-1].end_lineno - body[0].lineno + 1 > 100:
                    long.append(f"{name}.{node.name}")
    assert not long, long


# words of a work diary, spelled in pieces so that this file does not match itself
_ROUND = "sess" + "ion"
HISTORY = re.compile(r"\b(" + _ROUND + r"s?|iss" + r"ue [0-9]+)\b|\bus" + r"ed to\b|before the (change|fix)|"
                     r"(?-i:BENCH" + r"MARKS\.md)|\b(first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth|"
                     r"eleventh|twelfth) (" + _ROUND + r"|round)\b", re.IGNORECASE)


def test_the_product_tells_what_it_is_not_how_it_was_made():
    # code, tests, scripts and docs say what they are; git and CHANGELOG.md keep the story
    # (pytest's scope="session" is a name, not history)
    hits = []
    for top in ("cfc_jax", "tests", "sweeps", "benchmarks", "docs", ".ci"):
        for folder, _, files in os.walk(os.path.join(REPO, top)):
            for f in files:
                if not f.endswith((".py", ".md", ".toml", ".txt", "run")):
                    continue
                path = os.path.join(folder, f)
                with open(path, encoding="utf-8", errors="replace") as fh:
                    for i, line in enumerate(fh, 1):
                        if HISTORY.search(line.replace('scope="session"', "")):
                            hits.append(f"{os.path.relpath(path, REPO)}:{i}: {line.strip()[:80]}")
    for f in ("README.md", "pyproject.toml"):
        with open(os.path.join(REPO, f), encoding="utf-8") as fh:
            hits += [f"{f}:{i}" for i, line in enumerate(fh, 1) if HISTORY.search(line)]
    assert not hits, hits

"""The house keeps its written rules: every import between packages is one docs/ARCHITECTURE.md
allows, no modules import each other in a circle, pyproject.toml lists every package, and
each public name is listed once, in the `__all__` of the module that defines it, and every hop
of the document's two walks names a function or class its module defines."""

from __future__ import annotations

import ast
import dataclasses
import re
import tomllib
from collections.abc import Iterable
from pathlib import Path

import pytest

from agents.config import Config

ROOT = Path(__file__).resolve().parents[2]
TOPS = ("agents", "bridge", "sim")
# modules that have no `__all__` yet: the core modules under change for another issue
# (their names are imported by module, and listed once by their own definitions)
NO_ALL = {"agents.ocp", "agents.constraints", "agents.fallback", "agents.follower",
          "sim.analysis.metrics", "sim.campaigns.faults", "sim.campaigns.campaign"}


def modules(root: Path = ROOT) -> dict[str, Path]:
    """Every module of the three packages: dotted name -> file."""
    out = {}
    for top in TOPS:
        for f in sorted((root / top).rglob("*.py")):
            parts = f.relative_to(root).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = f
    return out


def imports(mods: dict[str, Path]) -> dict[str, set[str]]:
    """module -> the modules of ours it imports, anywhere in it (function level too)."""
    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    out: dict[str, set[str]] = {}
    for m, f in mods.items():
        deps = set()
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                for a in node.names:
                    deps.add(resolve(f"{node.module}.{a.name}"))
            elif isinstance(node, ast.Import):
                deps |= {resolve(a.name) for a in node.names}
        out[m] = {d for d in deps if d is not None and d != m}
    return out


def rules(doc: Path = ROOT / "docs" / "ARCHITECTURE.md") -> dict[str, set[str]]:
    """The dependency table of docs/ARCHITECTURE.md: package -> the packages it may import."""
    text = doc.read_text()
    section = text.split("## Dependency rules", 1)[1].split("\n## ", 1)[0]
    out = {}
    for row in re.findall(r"^\| `([\w.]+)` \| (.+?) \|$", section, re.M):
        out[row[0]] = set(re.findall(r"`([\w.]+)`", row[1]))
    return out


def package_of(module: str, packages: Iterable[str]) -> str | None:
    """The longest listed package that holds ``module``."""
    best = None
    for p in packages:
        if (module == p or module.startswith(p + ".")) and (best is None or len(p) > len(best)):
            best = p
    return best


def violations(deps: dict[str, set[str]], allowed: dict[str, set[str]]) -> list[str]:
    """Imports that cross packages against the rules, and modules in no listed package."""
    out = []
    for m, targets in sorted(deps.items()):
        pm = package_of(m, allowed)
        if pm is None:
            out.append(f"{m}: in no package of the rules")
            continue
        for t in sorted(targets):
            pt = package_of(t, allowed)
            if pt != pm and pt not in allowed[pm]:
                out.append(f"{m} -> {t}: {pm} may not import {pt}")
    return out


def circles(deps: dict[str, set[str]]) -> list[list[str]]:
    """Every set of modules that import each other in a circle (Tarjan's components)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(deps.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(deps):
        if v not in index:
            visit(v)
    return out


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    return imports(modules())


def test_every_import_is_one_the_architecture_allows(graph):
    allowed = rules()
    assert {"agents", "agents.wire", "bridge.mavlink", "sim.cli"} <= set(allowed)
    assert violations(graph, allowed) == []


def test_no_modules_import_each_other_in_a_circle(graph):
    assert circles(graph) == []


def test_the_checks_catch_a_forbidden_arrow_and_a_circle():
    allowed = {"agents": set(), "bridge": {"agents"}, "sim": {"agents", "bridge"}}
    deps = {"agents.a": {"sim.x"}, "bridge.b": {"agents.a"}, "sim.x": {"bridge.b"},
            "other.m": set()}
    assert violations(deps, allowed) == ["agents.a -> sim.x: agents may not import sim",
                                         "other.m: in no package of the rules"]
    assert circles(deps) == [["agents.a", "bridge.b", "sim.x"]]
    assert circles({"a": {"b"}, "b": set()}) == []


def test_pyproject_lists_every_package():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
                 ["packages"])
    found = {m for m, f in modules().items() if f.name == "__init__.py"}
    assert listed == found


def _defined(tree: ast.Module) -> set[str]:
    names = set()
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            names.add(node.name)
        elif isinstance(node, ast.Assign):
            for t in node.targets:
                elts = t.elts if isinstance(t, ast.Tuple) else [t]
                names |= {e.id for e in elts if isinstance(e, ast.Name)}
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
    return names


def _all(tree: ast.Module) -> list[str] | None:
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(
                isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets):
            if isinstance(node.value, ast.List | ast.Tuple) and all(
                    isinstance(e, ast.Constant) for e in node.value.elts):
                return [e.value for e in node.value.elts]
            return None  # composed of its submodules' (a package's face)
    return []


def test_public_names_are_listed_once_where_they_are_defined():
    """Each module lists its public names in `__all__`, only names it defines (a name is
    listed where it lives, not where it is passed on), and no two modules list a class of the
    same name (one name per concept). Packages' faces compose theirs from their modules'."""
    classes: dict[str, str] = {}
    for m, f in modules().items():
        tree = ast.parse(f.read_text())
        names = _all(tree)
        if names is None or f.name in ("__init__.py", "__main__.py"):
            continue
        if m in NO_ALL:
            assert not names, f"{m} has an __all__ now: take it off NO_ALL"
            continue
        assert names, f"{m} lists no __all__"
        assert len(names) == len(set(names)), f"{m}: a name listed twice"
        defined = _defined(tree)
        assert set(names) <= defined, f"{m} lists names it does not define: " \
            f"{sorted(set(names) - defined)}"
        for n in names:
            if n[:1].isupper() and not n.isupper():  # a class (or a type alias)
                assert n not in classes, f"{n} is a class of {classes[n]} and of {m}"
                classes[n] = m


def walk_names(doc: Path = ROOT / "docs" / "ARCHITECTURE.md") -> tuple[set[str], set[str]]:
    """The modules the two walks of docs/ARCHITECTURE.md name, and the functions, classes
    and methods (`Class.method`) they name."""
    text = doc.read_text()
    walks = text.split("## A trajectory", 1)[1]
    files = set(re.findall(r"`((?:agents|bridge|sim)/[\w/]+\.py)`", walks))
    sections = {f.name for f in dataclasses.fields(Config)}  # solver.x is a config key
    names = {n for n in re.findall(r"`([A-Za-z_]\w*(?:\.\w+)?)`", walks)
             if n.partition(".")[0] not in {"wire", *sections} and not n.endswith(".py")}
    return files, names


def defined(files: Iterable[str]) -> set[str]:
    """Every top-level name of these files, and `Class.method` for each class's methods."""
    out = set()
    for f in files:
        for node in ast.parse((ROOT / f).read_text()).body:
            if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
                out.add(node.name)
            if isinstance(node, ast.ClassDef):
                out |= {f"{node.name}.{b.name}" for b in node.body
                        if isinstance(b, (ast.FunctionDef, ast.AsyncFunctionDef))}
            elif isinstance(node, (ast.Assign, ast.AnnAssign)):
                targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                out |= {t.id for t in targets if isinstance(t, ast.Name)}
    return out


def test_every_hop_of_the_walks_is_in_the_code():
    files, names = walk_names()
    missing_files = [f for f in files if not (ROOT / f).exists()]
    assert not missing_files, f"the walks name files that do not exist: {missing_files}"
    assert len(names) > 40, "the walks should name each hop's function"
    missing = sorted(names - defined(files))
    from agents import wire

    walks = ROOT.joinpath("docs", "ARCHITECTURE.md").read_text().split("## A trajectory", 1)[1]
    missing += [n for n in re.findall(r"`wire\.(\w+)`", walks) if not hasattr(wire, n)]
    assert not missing, f"docs/ARCHITECTURE.md names what its modules do not define: {missing}"


# the one function allowed to be long: the OCP's construction, one symbolic problem
LONG_OK = {("agents.ocp", "__init__")}
MAX_LINES = 80


def test_no_function_is_longer_than_80_lines():
    long = []
    for m, f in modules().items():
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_LINES and (m, node.name) not in LONG_OK:
                    long.append(f"{m}.{node.name}: {n} lines")
    assert not long, long

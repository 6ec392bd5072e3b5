"""Layering, read statically from every import under surgkit/ (those inside functions too).

1. Only the root CLI (``surgkit/cli/``) and each system's ``cli/`` folder import ``surgkit.cli``.
2. The top-level packages form no import cycle; the shared layers never import ``surgkit.systems``
   or ``surgkit.cli``, and ``surgkit.core`` imports no other surgkit package.
3. No module imports another module's private name (``_name``), or a private module from outside
   the package that holds it.

The registry names each system by import string (``importlib``), which is how shared code reaches
a system without importing it; only ``import`` statements count here.
"""
from __future__ import annotations

import ast
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "surgkit"
TOP = ("core", "data", "models", "train", "metrics", "sim", "bench", "systems", "cli", "demo")
SHARED = ("core", "data", "models", "train", "metrics", "sim", "bench")


@dataclass(frozen=True)
class Imp:
    """One import: ``importer`` (module name) brings ``names`` from ``target``, at ``where`` (file:line)."""

    importer: str
    target: str
    names: tuple[str, ...]
    where: str


def module_name(path: Path, root: Path) -> str:
    parts = [root.name, *path.relative_to(root).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def is_module(name: str, root: Path) -> bool:
    rel = Path(*name.split(".")[1:])
    return (root / rel).with_suffix(".py").is_file() or (root / rel / "__init__.py").is_file()


def imports(root: Path = ROOT) -> list[Imp]:
    """Every import of ``root``'s package by its own modules (relative imports resolved)."""
    pkg = root.name
    out = []
    for f in sorted(root.rglob("*.py")):
        mod = module_name(f, root)
        is_pkg = f.name == "__init__.py"
        rel = f.relative_to(root.parent)
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name == pkg or a.name.startswith(pkg + "."):
                        out.append(Imp(mod, a.name, (), f"{rel}:{node.lineno}"))
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    here = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    up = here[: len(here) - (node.level - 1)]
                    base = ".".join([*up, base] if base else up)
                if not (base == pkg or base.startswith(pkg + ".")):
                    continue
                names = tuple(a.name for a in node.names)
                # `from pkg.x import y` where y is a module is an import of pkg.x.y
                subs = [n for n in names if is_module(f"{base}.{n}", root)]
                for n in subs:
                    out.append(Imp(mod, f"{base}.{n}", (), f"{rel}:{node.lineno}"))
                rest = tuple(n for n in names if n not in subs)
                if rest:
                    out.append(Imp(mod, base, rest, f"{rel}:{node.lineno}"))
    return out


def top(name: str) -> str | None:
    parts = name.split(".")
    return parts[1] if len(parts) > 1 else None


def in_cli_folder(mod: str) -> bool:
    """The root CLI, a system's cli/ folder, or ``python -m surgkit`` (which only starts the CLI)."""
    parts = mod.split(".")
    return (parts[1:2] in (["cli"], ["__main__"])
            or (parts[1:2] == ["systems"] and len(parts) > 3 and parts[3] == "cli"))


def cli_imports(imps: list[Imp]) -> list[str]:
    return [f"{i.where}: {i.importer} imports {i.target}" for i in imps
            if top(i.target) == "cli" and not in_cli_folder(i.importer)]


def package_graph(imps: list[Imp]) -> dict[str, dict[str, Imp]]:
    """Top-level package -> {imported top-level package: one import that makes the edge}."""
    g: dict[str, dict[str, Imp]] = {}
    for i in imps:
        a, b = top(i.importer), top(i.target)
        if a in TOP and b in TOP and a != b:
            g.setdefault(a, {}).setdefault(b, i)
    return g


def cycles(g: dict[str, dict[str, Imp]]) -> list[list[str]]:
    """Each elementary cycle once (rotated to start at its smallest name)."""
    found: set[tuple[str, ...]] = set()

    def walk(path: list[str]) -> None:
        for nxt in g.get(path[-1], {}):
            if nxt == path[0]:
                k = path.index(min(path))
                found.add(tuple(path[k:] + path[:k]))
            elif nxt not in path and nxt > path[0]:
                walk([*path, nxt])

    for start in sorted(g):
        walk([start])
    return [list(c) for c in sorted(found)]


def layer_breaks(g: dict[str, dict[str, Imp]]) -> list[str]:
    bad = []
    for a in SHARED:
        for b, i in g.get(a, {}).items():
            if b in ("systems", "cli") or (a == "core" and b != "core"):
                bad.append(f"{i.where}: {i.importer} imports {i.target} (the {a} layer may not import {b})")
    return bad


def private_imports(imps: list[Imp]) -> list[str]:
    bad = []
    for i in imps:
        priv = [n for n in i.names if n.startswith("_") and not n.startswith("__")]
        if priv and i.target != i.importer:
            bad.append(f"{i.where}: {i.importer} imports {', '.join(priv)} from {i.target}")
        parts = i.target.split(".")
        for k, p in enumerate(parts):
            owner = ".".join(parts[:k])  # the package holding the private module
            if p.startswith("_") and not p.startswith("__") and not (i.importer + ".").startswith(owner + "."):
                bad.append(f"{i.where}: {i.importer} imports the private module {i.target}")
                break
    return bad


def private_attributes(root: Path = ROOT) -> list[str]:
    """``mod._name`` where ``mod`` is a surgkit module bound by an import in the same file."""
    pkg, bad = root.name, []
    for f in sorted(root.rglob("*.py")):
        tree = ast.parse(f.read_text(), str(f))
        aliases: dict[str, str] = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith(pkg + ".") and a.asname:
                        aliases[a.asname] = a.name
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith(pkg) and not node.level:
                for a in node.names:
                    if is_module(f"{node.module}.{a.name}", root):
                        aliases[a.asname or a.name] = f"{node.module}.{a.name}"
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                    and node.attr.startswith("_") and not node.attr.startswith("__")):
                bad.append(f"{f.relative_to(root.parent)}:{node.lineno}: {aliases[node.value.id]}.{node.attr}")
    return bad


def problems(root: Path = ROOT) -> dict[str, list[str]]:
    imps = imports(root)
    g = package_graph(imps)
    return {"cli": cli_imports(imps),
            "cycles": [" -> ".join([*c, c[0]]) + "  (" + "; ".join(
                g[a][b].where for a, b in zip(c, [*c[1:], c[0]])) + ")" for c in cycles(g)],
            "layers": layer_breaks(g),
            "private": private_imports(imps) + private_attributes(root)}


@pytest.mark.parametrize("rule", ["cli", "cycles", "layers", "private"])
def test_layers_hold(rule):
    found = problems()[rule]
    assert not found, "\n".join(found)


def test_every_top_level_name_is_known():
    names = {p.stem if p.is_file() else p.name for p in ROOT.iterdir()
             if (p.suffix == ".py" or (p / "__init__.py").exists()) and not p.name.startswith("__")}
    assert names == set(TOP)


# -------------------------------------------------------------- the checks catch what they should

PLANTS = {
    "cli": ("data/planted.py", "def f():\n    from surgkit.cli import main\n"),
    "cycles": ("models/planted.py", "import surgkit.demo\n"),  # demo already imports models
    "layers": ("sim/planted.py", "def f():\n    import surgkit.systems.camera.closed_loop\n"),
    "private": ("bench/planted.py", "from surgkit.data.format import _set_attr\n"),
}


@pytest.fixture
def tree(tmp_path) -> Path:
    """A copy of surgkit's sources to plant violations in."""
    dst = tmp_path / "surgkit"
    shutil.copytree(ROOT, dst, ignore=shutil.ignore_patterns("__pycache__", "*.json"))
    return dst


@pytest.mark.parametrize("rule", list(PLANTS))
def test_a_planted_violation_is_found(tree, rule):
    assert not problems(tree)[rule]
    rel, text = PLANTS[rule]
    if rule == "cycles":  # the edge back, whatever demo imports today
        (tree / "demo.py").write_text((tree / "demo.py").read_text() + "\nimport surgkit.models.registry\n")
    (tree / rel).write_text(text)
    found = problems(tree)[rule]
    assert found and all("planted.py" in line for line in found), found


def test_private_names_inside_functions_and_attributes_are_found(tree):
    (tree / "data" / "planted.py").write_text(
        "def f():\n    from ..models.checkpoint import _pickled_globals\n"
        "from surgkit.models import checkpoint as ck\n"
        "def g():\n    return ck._check_fields\n"
        "from surgkit.cli._common import run_cli\n")
    found = "\n".join(problems(tree)["private"])
    assert "_pickled_globals from surgkit.models.checkpoint" in found  # relative import, in a function
    assert "surgkit.models.checkpoint._check_fields" in found
    assert "private module surgkit.cli._common" in found

"""README's Layout is the import order: every module of ``workbench/`` is listed there, and
each imports only modules listed above it (or on its own line); no import circle; no private
name imported across modules (tests included)."""
from __future__ import annotations

import ast
import functools
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "workbench"


def _unit(module: str) -> str:
    """The Layout unit of a dotted module name: ``workbench.report.gains`` -> ``report``."""
    parts = module.split(".")[1:]
    return parts[0] if parts else "__init__"


def layout_ranks() -> dict[str, int]:
    """Unit name -> rank (its line in README's Layout block, counted from the top)."""
    text = (ROOT / "README.md").read_text()
    block = text.split("## Layout", 1)[1].split("\n    workbench/\n", 1)[1]
    block = block.split("\n    models/", 1)[0]
    ranks: dict[str, int] = {}
    for i, line in enumerate(block.splitlines()):
        names = re.findall(r"\b([a-z_0-9]+)\.py\b", line)
        names += re.findall(r"(?:^ {6}|, )([a-z_]+)/", line)       # packages: report/, cli/
        for name in names:
            ranks.setdefault(name, i)
    return ranks


@functools.cache
def modules() -> dict[str, Path]:
    out = {}
    for p in sorted(PKG.rglob("*.py")):
        rel = p.relative_to(ROOT).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def imports(module: str, path: Path) -> list[tuple[str, list[str], int]]:
    """(imported module, imported names, line) for every ``workbench`` import of ``path``."""
    tree = ast.parse(path.read_text())
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    # an import for type annotations only (``if TYPE_CHECKING:``) is not a runtime edge
    mods = modules()
    typing_only = {id(n) for block in ast.walk(tree) if isinstance(block, ast.If)
                   and isinstance(block.test, ast.Name) and block.test.id == "TYPE_CHECKING"
                   for n in ast.walk(block)}
    found = []
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            found += [(a.name, [], node.lineno) for a in node.names
                      if a.name.split(".")[0] == "workbench"]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != "workbench":
                continue
            names = [a.name for a in node.names]
            sub = [n for n in names if f"{target}.{n}" in mods]  # ``from . import io``
            found += [(f"{target}.{n}", [], node.lineno) for n in sub]
            rest = [n for n in names if n not in sub]
            if rest:
                found.append((target, rest, node.lineno))
    return found


def graph() -> dict[str, set[str]]:
    """Unit -> units it imports (module level and inside functions alike)."""
    g: dict[str, set[str]] = {}
    for mod, path in modules().items():
        u = _unit(mod)
        g.setdefault(u, set())
        for target, _, _ in imports(mod, path):
            t = _unit(target)
            if t != u and t != "__init__":
                g[u].add(t)
    return g


def test_every_module_is_in_the_layout():
    ranks = layout_ranks()
    units = {_unit(m) for m in modules()} - {"__init__"}
    assert units - set(ranks) == set(), "modules missing from README's Layout"
    listed = {n for n in ranks if (PKG / f"{n}.py").exists() or (PKG / n).is_dir()}
    assert set(ranks) - listed == set(), "Layout names a module that does not exist"


def test_each_module_imports_only_those_above_it():
    ranks = layout_ranks()
    upward = [f"{u} imports {t}" for u, ts in graph().items() for t in ts
              if u in ranks and t in ranks and ranks[t] > ranks[u]]
    assert upward == []


def test_no_import_circle():
    g = graph()
    seen, stack, cycles = set(), [], []

    def visit(u):
        if u in stack:
            cycles.append(stack[stack.index(u):] + [u])
            return
        if u in seen:
            return
        seen.add(u)
        stack.append(u)
        for t in sorted(g.get(u, ())):
            visit(t)
        stack.pop()

    for u in sorted(g):
        visit(u)
    assert cycles == []


def _private_uses(path: Path, module: str) -> list[str]:
    """Private names of another workbench module used in ``path``: imported by name, or read
    as an attribute of an imported module."""
    found = []
    tree = ast.parse(path.read_text())
    aliases = {}
    for target, names, line in imports(module, path):
        for n in names:
            if n.startswith("_") and not n.startswith("__"):
                found.append(f"{path.name}:{line} imports {target}.{n}")
    mods = modules()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "workbench":
                    aliases[a.asname or a.name.split(".")[-1]] = a.name
        elif isinstance(node, ast.ImportFrom):
            base = (node.module or "") if not node.level else "workbench." + (node.module or "")
            for a in node.names:
                full = f"{base.rstrip('.')}.{a.name}"
                if full in mods:
                    aliases[a.asname or a.name] = full
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and node.attr.startswith("_")
                and not node.attr.startswith("__") and isinstance(node.value, ast.Name)
                and node.value.id in aliases):
            found.append(f"{path.name}:{node.lineno} uses {node.value.id}.{node.attr}")
    return found


def test_no_private_name_crosses_a_module():
    bad = []
    for mod, path in modules().items():
        bad += _private_uses(path, mod)
    for path in sorted((ROOT / "tests").rglob("*.py")):
        bad += _private_uses(path, "tests." + path.stem)
    assert bad == []

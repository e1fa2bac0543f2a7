"""The layering rules, read from the source (ast, nothing imported): ``shared/`` imports no service,
a service imports only ``shared/`` and itself (``services/eval`` may import all), and no module
imports itself back through others. Function-local imports count too."""

import ast
import functools
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# still importing other services (their shared parts are moving to shared/)
CROSS_IMPORTS_PENDING: set[str] = set()
CYCLES_PENDING: set[str] = set()


def _modules() -> dict[str, Path]:
    mods = {}
    for p in sorted([*ROOT.glob("services/**/*.py"), *ROOT.glob("shared/**/*.py")]):
        name = ".".join(p.relative_to(ROOT).with_suffix("").parts)
        mods[name.removesuffix(".__init__")] = p
    return mods


@functools.cache
def import_graph() -> dict[str, set[str]]:
    """module -> the project modules it imports (``from pkg import mod`` is an edge to ``pkg.mod``)."""
    mods = _modules()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, p in mods.items():
        for n in ast.walk(ast.parse(p.read_text())):
            if isinstance(n, ast.Import):
                targets = [a.name for a in n.names]
            elif isinstance(n, ast.ImportFrom):
                base = n.module or ""
                if n.level:
                    pkg = m.split(".") if p.name == "__init__.py" else m.split(".")[:-1]
                    base = ".".join(pkg[:len(pkg) - n.level + 1] + ([n.module] if n.module else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in n.names]
            else:
                continue
            graph[m] |= {t for t in targets if t in mods and t != m}
    return graph


def _service(module: str) -> str | None:
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == "services" and len(parts) > 2 else None


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while (w := stack.pop()) != v:
                comp.append(w)
            if comp:
                out.append(sorted([v, *comp]))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_shared_imports_no_service():
    g = import_graph()
    assert [(m, t) for m in g if m.startswith("shared") for t in g[m] if t.startswith("services")] == []


def test_a_service_imports_only_shared_and_itself():
    g = import_graph()
    leaks = [(m, t) for m in g for t in g[m]
             if _service(m) not in (None, "services.eval", *CROSS_IMPORTS_PENDING)
             and _service(t) not in (None, _service(m))]
    assert leaks == []


def test_no_import_cycles():
    found = [c for c in cycles(import_graph()) if not all(_service(m) in CYCLES_PENDING for m in c)]
    assert found == []


def test_the_checks_see_a_cycle_and_a_leak():
    g = {"shared.a": {"shared.b"}, "shared.b": {"shared.a", "services.x.y"}, "services.x.y": set()}
    assert cycles(g) == [["shared.a", "shared.b"]]
    assert _service("services.x.y") == "services.x" and _service("services.cli") is None


def test_no_private_name_is_imported_from_another_module():
    """``from m import _x`` only where ``_x`` is a module private to the importer's own package
    (tests and scripts included: they use public names)."""
    mods = _modules()
    found = []
    for p in sorted([*ROOT.glob("services/**/*.py"), *ROOT.glob("shared/**/*.py"), *ROOT.glob("tests/**/*.py"),
                     *ROOT.glob("scripts/**/*.py")]):
        me = ".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
        for n in ast.walk(ast.parse(p.read_text())):
            if not isinstance(n, ast.ImportFrom):
                continue
            base = n.module or ""
            if n.level:
                pkg = me.split(".") if p.name == "__init__.py" else me.split(".")[:-1]
                base = ".".join(pkg[:len(pkg) - n.level + 1] + ([n.module] if n.module else []))
            if base.split(".")[0] not in ("services", "shared"):
                continue
            for a in n.names:
                if a.name.startswith("_") and not a.name.startswith("__"):
                    own_module = f"{base}.{a.name}" in mods and me.startswith(base + ".")
                    if not own_module:
                        found.append(f"{p.relative_to(ROOT)}:{n.lineno} {base}.{a.name}")
    assert not found, found

"""The house's rule: every import, those inside functions too, points down the layer order.

The layers, lowest first (each may import only from the layers before it; rooms on one
line are siblings and import nothing from each other)::

    mitsuface (the package root: its version)
    model < io < data < params < imaging < landmarks < checks < render
    < fit | texture | scans < results < batch < validate < cli

and no module imports, through any chain, itself (no cycles).  Mitsuba is imported only in
``render/``.  The checker reads the source with :mod:`ast`, so imports inside functions
count as much as the module's header.
"""
from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "mitsuface"

LAYERS = (("mitsuface",), ("model",), ("io",), ("data",), ("params",), ("imaging",), ("landmarks",),
          ("checks",), ("render",), ("fit", "texture", "scans"), ("results",), ("batch",), ("validate",),
          ("cli",))
LEVEL = {room: i for i, rooms in enumerate(LAYERS) for room in rooms}
MITSUBA_ROOMS = ("render",)


def package_sources(root: Path = PACKAGE) -> dict[str, str]:
    """module name -> source text of every module of the package."""
    out = {}
    for f in sorted(root.rglob("*.py")):
        parts = list(f.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts[-1:] = []
            parts.append("__init__")
        out[".".join(parts)] = f.read_text()
    return out


def _name(module: str) -> str:
    return module[: -len(".__init__")] if module.endswith(".__init__") else module


def room(module: str) -> str:
    parts = _name(module).split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def imports(module: str, source: str):
    """(imported module, line) for every import of ``module``, inside functions too.  An
    imported name that is a module of the package counts as that module."""
    is_pkg = module.endswith(".__init__")
    base = _name(module).split(".") if is_pkg else _name(module).split(".")[:-1]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                b = base[: len(base) - (node.level - 1)]
                target = ".".join(b + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            yield target, node.lineno
            for a in node.names:
                yield f"{target}.{a.name}", node.lineno


def check(sources: dict[str, str]) -> list[str]:
    """Every violation of the rule in ``sources`` (module -> source), as one line each."""
    names = {_name(m) for m in sources}
    faults, graph = [], {}
    for module, src in sources.items():
        me = _name(module)
        edges = graph.setdefault(me, set())
        for target, line in imports(module, src):
            if target.split(".")[0] == "mitsuba" and room(me) not in MITSUBA_ROOMS:
                faults.append(f"{me}:{line} imports mitsuba outside {', '.join(MITSUBA_ROOMS)}/")
            if target not in names or target == me or me.startswith(target + "."):
                continue  # (a module's own packages are imported before it anyway)
            edges.add(target)
            a, b = room(me), room(target)
            if a == b or a not in LEVEL or b not in LEVEL:
                if a not in LEVEL or b not in LEVEL:
                    faults.append(f"{me}:{line}: room {a if a not in LEVEL else b} is not in the layer order")
                continue
            if LEVEL[b] >= LEVEL[a]:
                kind = "a sibling" if LEVEL[b] == LEVEL[a] else "a higher layer"
                faults.append(f"{me}:{line} imports {target}: {b} is {kind} than {a}")
    faults += [f"import cycle: {' -> '.join(c)}" for c in cycles(graph)]
    return faults


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_every_import_points_down_the_layers():
    sources = package_sources()
    assert len(sources) > 50
    rooms = {room(m) for m in sources}
    assert rooms <= set(LEVEL), f"rooms missing from the layer order: {sorted(rooms - set(LEVEL))}"
    faults = check(sources)
    assert not faults, "\n".join(faults)


def test_the_checker_finds_a_planted_back_arrow_a_sibling_arrow_and_a_cycle():
    sources = package_sources()
    planted = dict(sources)
    planted["mitsuface.model.planted"] = "def f():\n    from ..fit import photos\n"
    planted["mitsuface.fit.planted"] = "from ..texture.extract import ExtractionSettings\n"
    planted["mitsuface.io.planted_a"] = "from . import planted_b\n"
    planted["mitsuface.io.planted_b"] = "def g():\n    from .planted_a import x\n"
    planted["mitsuface.params_planted"] = "import mitsuba\n"
    faults = check(planted)
    assert any(f.startswith("mitsuface.model.planted:2 imports mitsuface.fit.photos: fit is a higher layer")
               for f in faults), faults
    assert any(f.startswith("mitsuface.fit.planted:1 imports mitsuface.texture.extract: texture is a sibling")
               for f in faults), faults
    assert "import cycle: mitsuface.io.planted_a -> mitsuface.io.planted_b" in faults, faults
    assert any("imports mitsuba outside render/" in f for f in faults), faults
    assert not check(sources)

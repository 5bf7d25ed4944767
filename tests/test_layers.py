"""Every import inside e2h_torch points down the pipeline.

The modules are ordered in :data:`LAYERS`, lowest first. A module may import
modules of its own layer or of a lower one, at module level or inside a
function alike, and no two modules may import each other, directly or
through others. The package's ``__init__`` re-exports the public names and
sits at the top. A new module must be placed in :data:`LAYERS` before these
tests pass.
"""
from __future__ import annotations

import ast
from pathlib import Path
from typing import Dict, List, Set, Tuple

import e2h_torch

PACKAGE = Path(e2h_torch.__file__).parent

#: The allowed order, lowest layer first; module names are relative to the package ("io.video").
LAYERS: List[Tuple[str, Tuple[str, ...]]] = [
    ("base", ("_threads", "_allocator", "_checks", "_backends", "_cli_common", "calibration", "config", "_selection", "_hysteresis", "track", "geometry",
              "camera_models", "pinhole", "ellipse", "io.tables", "synthetic")),
    ("ops", ("filters", "colour", "_edges_strips", "_canny_opencv", "edges")),
    # _edges_opencv and _flat_tiles produce the Hough stage's edge points (_hough_vote.EdgePoints).
    ("hough", ("_hough_vote", "_hough_peaks", "_hough_radius", "_hough_search", "_edges_opencv", "_flat_tiles",
               "_hough_edges", "_hough_refine", "_ellipse_refine", "hough")),
    ("fiducial", ("fiducial",)),
    ("changes/pose", ("changes", "alignment", "_camera_turn", "segment_models", "pose")),
    ("tracking/io", ("io", "io.video", "io.stream", "tracking", "simulation")),
    ("report/pipeline", ("report", "pipeline")),
    ("apps", ("monitor", "archive", "_manifest", "_archive_ray", "peers", "_bench_timing", "bench", "demo", "cli", "__main__",
              "__init__")),
]

#: Import cycles present in the code, each to be removed; the test fails for any other cycle, and also once
#: a listed one is gone (then delete it here).
ALLOWED_CYCLES: Set[frozenset] = set()


def _layer_of() -> Dict[str, int]:
    out: Dict[str, int] = {}
    for i, (_, names) in enumerate(LAYERS):
        for n in names:
            assert n not in out, f"{n} is listed twice in LAYERS"
            out[n] = i
    return out


def _modules() -> Dict[str, Path]:
    """Module name (relative to the package, "__init__" for the package itself) -> file."""
    out = {}
    for f in sorted(PACKAGE.rglob("*.py")):
        parts = f.relative_to(PACKAGE).with_suffix("").parts
        if parts == ("__init__",):
            name = "__init__"
        elif parts[-1] == "__init__":
            name = ".".join(parts[:-1])
        else:
            name = ".".join(parts)
        out[name] = f
    return out


def _imports(name: str, path: Path, known: Set[str]) -> Set[str]:
    """Package modules imported by module ``name`` anywhere in its file (module level and functions)."""
    is_pkg = path.name == "__init__.py"
    here = [] if name == "__init__" else name.split(".")
    pkg = here if is_pkg else here[:-1]  # the package the module lives in, relative to e2h_torch
    found: Set[str] = set()

    def add(target: List[str], names: List[str]) -> None:
        base = ".".join(target)
        for n in names:  # "from . import bench", "from .io import tables": the names may be modules
            sub = f"{base}.{n}" if base else n
            if sub in known:
                found.add(sub)
                break
        else:
            found.add(base if base else "__init__")

    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                target = pkg[: len(pkg) - (node.level - 1)] + (node.module.split(".") if node.module else [])
            elif node.module and (node.module == "e2h_torch" or node.module.startswith("e2h_torch.")):
                target = node.module.split(".")[1:]
            else:
                continue
            add(target, [a.name for a in node.names])
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name == "e2h_torch" or a.name.startswith("e2h_torch."):
                    found.add(".".join(a.name.split(".")[1:]) or "__init__")
    found.discard(name)
    return found


def _graph() -> Dict[str, Set[str]]:
    mods = _modules()
    known = set(mods)
    return {name: _imports(name, path, known) for name, path in mods.items()}


def test_every_module_is_placed_in_a_layer():
    layer = _layer_of()
    unplaced = sorted(set(_graph()) - set(layer))
    assert not unplaced, (f"module(s) {', '.join(unplaced)} not in tests/test_layers.py LAYERS: add each to the "
                          "layer of the stage it belongs to (it may import only its own and lower layers)")


def test_imports_point_down_the_layers():
    layer = _layer_of()
    graph = _graph()
    bad = []
    for mod, targets in sorted(graph.items()):
        if mod == "__init__" or mod not in layer:
            continue
        for t in sorted(targets):
            assert t in layer, f"{mod} imports {t}, which is not in LAYERS"
            if layer[t] > layer[mod]:
                bad.append(f"{mod} ({LAYERS[layer[mod]][0]}) imports {t} ({LAYERS[layer[t]][0]})")
    assert not bad, "imports from a higher layer:\n" + "\n".join(bad)


def _cycles(graph: Dict[str, Set[str]]) -> Set[frozenset]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: Dict[str, int] = {}
    low: Dict[str, int] = {}
    stack: List[str] = []
    on: Set[str] = set()
    out: Set[frozenset] = set()

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.add(frozenset(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles():
    found = _cycles(_graph())
    new = [sorted(c) for c in found - ALLOWED_CYCLES]
    gone = [sorted(c) for c in ALLOWED_CYCLES - found]
    assert not new, f"import cycles: {new}"
    assert not gone, f"cycles listed in ALLOWED_CYCLES no longer exist, delete them there: {gone}"


def test_the_checker_sees_what_it_must():
    """The graph finds relative, package-relative, absolute and function-level imports; cycles are found."""
    g = _graph()
    assert "track" in g["pose"] and "geometry" in g["pose"]  # module level, relative
    assert "io.tables" in g["track"]  # from .io.tables import ...
    assert "bench" in g["cli"] and "demo" in g["cli"]  # function level, "from . import bench"
    assert "synthetic" in g["bench"]  # absolute, function level
    assert "tables" not in g["io"] and {"io.tables", "io.video"} <= g["io"]  # inside the io package
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == {frozenset("abc")}

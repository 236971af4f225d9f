"""The package's structure: the import layers, no import circle, no over-long function (ast only, no imports).

Layers (a module may import modules of its own layer or lower ones, never higher; inside a layer no circle):

    6  commands, cli, __main__, cogpose (the package facade)     the command line
    5  train, eval                                               training and evaluation runs
    4  inference, estimator, multiref, track, baselines, methods estimating poses (the estimators and their uses),
       detect                                                    and finding the object to estimate it on
    3  model, matching, features, losses                         the network, its matching and its features
    2  data, checks, synth, demo_scene, vis                      views, datasets, rendering, input checks, pictures
    1  geometry                                                  poses, point clouds, ICP, FPFH
    0  errors, io, device, config                                leaves: errors, file writes, device, config merging

Imports inside functions count too (a lazy import is still a dependency). ``from cogpose import __version__`` is
no edge: the package's ``__init__`` is loaded before any of its modules anyway.
"""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
PKG = SRC / "cogpose"

LAYERS = {
    "commands": 6, "cli": 6, "__main__": 6, "": 6,
    "train": 5, "eval": 5,
    "inference": 4, "estimator": 4, "multiref": 4, "track": 4, "baselines": 4, "methods": 4, "detect": 4,
    "model": 3, "matching": 3, "features": 3, "losses": 3,
    "data": 2, "checks": 2, "synth": 2, "demo_scene": 2, "vis": 2,
    "geometry": 1,
    "errors": 0, "io": 0, "device": 0, "config": 0,
}  # fmt: skip
#: the longest function body allowed in src/ (lines from ``def`` to its last line)
MAX_FUNCTION_LINES = 120


def _modules() -> dict[str, Path]:
    out = {}
    for path in PKG.rglob("*.py"):
        parts = list(path.relative_to(SRC).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The cogpose modules ``name`` imports (module level or inside functions)."""
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.split(".")[0] == "cogpose")
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != "cogpose":
                continue
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                if sub in modules:
                    found.add(sub)  # from cogpose.pkg import module
                elif not (target == "cogpose" and alias.name == "__version__"):
                    found.add(target)
    found.discard(name)
    return {m for m in found if m in modules}


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(name, path, modules) for name, path in modules.items()}


def _layer(module: str) -> int:
    top = module.split(".")[1] if "." in module else ""
    assert top in LAYERS, f"{module}: no layer in the table of tests/test_architecture.py; add its top-level name"
    return LAYERS[top]


def test_lower_layers_never_import_higher_ones():
    bad = [f"{a} (layer {_layer(a)}) imports {b} (layer {_layer(b)})"
           for a, targets in sorted(_graph().items()) for b in sorted(targets) if _layer(b) > _layer(a)]  # fmt: skip
    assert not bad, "import layer contract broken:\n" + "\n".join(bad)


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_no_import_cycle():
    cycles = _cycles(_graph())
    assert not cycles, "import circles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_cycle_finder_finds_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def _function_lengths() -> list[tuple[int, str]]:
    out = []
    for path in sorted(PKG.rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                first = min([node.lineno] + [d.lineno for d in node.decorator_list])
                n = node.end_lineno - first + 1
                out.append((n, f"{path.relative_to(SRC)}:{node.lineno} {node.name}"))
    return sorted(out, reverse=True)


def test_no_function_over_the_limit():
    lengths = _function_lengths()
    print("longest functions in src/:", *(f"{n:4d} {where}" for n, where in lengths[:5]), sep="\n  ")
    over = [f"{n} lines: {where}" for n, where in lengths if n > MAX_FUNCTION_LINES]
    assert not over, f"functions over {MAX_FUNCTION_LINES} lines (split them into named steps):\n" + "\n".join(over)

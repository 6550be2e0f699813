"""The layout rules of docs/architecture.md, checked on the source itself.

- no import circle among jsoft / experiments modules (module-level imports, and imports inside functions:
  a lazy import hides a circle from Python, not from a reader);
- stages orchestrate: no stage imports another stage, and jsoft never imports experiments;
- modules stay readable in one sitting (line limit, with the exceptions docs/architecture.md names).
"""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("jsoft", "experiments")
MAX_LINES = 560
# Longer on purpose, each with its reason in docs/architecture.md ("Module size").
LONG_OK = {"jsoft/motion/bvh.py", "jsoft/viz/export.py"}


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
            out[".".join(parts)] = path
    return out


def _resolve(name: str, modules: dict) -> str | None:
    """The longest known module prefix of a dotted import name."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        cand = ".".join(parts[:i])
        if cand in modules:
            return cand
    return None


def _imports(module: str, path: Path, modules: dict) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = module.split(".")
                anchor = anchor if is_pkg else anchor[:-1]
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            names = [f"{base}.{a.name}" for a in node.names] + [base]
        else:
            continue
        for n in names:
            target = _resolve(n, modules)
            if target and target != module:
                found.add(target)
    return found


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    graph = {m: _imports(m, p, modules) for m, p in modules.items()}
    # A package's __init__ importing its own submodules is how packages export names, not a circle:
    # drop edges from a package to its own children, and from a child to its parent package.
    for m, deps in graph.items():
        graph[m] = {d for d in deps if not d.startswith(m + ".") and not m.startswith(d + ".")}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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


def test_cycle_finder_finds_a_known_circle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(graph) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_circles():
    assert _cycles(_graph()) == []


def test_stages_do_not_import_each_other_and_jsoft_does_not_import_experiments():
    graph = _graph()
    for m, deps in graph.items():
        if m.startswith("experiments.stages."):
            others = {d for d in deps if d.startswith("experiments.stages.") and d != "experiments.stages"}
            # `all` runs the other stages by name; it is the one stage allowed to know them
            if m != "experiments.stages.all":
                assert not others, f"{m} imports {sorted(others)}"
        if m.startswith("jsoft"):
            assert not any(d.startswith("experiments") for d in deps), f"{m} imports experiments"


def test_modules_fit_in_one_sitting():
    long = {str(p.relative_to(ROOT)): n for p in _modules().values()
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert set(long) <= LONG_OK, {k: v for k, v in long.items() if k not in LONG_OK}

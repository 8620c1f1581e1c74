"""The package's import graph, read from the source (no imports run): no cycles, torch only in learning/,
pxr only in usd/, usd/ and learning/ reached from the core only through commands/.

Every ``import`` / ``from ... import`` counts, at module level or inside a function (a lazy import still
ties two modules together), and so does a call ``require("name")`` / ``import_module("name")`` with a
literal name (decafsim._optional's way to import an optional dependency). Modules are named as installed (setup.py's package_dir: kernels/ is
``decafsim.kernels``, usd/ ``decafsim.usd``, learning/ ``decafsim.learning``).
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"decafsim": ROOT / "decafsim", "decafsim.kernels": ROOT / "kernels", "decafsim.usd": ROOT / "usd",
            "decafsim.learning": ROOT / "learning"}


def _modules():
    """{module name: path} of every .py file of the installed packages."""
    out = {}
    for pkg, folder in PACKAGES.items():
        for path in sorted(folder.rglob("*.py")):
            rel = path.relative_to(folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            out[".".join([pkg, *parts])] = path
    return out


def _resolve(module, is_package, node):
    """The absolute module an ImportFrom names (relative imports resolved against ``module``)."""
    if node.level == 0:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(modules):
    """{module: set of (imported module, line)} for every import in its source; ``from X import name``
    counts as an import of X.name where that is a module, else of X."""
    graph = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(), str(path))
        is_package = path.name == "__init__.py"
        found = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                found.update((alias.name, node.lineno) for alias in node.names)
            elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
                  and isinstance(node.args[0].value, str) and getattr(node.func, "id", getattr(node.func, "attr", None))
                  in ("require", "import_module") and not node.args[0].value.startswith(".")):
                found.add((node.args[0].value, node.lineno))
            elif isinstance(node, ast.ImportFrom):
                target = _resolve(name, is_package, node)
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    found.add((sub if sub in modules else target, node.lineno))
        graph[name] = found
    return graph


def _owner(target, modules):
    """The decafsim module an import lands in (the longest known prefix), or None for other packages."""
    parts = target.split(".")
    for k in range(len(parts), 0, -1):
        if ".".join(parts[:k]) in modules:
            return ".".join(parts[:k])
    return None


def test_the_import_graph_has_no_cycle():
    modules = _modules()
    graph = _imports(modules)
    edges = {m: sorted({o for t, _ in imp if (o := _owner(t, modules)) and o != m and not m.startswith(o + ".")})
             for m, imp in graph.items()}
    # a package's __init__ importing its own submodules is its public face, not a cycle: drop parent -> child edges
    edges = {m: [t for t in ts if not t.startswith(m + ".")] for m, ts in edges.items()}
    state, stack, cycles = {}, [], []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for t in edges.get(m, []):
            if state.get(t) == 1:
                cycles.append(stack[stack.index(t):] + [t])
            elif t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(edges):
        if m not in state:
            visit(m)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles[:20])


def _third_party_users(prefix):
    modules = _modules()
    return {m: sorted(line for t, line in imp if t == prefix or t.startswith(prefix + "."))
            for m, imp in _imports(modules).items()
            if any(t == prefix or t.startswith(prefix + ".") for t, _ in imp)}


def test_torch_only_in_learning():
    outside = {m: lines for m, lines in _third_party_users("torch").items() if not m.startswith("decafsim.learning")}
    assert not outside, f"torch imported outside learning/: {outside}"


def test_pxr_only_in_usd():
    outside = {m: lines for m, lines in _third_party_users("pxr").items() if not m.startswith("decafsim.usd")}
    assert not outside, f"pxr imported outside usd/: {outside}"


def test_usd_and_learning_reach_the_core_only_through_commands():
    """Only commands/ (the top layer) and the cli that dispatches to it import usd/ or learning/."""
    modules = _modules()
    bad = {}
    for m, imp in _imports(modules).items():
        if m.startswith(("decafsim.usd", "decafsim.learning", "decafsim.commands")) or m == "decafsim.cli":
            continue
        hits = sorted(line for t, line in imp if (o := _owner(t, modules)) and o.startswith(("decafsim.usd", "decafsim.learning")))
        if hits:
            bad[m] = hits
    assert not bad, f"core modules importing usd/ or learning/ (module: lines): {bad}"


def test_the_graph_reader_sees_imports():
    """The reader itself: it finds a known import of each kind (a check that the tests above can fail)."""
    modules = _modules()
    graph = _imports(modules)
    assert ("decafsim.errors", 1) not in graph["decafsim.errors"]
    assert any(t.startswith("pxr.") for t, _ in graph["decafsim.usd._stage"]), "usd._stage requires pxr.Usd"
    assert any(t == "torch" for t, _ in graph["decafsim.learning.networks"]), "learning.networks imports torch"
    assert any(_owner(t, modules) == "decafsim.errors" for t, _ in graph["decafsim.sim.scenario"]), "scenario imports errors"

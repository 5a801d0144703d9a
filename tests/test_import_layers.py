"""The import layers of brs_jax (``docs/architecture.md``, "Import layers"), read from the source.

Every module is parsed with ``ast``; nothing is imported or executed. Each import statement anywhere in a
module (also inside a function: a lazy import is still an arrow) becomes an edge to the brs_jax module it
names: relative imports are resolved, and ``from brs_jax.data import x`` points at ``brs_jax.data.x`` when
that is a module and at ``brs_jax.data`` (its ``__init__``) otherwise. The rules below are checked on that
graph; the first tests check the graph builder itself on a small package written to ``tmp_path``.
"""

from __future__ import annotations

import ast
from collections import deque
from collections.abc import Iterable
from pathlib import Path

import pytest

PACKAGE = "brs_jax"
PACKAGE_DIR = Path(__file__).resolve().parents[1] / PACKAGE
MODEL_MODULES = ("brs_jax.networks", "brs_jax.pointnet", "brs_jax.diffusion", "brs_jax.models")
# The model core, bottom-up. A core module imports core modules of its own or a lower layer only, so the
# model knows nothing of files, the simulator or the network, and pointnet does not import networks.
CORE_LAYERS = (
    ("vocabulary", ("brs_jax.layout", "brs_jax.atomic", "brs_jax.config", "brs_jax.r1_kinematics")),
    ("contracts", ("brs_jax.observation", "brs_jax.normalize", "brs_jax.command")),
    ("layers and point-cloud operations", ("brs_jax.layers", "brs_jax.pointcloud_ops")),
    ("encoders", ("brs_jax.pointnet",)),
    ("networks", ("brs_jax.networks",)),
    ("diffusion", ("brs_jax.diffusion",)),
)

Graph = dict[str, set[str]]


def module_files(root: Path, package: str) -> dict[str, Path]:
    """Dotted name → file of every module under ``root``; a package is its ``__init__.py``."""
    modules = {}
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        modules[".".join((package, *parts))] = path
    return modules


def _longest_module_prefix(name: str, modules: Iterable[str]) -> str | None:
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        if ".".join(parts[:n]) in modules:
            return ".".join(parts[:n])
    return None


def imports_of(module: str, path: Path, modules: Iterable[str]) -> set[str]:
    """The package modules that ``module`` (the source in ``path``) imports, itself excluded."""
    tree = ast.parse(path.read_text(), filename=str(path))
    # A relative import counts from the module's package: the module itself for an __init__.py.
    here = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                if node.level > len(here):
                    raise ValueError(
                        f"{path}:{node.lineno}: relative import of level {node.level} goes above the "
                        f"top package {here[0]!r}"
                    )
                base = ".".join(here[: len(here) - node.level + 1] + ([node.module] if node.module else []))
            else:
                base = node.module
            names += [f"{base}.{alias.name}" for alias in node.names]
    targets = {_longest_module_prefix(name, modules) for name in names}
    return targets - {None, module}


def import_graph(root: Path, package: str) -> Graph:
    """Module → the package modules it imports, for every module of the package in ``root``."""
    files = module_files(root, package)
    return {m: imports_of(m, path, files) for m, path in files.items()}


def import_cycles(graph: Graph) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(found)


def import_path(graph: Graph, start: str, targets: Iterable[str]) -> list[str] | None:
    """The shortest chain of imports from ``start`` to a module in (or under) ``targets``; None if none."""
    targets = tuple(targets)
    previous: dict[str, str | None] = {start: None}
    queue = deque([start])
    while queue:
        v = queue.popleft()
        if v != start and in_any(v, targets):
            chain = [v]
            while (p := previous[chain[-1]]) is not None:
                chain.append(p)
            return chain[::-1]
        for w in sorted(graph.get(v, ())):
            if w not in previous:
                previous[w] = v
                queue.append(w)
    return None


def in_any(module: str, scopes: Iterable[str]) -> bool:
    """Whether ``module`` is one of ``scopes`` or inside one of them (``brs_jax.models.act`` in models)."""
    return any(module == s or module.startswith(s + ".") for s in scopes)


def direct_violations(graph: Graph, scopes: Iterable[str], forbidden: Iterable[str]) -> list[str]:
    """``a -> b`` for every module a in ``scopes`` that imports a module b in ``forbidden``."""
    scopes, forbidden = tuple(scopes), tuple(forbidden)
    return [
        f"{a} -> {b}"
        for a in sorted(graph)
        if in_any(a, scopes)
        for b in sorted(graph[a])
        if in_any(b, forbidden)
    ]


def describe_cycle(graph: Graph, component: list[str]) -> str:
    """One closed chain through a cycle's first module, e.g. ``a -> b -> a``, and all its modules."""
    inside = {m: graph[m] & set(component) for m in component}
    first = component[0]
    chain = next(import_path(inside, w, [first]) for w in sorted(inside[first]))
    return f"{' -> '.join([first, *chain])} (modules: {', '.join(component)})"


@pytest.fixture(scope="module")
def graph() -> Graph:
    return import_graph(PACKAGE_DIR, PACKAGE)


# --- the graph builder on a package written for the test ---------------------------------------------


def _write_package(root: Path, files: dict[str, str]) -> Path:
    for name, source in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(source)
    return root / "pkg"


def test_graph_builder_resolves_imports_and_finds_a_cycle(tmp_path):
    root = _write_package(
        tmp_path,
        {
            "pkg/__init__.py": "from pkg.a import f\n",
            "pkg/a.py": "from __future__ import annotations\n\nimport numpy\n\nfrom . import b\n\nf = 1\n",
            "pkg/b.py": "def g():\n    from pkg import a  # lazy, still an arrow\n\n    return a\n",
            "pkg/sub/__init__.py": "",
            "pkg/sub/c.py": "from ..a import f\nfrom . import d\nfrom .d import h\nfrom pkg.sub import VALUE\n",
            "pkg/sub/d.py": "import pkg\nimport pkg.sub.d\n\nh = 2\n",
        },
    )
    got = import_graph(root, "pkg")
    assert got == {
        "pkg": {"pkg.a"},
        "pkg.a": {"pkg.b"},
        "pkg.b": {"pkg.a"},
        "pkg.sub": set(),
        "pkg.sub.c": {"pkg.a", "pkg.sub", "pkg.sub.d"},
        "pkg.sub.d": {"pkg"},
    }
    assert import_cycles(got) == [["pkg.a", "pkg.b"]]
    assert describe_cycle(got, ["pkg.a", "pkg.b"]) == "pkg.a -> pkg.b -> pkg.a (modules: pkg.a, pkg.b)"
    assert import_path(got, "pkg.sub.c", ["pkg.b"]) == ["pkg.sub.c", "pkg.a", "pkg.b"]
    assert import_path(got, "pkg.a", ["pkg.sub"]) is None
    assert direct_violations(got, ["pkg.sub"], ["pkg.a"]) == ["pkg.sub.c -> pkg.a"]


def test_graph_builder_rejects_a_relative_import_above_the_package(tmp_path):
    root = _write_package(tmp_path, {"pkg/__init__.py": "", "pkg/a.py": "from .. import x\n"})
    with pytest.raises(ValueError, match=r"a\.py:1: relative import of level 2 goes above"):
        import_graph(root, "pkg")


def test_the_graph_reads_the_package(graph):
    assert "brs_jax.pointnet" in graph["brs_jax.networks"]
    assert "brs_jax.data.keys" in graph["brs_jax.data.h5io"]  # `from brs_jax.data import keys`: the submodule
    assert "brs_jax.pointcloud_ops" in graph["brs_jax.data.cache"]  # a lazy import inside a function
    for _, modules in CORE_LAYERS:
        for m in modules:
            assert m in graph, f"CORE_LAYERS names {m}, which is not a module of {PACKAGE_DIR}"


# --- the rules ---------------------------------------------------------------------------------------


def test_layout_imports_nothing_of_the_package(graph):
    assert graph["brs_jax.layout"] == set()


def test_the_model_core_imports_only_its_own_or_lower_layers(graph):
    layer_of = {m: i for i, (_, modules) in enumerate(CORE_LAYERS) for m in modules}
    bad = [
        f"{a} ({CORE_LAYERS[layer_of[a]][0]}) -> {b} "
        + (f"({CORE_LAYERS[layer_of[b]][0]}, a higher layer)" if b in layer_of else "(outside the core)")
        for a in sorted(layer_of)
        for b in sorted(graph[a])
        if layer_of.get(b, len(CORE_LAYERS)) > layer_of[a]
    ]
    assert not bad, "imports against the layers:\n" + "\n".join(bad)


def test_data_imports_no_model_module(graph):
    bad = [
        " -> ".join(chain)
        for m in sorted(graph)
        if in_any(m, ["brs_jax.data"])
        if (chain := import_path(graph, m, MODEL_MODULES)) is not None
    ]
    assert not bad, "data/ reaches a model module:\n" + "\n".join(bad)


def test_hw_imports_no_model_module(graph):
    bad = direct_violations(graph, ["brs_jax.hw"], MODEL_MODULES)
    assert not bad, "hw/ imports a model module (it reaches the model through policy):\n" + "\n".join(bad)


def test_serve_imports_no_diffusion_or_networks(graph):
    bad = direct_violations(graph, ["brs_jax.serve"], ["brs_jax.diffusion", "brs_jax.networks"])
    assert not bad, "serve imports the model:\n" + "\n".join(bad)


def test_mjx_env_imports_nothing_of_sim(graph):
    bad = direct_violations(graph, ["brs_jax.mjx_env"], ["brs_jax.sim"])
    assert not bad, "mjx_env imports the simulator:\n" + "\n".join(bad)


def test_no_import_cycles(graph):
    cycles = import_cycles(graph)
    assert not cycles, "import cycles:\n" + "\n".join(describe_cycle(graph, c) for c in cycles)

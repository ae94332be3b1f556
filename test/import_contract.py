"""The package's layering contract and the checker that enforces it (used by ``test_layering.py``).

The import graph is read from the source (``ast``), not from ``sys.modules``: every ``import`` counts, those inside
functions too (a lazy import that breaks a cycle at run time is still a cycle in the design); only imports under
``if TYPE_CHECKING:`` are skipped. A package ``__init__`` importing its own submodules is not an edge.

Floors, top to bottom; a module may import its own floor and any floor in a lower layer, never a higher one and
never a different floor of its own layer (floors of one layer are independent of each other):
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

#: layers, highest first; each layer is a set of independent floors (first package below the root; ``entry`` =
#: the modules directly in the package root).
LAYERS: tuple[frozenset[str], ...] = (
    frozenset({"entry"}),            # cli.py, __main__.py, __init__.py
    frozenset({"commands"}),         # every subcommand's arguments, main, orchestration
    frozenset({"train", "ros"}),     # learning + evaluation | rclpy nodes (independent)
    frozenset({"serving"}),          # frozen module, runtimes, reference, checkpoint, export, Predictor
    frozenset({"data"}),             # bags, caches, labels, synthetic corpus
    frozenset({"stream", "model"}),  # glove input -> pairs -> windows | the torch network (independent)
    frozenset({"core"}),             # schema, resources, layout, frame faults, vocabularies
)
#: files allowed directly in the package root.
ENTRY_FILES = frozenset({"__init__.py", "__main__.py", "cli.py"})
#: floors that may import ROS client libraries and message packages; the ML core imports none.
ROS_FLOORS = frozenset({"ros", "commands", "entry"})
ROS_PACKAGES = frozenset({"rclpy", "rosgraph_msgs", "sensor_msgs", "std_msgs", "std_srvs", "diagnostic_msgs",
                          "visualization_msgs", "lifecycle_msgs", "builtin_interfaces", "rcl_interfaces",
                          "geometry_msgs", "ament_index_python"})
#: ament_index_python is looked up (optionally, lazily) by core.resources to find shipped files.
ROS_EXEMPT = {("core", "ament_index_python")}
MAX_FUNCTION_LINES = 100


@dataclass
class Graph:
    """Modules of a package and their imports.

    Attributes:
        package: the root package name.
        files: module name -> source path.
        edges: module name -> the package's modules it imports (longest matching module of each imported name).
        external: module name -> top-level names of outside packages it imports.
        functions: (lines, "path:line name") of every function.
    """

    package: str
    files: dict[str, Path] = field(default_factory=dict)
    edges: dict[str, set[str]] = field(default_factory=dict)
    external: dict[str, set[str]] = field(default_factory=dict)
    functions: list[tuple[int, str]] = field(default_factory=list)

    def floor(self, module: str) -> str:
        """``biview_touch_ros.serving.runtimes`` -> ``serving``; root modules -> ``entry``."""
        parts = module.split(".")
        if len(parts) == 1 or (len(parts) == 2 and self.files[module].name != "__init__.py"):
            return "entry"
        return parts[1]


def _module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _type_checking_ids(tree: ast.AST) -> set[int]:
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If):
            test = node.test
            name = test.id if isinstance(test, ast.Name) else getattr(test, "attr", None)
            if name == "TYPE_CHECKING":
                for sub in node.body:
                    skip.update(id(n) for n in ast.walk(sub))
    return skip


def _imported_names(module: str, is_pkg: bool, tree: ast.AST) -> Iterable[str]:
    skip = _type_checking_ids(tree)
    base = module.split(".") if is_pkg else module.split(".")[:-1]
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                stem = ".".join(base[: len(base) - (node.level - 1)] + ([node.module] if node.module else []))
            else:
                stem = node.module or ""
            # ``from pkg.floor import mod``: the edge is to ``pkg.floor.mod`` (the longest known module of each name;
            # the package itself only when a name is not a module of it)
            yield from (f"{stem}.{a.name}" for a in node.names)


def read_graph(package_dir: Path) -> Graph:
    """Parse every ``*.py`` under ``package_dir`` (a package directory) into a :class:`Graph`."""
    root = package_dir.resolve()
    graph = Graph(package=root.name)
    graph.files = {_module_name(root, p): p for p in sorted(root.rglob("*.py")) if "__pycache__" not in p.parts}
    known = set(graph.files)
    for mod, path in graph.files.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        out, ext = set(), set()
        for name in _imported_names(mod, path.name == "__init__.py", tree):
            parts = name.split(".")
            if parts[0] != graph.package:
                if parts[0]:
                    ext.add(parts[0])
                continue
            for k in range(len(parts), 0, -1):
                cand = ".".join(parts[:k])
                if cand in known:
                    if cand != mod and not cand.startswith(mod + "."):
                        out.add(cand)
                    break
        graph.edges[mod], graph.external[mod] = out, ext
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                graph.functions.append((node.end_lineno - node.lineno + 1,
                                        f"{path.relative_to(root.parent)}:{node.lineno} {node.name}"))
    return graph


def _layer_of(floor: str, layers: Sequence[frozenset[str]]) -> int:
    for i, layer in enumerate(layers):
        if floor in layer:
            return i
    raise KeyError(floor)


def layer_violations(graph: Graph, layers: Sequence[frozenset[str]] = LAYERS) -> list[str]:
    """Imports that go up a layer or across independent floors, and modules on no floor: one line each."""
    out = []
    for mod in sorted(graph.edges):
        src = graph.floor(mod)
        try:
            src_layer = _layer_of(src, layers)
        except KeyError:
            out.append(f"{mod}: floor '{src}' is in no layer of the contract")
            continue
        for dst_mod in sorted(graph.edges[mod]):
            dst = graph.floor(dst_mod)
            if dst == src:
                continue
            try:
                dst_layer = _layer_of(dst, layers)
            except KeyError:
                out.append(f"{mod} imports {dst_mod}: floor '{dst}' is in no layer of the contract")
                continue
            if dst_layer < src_layer:
                out.append(f"{mod} imports {dst_mod}: upward ({src} may not import {dst})")
            elif dst_layer == src_layer:
                out.append(f"{mod} imports {dst_mod}: across independent floors ({src} and {dst})")
    return out


def cycles(graph: Graph) -> list[list[str]]:
    """Strongly connected sets of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    res: list[list[str]] = []
    counter = [0]

    def strong(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.edges.get(v, ())):
            if w not in index:
                strong(w)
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
                res.append(sorted(comp))

    for v in sorted(graph.edges):
        if v not in index:
            strong(v)
    return res


def ros_in_core(graph: Graph) -> list[str]:
    """Modules outside the ROS floors that import a ROS package."""
    out = []
    for mod in sorted(graph.external):
        floor = graph.floor(mod)
        if floor in ROS_FLOORS:
            continue
        for pkg in sorted(graph.external[mod] & ROS_PACKAGES):
            if (floor, pkg) not in ROS_EXEMPT:
                out.append(f"{mod} imports {pkg} (ROS) outside {sorted(ROS_FLOORS)}")
    return out


def root_files(package_dir: Path) -> list[str]:
    """Python files directly in the package root that are not entry points."""
    return sorted(p.name for p in package_dir.glob("*.py") if p.name not in ENTRY_FILES)


def long_functions(graph: Graph, limit: int = MAX_FUNCTION_LINES) -> list[str]:
    """Functions longer than ``limit`` lines, longest first."""
    return [f"{n} lines: {where}" for n, where in sorted(graph.functions, reverse=True) if n > limit]

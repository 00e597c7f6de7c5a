"""The package's structure, checked statically on its source (every import statement, inside
functions and under TYPE_CHECKING included, and its transitive closure over our modules):

- ``irl`` (the learning core) never reaches ``bench``, ``proto``, ``server``, ``client``, ``cli``,
  gRPC or protobuf; ``common`` never reaches ``irl``, ``bench``, ``server``, ``client`` or ``cli``;
  ``server`` and ``client`` never reach each other or ``bench``; nothing imports ``cli``; no
  import cycle anywhere;
- no module uses another module's private name (``x._name`` on anything but ``self``/``cls``,
  ``from m import _name``), and nothing uses torch's private or operator namespaces
  (``torch._*``, ``torch.ops``);
- every import of our code goes through ``fmlirl.`` (``src/fmlirl`` links to the top-level
  folders, which are not packages of their own);
- no test module imports another test module.
"""

from __future__ import annotations

import ast
import os
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT_PACKAGE = "fmlirl"
TOP_LEVEL = ("bench", "cli", "client", "common", "data", "irl", "proto", "server")
PUBLIC_UNDERSCORE = {"_replace", "_asdict", "_fields", "_make"}  # NamedTuple's public API


def package_modules(repo: Path) -> dict[str, Path]:
    """Module name -> file, for every module of the installed layout (src/fmlirl and its links)."""
    out: dict[str, Path] = {}
    src = repo / "src"
    for d, _, files in os.walk(src / ROOT_PACKAGE, followlinks=True):
        for f in files:
            if f.endswith(".py") and "__pycache__" not in d:
                rel = Path(d, f).relative_to(src).with_suffix("")
                parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
                out[".".join(parts)] = Path(d, f)
    return out


def imports_of(path: Path, module: str, is_package: bool) -> Iterator[tuple[str, int]]:
    """(imported module, line) for every import in the file, relative ones resolved."""
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = module.split(".")
                anchor = parts if is_package else parts[:-1]
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            yield base, node.lineno
            for a in node.names:  # `from fmlirl.irl import soft` imports fmlirl.irl.soft
                yield f"{base}.{a.name}", node.lineno


@pytest.fixture(scope="module")
def graph(repo: Path) -> dict[str, set[str]]:
    """Our module -> every module name it imports (ours resolved to existing modules)."""
    mods = package_modules(repo)
    out: dict[str, set[str]] = {}
    for name, path in mods.items():
        deps = set()
        for imported, _ in imports_of(path, name, path.name == "__init__.py"):
            if imported.startswith(ROOT_PACKAGE + "."):
                while imported not in mods and "." in imported:  # `from pkg import function`
                    imported = imported.rsplit(".", 1)[0]
            deps.add(imported)
        out[name] = deps
    return out


def reach(graph: dict[str, set[str]], start: str) -> set[str]:
    """Every module ``start`` imports, directly or through our modules."""
    seen: set[str] = set()
    todo = [start]
    while todo:
        for dep in graph.get(todo.pop(), set()):
            if dep not in seen:
                seen.add(dep)
                todo.append(dep)
    return seen


def within(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def violations(graph: dict[str, set[str]], layer: str, forbidden: tuple[str, ...]) -> list[str]:
    bad = []
    for mod in sorted(m for m in graph if within(m, f"{ROOT_PACKAGE}.{layer}")):
        hit = sorted(d for d in reach(graph, mod) if any(within(d, f) for f in forbidden))
        if hit:
            bad.append(f"{mod} reaches {hit}")
    return bad


def test_the_graph_sees_imports_inside_functions(graph: dict[str, set[str]]) -> None:
    # fmlirl.cli.main imports the plots inside a function (start-up); fmlirl.irl.factory the learners.
    assert "fmlirl.common.plots" in graph["fmlirl.cli.main"]
    assert "fmlirl.irl.baselines" in graph["fmlirl.irl.factory"]
    assert {f"{ROOT_PACKAGE}.{t}" for t in TOP_LEVEL} <= set(graph)


@pytest.mark.parametrize(("layer", "forbidden"), [
    ("irl", ("fmlirl.bench", "fmlirl.proto", "fmlirl.server", "fmlirl.client", "fmlirl.cli", "grpc",
             "grpc_health", "google.protobuf")),
    ("common", ("fmlirl.irl", "fmlirl.bench", "fmlirl.server", "fmlirl.client", "fmlirl.cli")),
    ("server", ("fmlirl.client", "fmlirl.bench", "fmlirl.cli")),
    ("client", ("fmlirl.server", "fmlirl.bench", "fmlirl.cli")),
    ("bench", ("fmlirl.cli",)),
    ("proto", ("fmlirl.irl", "fmlirl.bench", "fmlirl.server", "fmlirl.client", "fmlirl.cli")),
])
def test_layers(graph: dict[str, set[str]], layer: str, forbidden: tuple[str, ...]) -> None:
    assert violations(graph, layer, forbidden) == []


def cycles_of(graph: dict[str, set[str]]) -> list[list[str]]:
    """Import cycles among the graph's own modules (each as the path that closes it)."""
    ours = {m: {d for d in deps if d in graph and d != m} for m, deps in graph.items()}
    cycles: list[list[str]] = []
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for d in sorted(ours[m]):
            if state.get(d) == 1:
                cycles.append([*path[path.index(d):], d])
            elif d not in state:
                visit(d, [*path, d])
        state[m] = 2

    for m in sorted(ours):
        if m not in state:
            visit(m, [m])
    return cycles


def test_no_import_cycle_anywhere(graph: dict[str, set[str]]) -> None:
    """Not even through imports inside functions or for type checking: every module depends
    only on modules below it (bench/paper: tiers <- cells <- cost, figures <- report <- cli)."""
    assert cycles_of(graph) == []
    assert cycles_of({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [["a", "b", "c", "a"]]


def test_the_check_would_catch_a_violation(graph: dict[str, set[str]]) -> None:
    bad = {**graph, "fmlirl.irl.soft": graph["fmlirl.irl.soft"] | {"fmlirl.common.wire"}}
    assert violations(bad, "irl", ("google.protobuf",))  # soft -> common.wire -> protobuf


def test_our_code_is_imported_through_fmlirl_only(repo: Path) -> None:
    bad = []
    for name, path in package_modules(repo).items():
        for imported, line in imports_of(path, name, path.name == "__init__.py"):
            if imported.split(".")[0] in TOP_LEVEL:
                bad.append(f"{path}:{line}: import {imported}")
    assert bad == []


def test_no_private_names_across_modules_and_no_private_torch(repo: Path) -> None:
    bad = []
    for path in package_modules(repo).values():
        if "_pb2" in path.name:  # protoc's generated code (scripts/check_proto.sh keeps it as made)
            continue
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                for a in node.names:
                    if a.name.startswith("_") and not a.name.startswith("__"):
                        bad.append(f"{path}:{node.lineno}: from {node.module} import {a.name}")
                if node.module and (node.module.startswith("torch._") or node.module.startswith("torch.ops")):
                    bad.append(f"{path}:{node.lineno}: from {node.module} import ...")
            elif isinstance(node, ast.Import):
                bad += [f"{path}:{node.lineno}: import {a.name}" for a in node.names
                        if a.name.startswith(("torch._", "torch.ops"))]
            elif isinstance(node, ast.Attribute):
                private = node.attr.startswith("_") and not node.attr.startswith("__")
                if private and node.attr not in PUBLIC_UNDERSCORE and not (
                        isinstance(node.value, ast.Name) and node.value.id in ("self", "cls")):
                    bad.append(f"{path}:{node.lineno}: {ast.unparse(node)}")
                if node.attr == "ops" and isinstance(node.value, ast.Name) and node.value.id == "torch":
                    bad.append(f"{path}:{node.lineno}: torch.ops")
    assert bad == []


def test_no_test_module_imports_another(repo: Path) -> None:
    tests = repo / "tests"
    bad = []
    for path in tests.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            for n in names:
                if (n.startswith("tests.") and n.split(".")[-1].startswith("test_")) or (
                        isinstance(node, ast.ImportFrom) and node.level and node.module
                        and node.module.startswith("test_")):
                    bad.append(f"{path.relative_to(repo)}:{node.lineno}: {n}")
    assert bad == []


def test_tests_mirror_the_package(repo: Path) -> None:
    dirs = {p.name for p in (repo / "tests").iterdir() if p.is_dir() and p.name != "__pycache__"}
    assert {"irl", "common", "server", "client", "bench", "cli", "deploy"} <= dirs
    top = [p.name for p in (repo / "tests").glob("test_*.py")]
    assert top == ["test_layering.py"], f"only package-wide checks at the top, found {top}"

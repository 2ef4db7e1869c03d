"""The project's import structure, read from the source (nothing is imported).

* No import cycles between the project's modules, counting the imports inside
  functions (a cycle that only a function-level import closes still ties the
  modules together, and breaks as soon as that import moves to the top).
* The library never runs the command line: only ``exdyn_jax.cli`` imports
  ``exdyn_jax.cli``; inside it, the verb modules import ``exdyn_jax.cli.common``
  and library modules only, and only ``exdyn_jax.cli`` (its ``__init__``)
  imports ``exdyn_jax.cli.main``.
* No private name crosses a package: a name starting with ``_`` (a function,
  a constant or a whole module such as ``exdyn_jax._io``) is imported only by
  modules of the package it is defined in, and tests and benchmarks import
  none.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("exdyn_jax", "identification", "montecarlo", "tuning")
#: folders of scripts that are not packages but are checked all the same
SCRIPTS = ("tests", "benchmarks")
CLI = "exdyn_jax.cli"
VERBS = ("dig", "tune", "montecarlo", "identify", "excite", "import_logs")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    found = {}
    for top in (*PACKAGES, *SCRIPTS):
        for path in sorted((ROOT / top).rglob("*.py")):
            found[_module_name(path)] = path
    return found


MODULES = _modules()


def _package(module: str) -> str:
    """The package a module belongs to (a package's ``__init__``: itself)."""
    if MODULES[module].name == "__init__.py":
        return module
    return module.rpartition(".")[0]


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _runtime_nodes(tree: ast.AST):
    """Every node that runs, including function bodies; ``if TYPE_CHECKING:``
    blocks are left out (type checkers read them, Python does not)."""
    stack = [tree]
    while stack:
        node = stack.pop()
        yield node
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and isinstance(child.test, ast.Name) and child.test.id == "TYPE_CHECKING":
                stack.extend(child.orelse)
                continue
            stack.append(child)


def _imports(module: str) -> list[tuple[int, str, str | None]]:
    """``(line, module imported from, name or None)`` of each project import in ``module``."""
    tree = ast.parse(MODULES[module].read_text(), str(MODULES[module]))
    found = []
    for node in _runtime_nodes(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name, None) for a in node.names if a.name.split(".")[0] in PACKAGES]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolved against the importer's package
                pkg = _package(module).split(".")
                pkg = pkg[: len(pkg) - node.level + 1]
                base = ".".join([*pkg, *([base] if base else [])])
            if base.split(".")[0] in PACKAGES:
                found += [(node.lineno, base, a.name) for a in node.names]
    return found


def _bound_names(module: str) -> set[str]:
    """The names a module's own top level binds (by import, def, class or assignment)."""
    names = set()
    for node in ast.parse(MODULES[module].read_text()).body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            names |= {(a.asname or a.name).split(".")[0] for a in node.names}
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, ast.Assign):
            names |= {t.id for t in node.targets if isinstance(t, ast.Name)}
    return names


def _target(base: str, name: str | None) -> str | None:
    """The project module an import loads: ``from a import b`` loads ``a.b``
    where that is a module that ``a`` does not shadow with a name of its own
    (``exdyn_jax.cli`` binds ``main``, the function of ``exdyn_jax.cli.main``)."""
    if name is not None and f"{base}.{name}" in MODULES and not (base in MODULES and name in _bound_names(base)):
        return f"{base}.{name}"
    return base if base in MODULES else None


def _graph() -> dict[str, set[str]]:
    graph = {}
    for module in MODULES:
        targets = {_target(base, name) for _, base, name in _imports(module)}
        graph[module] = {t for t in targets if t is not None and t != module}
    return graph


GRAPH = _graph()


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, on_stack, stack, components = {}, {}, set(), [], []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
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
                components.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return components


def test_the_scan_sees_the_project():
    # a scan that found nothing would pass every rule below
    assert {"exdyn_jax.simulation", "exdyn_jax.cli.main", "exdyn_jax.cli.common", "tests.test_architecture"} <= set(MODULES)
    assert {f"{CLI}.{verb}" for verb in VERBS} <= set(MODULES)
    assert "exdyn_jax.cli.common" in GRAPH["exdyn_jax.cli.dig"]
    assert "exdyn_jax.cli.main" in GRAPH[CLI]


def test_no_import_cycles():
    assert _cycles(GRAPH) == []


def test_the_cycle_check_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_the_library_never_imports_the_command_line():
    users = {m for m, targets in GRAPH.items() for t in targets if t == CLI or t.startswith(CLI + ".")}
    outside = sorted(m for m in users if not (m == CLI or m.startswith(CLI + ".") or m.split(".")[0] in SCRIPTS))
    assert outside == []


def test_verb_modules_import_only_the_common_helpers_of_the_command_line():
    for verb in VERBS:
        module = f"{CLI}.{verb}"
        cli_targets = {t for t in GRAPH[module] if t == CLI or t.startswith(CLI + ".")}
        assert cli_targets <= {f"{CLI}.common"}, module
    assert {m for m, targets in GRAPH.items() if f"{CLI}.main" in targets} == {CLI}
    assert not {t for t in GRAPH[f"{CLI}.common"] if t.startswith(CLI + ".")}


#: private names still imported across packages, each with the reason; the
#: test below fails when one is no longer imported, so the list cannot go stale
PENDING: dict[str, str] = {}


def _private_imports(modules=None, imports=None) -> dict[str, int]:
    """``{"importer: what": line}`` of each import of a private name or module
    from outside the package that defines it."""
    modules = MODULES if modules is None else modules
    imports = _imports if imports is None else imports
    bad = {}
    for module in modules:
        where = _package(module)
        for line, base, name in imports(module):
            parts = base.split(".")
            private = [i for i, part in enumerate(parts) if _is_private(part)]
            if private:  # a private module: its package is the one above it
                owner = ".".join(parts[: private[0]])
                if where != owner:
                    bad[f"{module}: {base}"] = line
                    continue
            if name is not None and _is_private(name):
                defined = _target(base, name)
                owner = _package(defined) if defined == f"{base}.{name}" else (_package(base) if base in MODULES else base)
                if where != owner:
                    bad[f"{module}: {base}.{name}"] = line
    return bad


def test_no_private_name_is_imported_from_another_package():
    bad = _private_imports()
    assert sorted(set(bad) - set(PENDING)) == []
    assert sorted(set(PENDING) - set(bad)) == []  # done: take it off the list


def test_the_private_name_rule_sees_what_it_forbids():
    # the rule on imports that the project does not (or no longer) make: only
    # the modules of the package that defines a private name may import it
    fake = {
        "exdyn_jax.kinematics": [(1, "exdyn_jax.trig", "sincos"), (2, "exdyn_jax.simulation", "_chunk_rows")],
        "exdyn_jax.cli.dig": [(3, "exdyn_jax.simulation", "_chunk_rows"), (4, "exdyn_jax", "__version__")],
        "identification.examples": [(5, "exdyn_jax._private_module", "anything")],
        "tests.test_cli": [(6, "identification.identify", "_private_helper"), (7, "identification.identify", "edge_speed")],
    }
    found = _private_imports(fake, fake.__getitem__)
    assert found == {
        "exdyn_jax.cli.dig: exdyn_jax.simulation._chunk_rows": 3,
        "identification.examples: exdyn_jax._private_module": 5,
        "tests.test_cli: identification.identify._private_helper": 6,
    }
    assert _package("exdyn_jax.cli.dig") == "exdyn_jax.cli" != _package("exdyn_jax.kinematics") == "exdyn_jax"

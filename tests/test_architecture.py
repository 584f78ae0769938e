"""The package's structure, read from the source with ``ast`` (nothing is imported).

Modules: every ``.py`` file under ``lgssm_ppl/``, ``tasks/`` (installed as ``lgssm_ppl.tasks``)
and ``recipes/`` (``lgssm_ppl.recipes``).

- **No import circle**: the graph of imports between the package's modules, module-level and
  deferred (inside a function) alike, has no cycle.
- **Layers**: each module belongs to one layer of :data:`LAYERS`, listed from the bottom up;
  a module imports (at module level or deferred) only modules of its own layer or of layers
  below it. The root package ``lgssm_ppl`` (its public names load lazily) is no one's layer.
- **Size**: no product file over 600 lines, no class over 300, no function over 100.
- **No alias modules**: no module whose body is only imports and ``__all__``.

docs/architecture.md describes the layers and what each module does.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ROOTS = {"lgssm_ppl": "lgssm_ppl", "tasks": "lgssm_ppl.tasks", "recipes": "lgssm_ppl.recipes"}

# From the bottom up. A module's layer is that of the longest prefix listed (a package
# names all its submodules). A new module must be given a layer here.
LAYERS = (
    ("core: files, logs, settings, registries, Kalman maths, scores, figures", (
        "lgssm_ppl._atomic", "lgssm_ppl.overrides", "lgssm_ppl.plugins", "lgssm_ppl.native",
        "lgssm_ppl.kalman_ops", "lgssm_ppl.kalman_parallel", "lgssm_ppl.kalman_params",
        "lgssm_ppl.kalman", "lgssm_ppl.metrics", "lgssm_ppl.mcap_records", "lgssm_ppl.mcap_log", "lgssm_ppl.report",
        "lgssm_ppl.plots")),
    ("environments and data: simulated tasks, episodes, datasets", (
        "lgssm_ppl.tasks", "lgssm_ppl.rollout", "lgssm_ppl.dataset", "lgssm_ppl.ros2")),
    ("model parts: networks, dynamics, filtering, likelihoods, novelty scores", (
        "lgssm_ppl.precision", "lgssm_ppl.networks", "lgssm_ppl.dynamics", "lgssm_ppl.filtering",
        "lgssm_ppl.distributions", "lgssm_ppl.likelihoods", "lgssm_ppl.novelty")),
    ("model: configs, recipes, the Pyro model, checkpoints", (
        "lgssm_ppl.config", "lgssm_ppl.recipes", "lgssm_ppl.model", "lgssm_ppl.checkpoint")),
    ("training", ("lgssm_ppl.training",)),
    ("evaluation", ("lgssm_ppl.evaluation",)),
    ("control: planner, policy, closed-loop episodes and their recipes", (
        "lgssm_ppl.control", "lgssm_ppl.recipes.control")),
    ("applications: demo, model cards, log inspection", (
        "lgssm_ppl.demo", "lgssm_ppl.cards", "lgssm_ppl.inspect_cmd")),
    ("command line", ("lgssm_ppl.cli", "lgssm_ppl.__main__")),
)

MAX_FILE_LINES, MAX_CLASS_LINES, MAX_FUNCTION_LINES = 600, 300, 100


def _modules() -> dict[str, Path]:
    modules = {}
    for root, package in ROOTS.items():
        for path in sorted((REPO / root).rglob("*.py")):
            parts = list(path.relative_to(REPO / root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join([package, *parts])] = path
    return modules


MODULES = _modules()
TREES = {name: ast.parse(path.read_text(), filename=str(path)) for name, path in MODULES.items()}


def _imported(name: str, tree: ast.Module) -> dict[str, int]:
    """The package's modules ``name`` imports anywhere in its body -> the first line doing so."""
    is_package = MODULES[name].name == "__init__.py"
    found: dict[str, int] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".")[: len(name.split(".")) - node.level + is_package]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module
            targets = [module] + [f"{module}.{alias.name}" for alias in node.names]
        else:
            continue
        for target in targets:
            if target in MODULES and target not in (name, "lgssm_ppl"):
                found.setdefault(target, node.lineno)
    return found


GRAPH = {name: _imported(name, tree) for name, tree in TREES.items()}


def _layer(module: str) -> int | None:
    best, best_len = None, -1
    for index, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best_len:
                best, best_len = index, len(prefix)
    return best


def _cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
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
    return found


def test_the_cycle_finder_finds_a_cycle():
    graph = {"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 1}, "d": {"a": 1}}
    assert _cycles(graph) == [["a", "b", "c"]]
    assert _cycles({"a": {"b": 1}, "b": {}}) == []


def test_no_import_circle():
    assert _cycles(GRAPH) == []


def test_every_layer_entry_names_a_module():
    stale = sorted(prefix for _, prefixes in LAYERS for prefix in prefixes if prefix not in MODULES)
    assert not stale, f"LAYERS names modules that do not exist: {stale}"


def test_every_module_has_a_layer():
    missing = sorted(m for m in MODULES if m != "lgssm_ppl" and _layer(m) is None)
    assert not missing, f"give these modules a layer in LAYERS: {missing}"


def test_lower_layers_never_import_higher_ones():
    upward = []
    for module, imports in GRAPH.items():
        own = _layer(module)
        for target, line in imports.items():
            theirs = _layer(target)
            if own is not None and theirs is not None and theirs > own:
                upward.append(f"{MODULES[module].relative_to(REPO)}:{line} ({LAYERS[own][0].split(':')[0]}) "
                              f"imports {target} ({LAYERS[theirs][0].split(':')[0]})")
    assert not upward, "\n".join(upward)


def _sizes() -> list[str]:
    over = []
    for module, tree in TREES.items():
        path = MODULES[module].relative_to(REPO)
        lines = len(MODULES[module].read_text().splitlines())
        if lines > MAX_FILE_LINES:
            over.append(f"{path}: {lines} lines (file, limit {MAX_FILE_LINES})")
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef):
                limit, kind = MAX_CLASS_LINES, "class"
            elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                limit, kind = MAX_FUNCTION_LINES, "function"
            else:
                continue
            start = min([node.lineno] + [d.lineno for d in node.decorator_list])
            length = node.end_lineno - start + 1
            if length > limit:
                over.append(f"{path}:{node.lineno} {node.name}: {length} lines ({kind}, limit {limit})")
    return over


def test_no_file_class_or_function_over_its_limit():
    over = _sizes()
    assert not over, "\n".join(over)


def _is_alias_module(tree: ast.Module) -> bool:
    body = list(tree.body)
    if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
        body = body[1:]  # the docstring
    imports = [n for n in body if isinstance(n, (ast.Import, ast.ImportFrom))
               and not (isinstance(n, ast.ImportFrom) and n.module == "__future__")]
    rest = [n for n in body if not isinstance(n, (ast.Import, ast.ImportFrom))]
    only_all = all(isinstance(n, (ast.Assign, ast.AnnAssign))
                   and [getattr(t, "id", None) for t in (n.targets if isinstance(n, ast.Assign) else [n.target])]
                   == ["__all__"] for n in rest)
    return bool(imports) and only_all


def test_the_alias_check_tells_an_alias_from_a_module():
    assert _is_alias_module(ast.parse('"""doc"""\nfrom a import b\n__all__ = ["b"]\n'))
    assert not _is_alias_module(ast.parse('from a import b\n\ndef f():\n    return b\n'))
    assert not _is_alias_module(ast.parse('"""A package."""\n'))


def test_no_alias_modules():
    aliases = sorted(str(MODULES[m].relative_to(REPO)) for m, tree in TREES.items() if _is_alias_module(tree))
    assert not aliases, f"modules that only re-export names: {aliases}"


@pytest.mark.parametrize("module", ["lgssm_ppl.cli", "lgssm_ppl.cli.collect"])
def test_the_graph_reads_relative_and_absolute_imports(module):
    # lgssm_ppl.cli imports lgssm_ppl.plugins at module level; the collect command defers rollout
    expected = {"lgssm_ppl.cli": "lgssm_ppl.plugins", "lgssm_ppl.cli.collect": "lgssm_ppl.rollout"}[module]
    assert expected in GRAPH[module]

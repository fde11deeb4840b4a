"""The package's layers: every module imports only its own layer and the ones below, with no cycles.

The order is the one mi_nerf/__init__.py documents. Imports inside functions count too, and
``if TYPE_CHECKING:`` blocks are not exempt."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "mi_nerf"
LAYERS = ["errors", "backend", "config", "data", "fields", "memory", "rendering", "losses", "model",
          "geometry", "evaluation", "training", "studies", "viewer", "cli"]


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path, known: set[str]) -> set[str]:
    """The mi_nerf modules ``path`` imports (``from mi_nerf.x import y`` counts as mi_nerf.x.y
    when that is a module, else as mi_nerf.x)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names if alias.name.startswith("mi_nerf"))
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("mi_nerf") and node.level == 0:
            for alias in node.names:
                child = f"{node.module}.{alias.name}"
                found.add(child if child in known else node.module)
    return found


def layer_of(module: str) -> int:
    parts = module.split(".")
    return LAYERS.index(parts[1]) if len(parts) > 1 else -1


def import_graph() -> dict[str, set[str]]:
    paths = sorted(PACKAGE.rglob("*.py"))
    known = {module_name(path) for path in paths}
    return {module_name(path): imported_modules(path, known) - {module_name(path)} for path in paths}


def test_every_top_level_entry_has_a_layer():
    entries = {path.stem for path in PACKAGE.iterdir() if path.suffix == ".py" or (path / "__init__.py").exists()}
    assert entries - {"__init__"} == set(LAYERS)
    assert len(entries) <= 16


def test_no_import_runs_back_up_a_layer():
    upward = [f"{module} imports {imported}" for module, imports in import_graph().items()
              for imported in imports if module != "mi_nerf" and layer_of(imported) > layer_of(module)]
    assert upward == []


def test_the_import_graph_has_no_cycle():
    graph = import_graph()
    state: dict[str, str] = {}

    def visit(module, trail):
        state[module] = "open"
        for imported in sorted(graph.get(module, ())):
            if imported not in graph:
                continue
            if state.get(imported) == "open":
                pytest.fail("import cycle: " + " -> ".join([*trail[trail.index(imported):], imported]))
            if imported not in state:
                visit(imported, [*trail, imported])
        state[module] = "done"

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])


def test_the_checker_sees_an_upward_import(tmp_path):
    # The checker itself: a core module importing the CLI must be caught.
    fake = tmp_path / "mi_nerf" / "rendering"
    fake.mkdir(parents=True)
    (fake / "bad.py").write_text("from mi_nerf import cli\n\ndef f():\n    from mi_nerf.training import loop\n")
    found = imported_modules(fake / "bad.py", {"mi_nerf.cli", "mi_nerf.training.loop"})
    assert found == {"mi_nerf.cli", "mi_nerf.training.loop"}
    assert all(layer_of(module) > layer_of("mi_nerf.rendering.bad") for module in found)

"""The house rules of docs/ARCHITECTURE.md, checked on the source tree: no import cycle (modules, packages),
`raft_gym` never imports `agents`, nothing below training imports `agents.train`, no private name imported
across modules, no source file over 450 lines, one atomic-write helper."""
import ast
import re
from pathlib import Path

from graphlib import CycleError, TopologicalSorter
import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("raft_gym", "agents")
MAX_LINES = 450


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            out[name.removesuffix(".__init__")] = path
    return out


MODULES = _modules()


def _imports(path: Path):
    """(imported module, imported names) of every import statement in ``path``, at any depth."""
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module, [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, []


def _edges() -> set[tuple[str, str]]:
    """(module, module it imports); a package's own submodules excepted (its __init__ re-exports them)."""
    return {(name, target) for name, path in MODULES.items() for module, names in _imports(path)
            for target in [module] + [f"{module}.{n}" for n in names]
            if target in MODULES and target != name and not target.startswith(name + ".")}


def _cycle(edges) -> list | None:
    graph = {}
    for a, b in edges:
        graph.setdefault(a, set()).add(b)
    try:
        tuple(TopologicalSorter(graph).static_order())
    except CycleError as e:
        return e.args[1]
    return None


def _package(module: str) -> str:
    return ".".join(module.split(".")[:2])


def test_no_import_cycle_between_modules_or_packages():
    edges = _edges()
    assert _cycle(edges) is None
    assert _cycle({(_package(a), _package(b)) for a, b in edges if _package(a) != _package(b)}) is None


def test_layers_point_down():
    edges = _edges()
    up = sorted((a, b) for a, b in edges if a.startswith("raft_gym") and b.startswith("agents"))
    up += sorted((a, b) for a, b in edges if b.startswith("agents.train") and not a.startswith("agents.train")
                 and a != "agents.cli")  # the CLI sits above everything
    assert up == []


def test_no_private_name_imported_across_modules():
    private = [(name, module, n) for name, path in MODULES.items() for module, names in _imports(path)
               if module.split(".")[0] in PACKAGES for n in names if n.startswith("_") and not n.startswith("__")]
    assert private == []


@pytest.mark.parametrize("folder", ["raft_gym", "agents", "scripts"])
def test_no_source_file_over_the_line_limit(folder):
    long = {str(p.relative_to(ROOT)): n for p in (ROOT / folder).rglob("*.py")
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert long == {}


def test_one_atomic_write_helper():
    """Only raft_gym/files.py publishes a file with os.replace / os.rename."""
    writers = sorted(str(p.relative_to(ROOT)) for folder in (*PACKAGES, "scripts") for p in (ROOT / folder).rglob("*.py")
                     if re.search(r"\bos\.(replace|rename)\(", p.read_text()))
    assert writers == ["raft_gym/files.py"]

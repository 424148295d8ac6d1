"""service/ and worker/ import each other only through what each documents as shared or public."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

#: the only names service/ takes from worker/ (worker/__init__.py documents them)
WORKER_ENTRY_POINTS = {"make_celery", "start_embedded", "decompose", "dataset_name"}
#: service/ modules that are its HTTP face, not shared with the worker
SERVICE_FACE = ("service.app", "service.routes", "service.cli", "service.server", "service.deps", "service.guard")


def _imports(path: Path):
    """(module, names) of each import in ``path``, relative imports resolved."""
    package = ".".join(path.relative_to(REPO).with_suffix("").parts[:-1])
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, ()
        elif isinstance(node, ast.ImportFrom):
            module = node.module or ""
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join([*base, module]) if module else ".".join(base)
            yield module, tuple(alias.name for alias in node.names)


def test_service_takes_only_the_workers_entry_points():
    for path in sorted((REPO / "service").rglob("*.py")):
        for module, names in _imports(path):
            if module == "worker":
                assert set(names) <= WORKER_ENTRY_POINTS, (path, names)
            else:
                assert not module.startswith("worker."), (path, module)


def test_the_worker_imports_no_route_nor_the_app():
    for path in sorted((REPO / "worker").rglob("*.py")):
        for module, names in _imports(path):
            modules = [module] + [f"{module}.{n}" for n in names]
            assert not any(m == face or m.startswith(face + ".") for m in modules for face in SERVICE_FACE), (path, module)

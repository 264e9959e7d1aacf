"""The layers hold by themselves: core imports nothing above it, and ``import fusion_adapter`` stays cheap.

Core is what every other part builds on and what knows no tracker, branch, dataset, trainer or toolkit. A core
module may import the standard library, torch and the other dependencies, other core modules and the shared
layers of ``fusion_adapter.nn``; nothing else of the package, at the top or inside a function. docs/design.md
draws the layers.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "fusion_adapter"
CORE = (
    "__init__", "_version", "adapter", "attach", "binding", "branch", "checkpoint", "errors", "export", "fileio",
    "precision", "registry", "sensor", "side_branches", "spec", "state_dict",
)  # fmt: skip
#: What core may import of the package: itself, the shared layers, and the two name spaces it re-exports
#: (``trackers`` and ``side_branches`` delegate to the registries; the families load only on first use).
ALLOWED = {*CORE, "nn", "trackers"}
#: What ``fusion_adapter.trackers`` itself may import at the top (its families load through the registry).
TRACKERS_PACKAGE_ALLOWED = {*CORE, "nn"}


def _package_imports(path: Path, package: str) -> set[str]:
    """The first component under ``fusion_adapter`` of every import in a module (relative imports resolved)."""
    tree = ast.parse(path.read_text())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                parts = [*base, *(node.module.split(".") if node.module else [])]
                targets = [parts] if node.module else [[*parts, alias.name] for alias in node.names]
            else:
                targets = [node.module.split(".")] if node.module else []
            for parts in targets:
                if parts[0] == "fusion_adapter" and len(parts) > 1:
                    found.add(parts[1])
        elif isinstance(node, ast.Import):
            for alias in node.names:
                parts = alias.name.split(".")
                if parts[0] == "fusion_adapter" and len(parts) > 1:
                    found.add(parts[1])
    return found


@pytest.mark.parametrize("module", CORE)
def test_core_imports_nothing_above_it(module):
    imported = _package_imports(PACKAGE / f"{module}.py", "fusion_adapter")
    assert imported <= ALLOWED, f"core module {module} imports {sorted(imported - ALLOWED)}"


def test_the_trackers_name_space_does_not_import_the_families():
    imported = _package_imports(PACKAGE / "trackers" / "__init__.py", "fusion_adapter.trackers")
    assert imported <= TRACKERS_PACKAGE_ALLOWED, sorted(imported - TRACKERS_PACKAGE_ALLOWED)


def test_importing_the_package_loads_core_only_and_the_registries_load_the_rest_on_first_use():
    code = (
        "import json, sys\nimport fusion_adapter as fa\n"
        "first = sorted(m for m in sys.modules if m.startswith('fusion_adapter'))\n"
        "fa.trackers.list(); fa.side_branches.list()\n"
        "later = sorted(m for m in sys.modules if m.startswith('fusion_adapter'))\n"
        "print(json.dumps([first, later]))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    first, later = json.loads(done.stdout.strip().splitlines()[-1])
    loaded = {name.split(".")[1] for name in first if name.count(".") >= 1}
    assert loaded <= ALLOWED, sorted(loaded - ALLOWED)
    assert not [m for m in first if m.startswith("fusion_adapter.trackers.")], "a family loaded on import"
    assert {"fusion_adapter.trackers.tomp", "fusion_adapter.side.trans2seg"} <= set(later)

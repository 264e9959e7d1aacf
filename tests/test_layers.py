"""The layers hold by themselves: core imports nothing above it, and ``import fusion_adapter`` stays cheap.

Core is what every other part builds on and what knows no tracker, branch, dataset, trainer or toolkit. A core
module may import the standard library, torch and the other dependencies, other core modules, the shared
layers of ``fusion_adapter.nn`` and the bundled-weights index ``fusion_adapter.weights`` (which knows file names,
no tracker); nothing else of the package, at the top or inside a function. docs/design.md draws the layers.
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
ALLOWED = {*CORE, "nn", "weights", "trackers"}
#: What ``fusion_adapter.trackers`` itself may import at the top (its families load through the registry).
TRACKERS_PACKAGE_ALLOWED = {*CORE, "nn"}


def _imported_modules(path: Path, package: str) -> set[tuple[str, ...]]:
    """The package-relative path of every ``fusion_adapter`` module a module imports (relative imports resolved),
    at the top or inside a function."""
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
        elif isinstance(node, ast.Import):
            targets = [alias.name.split(".") for alias in node.names]
        else:
            continue
        found.update(tuple(parts[1:]) for parts in targets if parts[0] == "fusion_adapter" and len(parts) > 1)
    return found


def _package_imports(path: Path, package: str) -> set[str]:
    """The first component under ``fusion_adapter`` of every import in a module."""
    return {parts[0] for parts in _imported_modules(path, package)}


#: Which parts each part of the package may import (besides itself). A family is ``trackers/<name>``; families
#: share through ``trackers/common`` and ``nn``, never through each other. docs/design.md draws the same.
COMMANDS = {"cli", "demo", "export_cli", "list_cli"}  # the command line: may import anything
LAYERS: dict[str, set[str]] = {
    "core": {"core", "nn", "weights", "trackers"},
    "nn": {"core"},
    "weights": {"core"},
    "recipes": {"core"},
    "options": set(),
    "threads": {"core"},
    "trackers": {"core", "nn", "weights", "trackers/common", "trackers/*"},
    "trackers/common": {"core", "nn"},
    "trackers/*": {"core", "nn", "weights", "trackers", "trackers/common"},
    "data": {"core", "nn"},
    "side": {"core", "nn", "weights", "data", "train", "options", "threads"},
    "train": {"core", "nn", "data", "side", "recipes", "cli", "options", "threads"},
    "eval": {"core", "data", "cli", "options", "threads"},
    "integrations": {"core", "trackers", "data", "cli", "options", "threads"},
}


def _part_of(parts: tuple[str, ...]) -> str:
    """The layer a package-relative module path belongs to (``trackers/tomp`` for a family's modules)."""
    head = parts[0]
    if head in CORE or head == "__version__":
        return "core"
    if head == "trackers" and len(parts) > 1 and (PACKAGE / "trackers" / parts[1]).is_dir():
        return "trackers/common" if parts[1] == "common" else "trackers/*"
    return head


def _family_of(parts: tuple[str, ...]) -> str | None:
    """The tracker family folder a module path is in (``common`` included), None outside the families."""
    inside = parts[0] == "trackers" and len(parts) > 1 and (PACKAGE / "trackers" / parts[1]).is_dir()
    return parts[1] if inside else None


def test_every_part_imports_only_the_layers_below_it_and_families_never_each_other():
    """The whole package, module by module: what docs/design.md draws is what the imports do."""
    wrong = []
    for path in sorted(PACKAGE.rglob("*.py")):
        relative = path.relative_to(PACKAGE).with_suffix("").parts
        package = ".".join(("fusion_adapter", *relative[:-1]))
        part = _part_of(relative[:-1] if relative[-1] == "__init__" and len(relative) > 1 else relative)
        if part in COMMANDS:
            continue
        allowed = LAYERS[part] | {part}
        for target in _imported_modules(path, package):
            target_part = _part_of(target)
            if target_part not in allowed:
                wrong.append(f"{'/'.join(relative)} ({part}) imports {'.'.join(target)} ({target_part})")
            family, other = _family_of(relative), _family_of(target)
            if part == "trackers/*" and other not in (None, "common", family):
                wrong.append(f"family {family}: {'/'.join(relative)} imports family {other}")
    assert not wrong, "\n".join(wrong)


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

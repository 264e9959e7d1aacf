"""The wheel carries everything the library and the CLI read at run time, and works outside the checkout.

A user does ``pip install fusion-adapter`` and a few lines: no checkout beside it. The wheel is built from
the repository's sources, installed into a folder of its own, and its CLI is run from another folder, so
that nothing can be found by accident in the source tree.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "fusion_adapter"


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel built from a copy of the sources (a build writes build/ and egg-info beside them)."""
    source = tmp_path_factory.mktemp("source")
    shutil.copytree(ROOT / "src", source / "src", ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, source / name)
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", str(source), "--no-deps", "--no-build-isolation", "-q", "-w", str(out)],
        check=True, capture_output=True, timeout=300,
    )  # fmt: skip
    return next(out.glob("fusion_adapter-*.whl"))


@pytest.fixture(scope="module")
def installed(wheel, tmp_path_factory) -> Path:
    """The wheel installed into a folder of its own (put first on PYTHONPATH to use it)."""
    target = tmp_path_factory.mktemp("site")
    subprocess.run(
        [sys.executable, "-m", "pip", "install", str(wheel), "--no-deps", "--target", str(target), "-q"],
        check=True, capture_output=True, timeout=300,
    )  # fmt: skip
    return target


def run_installed(installed: Path, cwd: Path, *args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    """``python -m fusion_adapter.cli ARGS`` (or ``-c`` code) with the installed wheel, from ``cwd``."""
    env = {**os.environ, "PYTHONPATH": str(installed), "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def test_the_wheel_holds_every_data_file_of_the_package(wheel):
    """Weights, their json sidecars and the recipes: every non-Python file under src/fusion_adapter is packaged."""
    data_files = {
        path.relative_to(PACKAGE.parent).as_posix()
        for path in PACKAGE.rglob("*")
        if path.is_file() and path.suffix not in (".py", ".pyc") and "__pycache__" not in path.parts
    }
    with zipfile.ZipFile(wheel) as archive:
        packaged = set(archive.namelist())
    assert {"fusion_adapter/recipes/tomp_tiny-synthetic.toml", "fusion_adapter/weights/tomp_tiny.json"} <= data_files
    assert data_files - packaged == set()


def test_the_installed_cli_lists_and_loads_bundled_recipes_outside_the_checkout(installed, tmp_path):
    listed = run_installed(installed, tmp_path, "-m", "fusion_adapter.cli", "list")
    assert listed.returncode == 0, listed.stderr
    assert "recipes: " in listed.stdout and "tomp50-trans2seg" in listed.stdout and "tomp_tiny-synthetic" in listed.stdout
    code = (
        "import fusion_adapter as fa\n"
        f"assert fa.__file__.startswith({str(installed)!r}), fa.__file__\n"
        "recipe = fa.train.load_recipe('tomp50-trans2seg')\n"
        "assert recipe.tracker.name == 'tomp50' and [s.side_only for s in recipe.steps] == [True, False]\n"
        "assert fa.trackers.create('tomp_tiny', pretrained=True) is not None\n"
        "assert fa.side_branches.create('trans2seg_tiny', pretrained=True) is not None\n"
    )
    loaded = run_installed(installed, tmp_path, "-c", code)
    assert loaded.returncode == 0, loaded.stderr


def test_the_installed_cli_trains_from_a_users_recipe_based_on_a_bundled_one(installed, tmp_path, synthetic_tiny):
    """`fusion-adapter train` outside the checkout, a recipe whose base is a bundled recipe's name."""
    recipe = tmp_path / "mine.toml"
    recipe.write_text(
        'base = "tomp_tiny-synthetic"\nname = "mine"\n[data]\nnum_workers = 0\n'
        '[[data.datasets]]\nname = "synthetic"\nkind = "totb"\nsplit = "totem-train"\n'
        '[[steps]]\nname = "fused"\nepochs = 1\nsamples_per_epoch = 4\nbatch_size = 2\n'
    )
    trained = run_installed(
        installed, tmp_path, "-m", "fusion_adapter.cli", "train", "mine.toml", "--quiet", "--out", "run",
        "--data", f"synthetic={synthetic_tiny}",
    )  # fmt: skip
    assert trained.returncode == 0, trained.stderr
    assert (tmp_path / "run" / "adapter" / "adapter.json").is_file()
    helped = run_installed(installed, tmp_path, "-m", "fusion_adapter.cli", "demo", "--help")
    assert helped.returncode == 0 and "tomp_tiny-synthetic" in helped.stdout

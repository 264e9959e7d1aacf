"""The bundled training recipes: one TOML file per adapter, shipped inside the package and addressed by name.

``fusion_adapter.train.load_recipe("tomp50-trans2seg")`` reads one (see :mod:`fusion_adapter.train.recipe`);
:func:`bundled_recipes` lists them and :func:`recipe_path` finds a recipe's file, by path or by name. This
module imports nothing heavy, so ``fusion-adapter list`` stays fast.
"""

from __future__ import annotations

import difflib
import fnmatch
import os
from pathlib import Path

from ..errors import MissingFileError

#: The folder of the bundled recipes (this package's own).
RECIPES_FOLDER = Path(__file__).resolve().parent

__all__ = ["RECIPES_FOLDER", "bundled_recipes", "recipe_path"]


def bundled_recipes(pattern: str = "*") -> list[str]:
    """Names of the recipes that ship with the package, matching a shell-style wildcard."""
    return sorted(p.stem for p in RECIPES_FOLDER.glob("*.toml") if fnmatch.fnmatchcase(p.stem, pattern))


def recipe_path(recipe: str | os.PathLike, relative_to: Path | None = None) -> Path:
    """The file of ``recipe``: an existing path (relative to the folder of ``relative_to``, a recipe file, when
    given), else a bundled recipe's name (with or without ``.toml``); anything else is an error naming them."""
    given = Path(recipe)
    candidate = relative_to.parent / given if relative_to is not None and not given.is_absolute() else given
    if candidate.is_file():
        return candidate
    bundled = RECIPES_FOLDER / f"{given.name.removesuffix('.toml')}.toml"
    if given.parent == Path(".") and bundled.is_file():
        return bundled
    names = bundled_recipes()
    close = difflib.get_close_matches(given.name.removesuffix(".toml"), names, n=3)
    hint = f" (did you mean {', '.join(close)}?)" if close else ""
    raise MissingFileError(
        f"recipe {os.fspath(recipe)!r} is neither a file nor a bundled recipe{hint}; give a TOML file's path or one "
        f"of the bundled names (fusion-adapter list shows them): {', '.join(names)}"
    )

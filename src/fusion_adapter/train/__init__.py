"""Training fusion adapters: recipes (TOML), the two-step trainer, distributed helpers.

recipe = fa.train.load_recipe("tomp_tiny-synthetic", data_roots={"synthetic": "synth"})   # or a TOML file
fused = fa.train.build_fused(recipe)
result = fa.TwoStepTrainer(fused, recipe, out_dir="runs/tiny").fit()
"""

from ..recipes import bundled_recipes, recipe_path
from .recipe import (
    DatasetSpec,
    DataSpec,
    ModelSpec,
    Recipe,
    RecipeError,
    StepSpec,
    check_data_roots,
    load_recipe,
    paper_steps,
    recipe_from_dict,
)
from .trainer import (
    NonFiniteLossError,
    TrainResult,
    TwoStepTrainer,
    build_datasets,
    build_fused,
)

__all__ = [
    "DataSpec",
    "DatasetSpec",
    "ModelSpec",
    "NonFiniteLossError",
    "Recipe",
    "RecipeError",
    "StepSpec",
    "TrainResult",
    "TwoStepTrainer",
    "build_datasets",
    "build_fused",
    "bundled_recipes",
    "check_data_roots",
    "load_recipe",
    "paper_steps",
    "recipe_from_dict",
    "recipe_path",
]

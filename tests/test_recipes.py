"""Every bundled recipe loads by name, validates and sizes an adapter for its tracker and side branch; bases."""

from __future__ import annotations

import dataclasses
from functools import cache

import pytest
import tomllib

import fusion_adapter as fa
from fusion_adapter.train import (
    RecipeError,
    bundled_recipes,
    check_data_roots,
    load_recipe,
    recipe_from_dict,
    recipe_path,
)

RECIPES = bundled_recipes()


@cache
def side_channels(name: str) -> tuple[int, ...]:
    from fusion_adapter.side import side_dims

    return side_dims(fa.side_branches.create(name))


def test_the_required_recipes_exist():
    names = set(RECIPES)
    assert {
        "tomp50-trans2seg",
        "tomp50-trans2seg-one-step",
        "tomp50-trans2seg-no-query",
        "tomp50-trans2seg-no-projection",
        "tomp50-trans2seg-ffn",
        "tomp_tiny-synthetic",
        *(f"tomp_tiny-synthetic-{a}" for a in TINY_ABLATIONS),
        "tomp_tiny-depth-camouflage",
        "tomp_tiny-camouflage-rgb",
    } <= names


TINY_ABLATIONS = {
    "one-step": ({}, [False]),
    "no-query": ({"use_query": False}, [True, False]),
    "no-projection": ({"projection": "none"}, [True, False]),  # the base's projection_dim stays, unused
    "ffn": ({"fusion": "ffn", "ffn_layers": 8}, [True, False]),
    "side-only": ({}, [True]),
}


@pytest.mark.parametrize("ablation", TINY_ABLATIONS)
def test_each_demo_ablation_changes_only_its_own_setting(ablation):
    """The demo's ablation rows are comparable: same data, augmentation and step sizes as the demo recipe."""
    base = load_recipe("tomp_tiny-synthetic")
    variant = load_recipe(f"tomp_tiny-synthetic-{ablation}")
    adapter_changes, side_only_steps = TINY_ABLATIONS[ablation]
    expected = {k: v for k, v in {**base.adapter, **adapter_changes}.items() if v is not None}
    assert variant.adapter == expected
    assert [s.side_only for s in variant.steps] == side_only_steps
    fused_step = base.steps[-1]
    for step in variant.steps:
        same = {"epochs", "samples_per_epoch", "batch_size", "lr", "weight_decay", "anchor_weight"}
        reference = fused_step if len(variant.steps) == 1 else base.steps[variant.steps.index(step)]
        assert {k: getattr(step, k) for k in same} == {k: getattr(reference, k) for k in same}
    base_data, variant_data = base.to_dict(), variant.to_dict()
    for key in ("data", "augment", "tracker", "side", "seed"):
        assert variant_data[key] == base_data[key]


def test_the_rgb_camouflage_recipe_is_the_depth_recipe_with_another_side_branch():
    """The second demo's two rows are comparable: only the side branch differs."""
    depth, rgb = (load_recipe(n).to_dict() for n in ("tomp_tiny-depth-camouflage", "tomp_tiny-camouflage-rgb"))
    assert (depth["side"]["name"], rgb["side"]["name"]) == ("depth_tiny", "camouflage_tiny")
    assert {k: v for k, v in depth.items() if k not in ("name", "description", "side")} == {
        k: v for k, v in rgb.items() if k not in ("name", "description", "side")}


@pytest.mark.parametrize("name", RECIPES)
def test_recipe_loads_and_sizes_its_adapter(name):
    recipe = load_recipe(name)
    assert recipe.name == name
    assert load_recipe(recipe_path(name)).to_dict() == recipe.to_dict()  # by name or by its file
    assert recipe.description
    binding = fa.trackers.get(recipe.tracker.name)
    assert recipe.side.name in fa.side_branches.list()
    config = recipe.adapter_config(binding, side_channels(recipe.side.name))
    assert config.out_norm != "l2" or config.out_norm_scale == pytest.approx(binding.output_norm_scale)
    assert config.main_dim == binding.feature_dim
    adapter = fa.FeatureFusionAdapter.from_config(config)
    assert sum(p.numel() for p in adapter.parameters()) > 0
    for dataset in recipe.data.datasets:
        assert dataset.root is None  # data roots come from the command line
    with pytest.raises(RecipeError, match="--data"):
        check_data_roots(recipe)
    assert recipe.to_dict()["name"] == recipe.name


def test_the_paper_recipe_has_the_papers_settings():
    recipe = load_recipe("tomp50-trans2seg")
    assert [s.side_only for s in recipe.steps] == [True, False]
    for step in recipe.steps:
        assert (step.lr, step.weight_decay, step.batch_size, step.epochs, step.samples_per_epoch) == (
            1e-4,
            1e-4,
            18,
            25,
            4000,
        )
    assert {d.name: d.split for d in recipe.data.datasets} == {"totb": "totem-train", "lasot": None}
    config = recipe.adapter_config(fa.trackers.get("tomp50"), (256,))
    paper = fa.FeatureFusionAdapter.from_config(config)
    assert abs(sum(p.numel() for p in paper.parameters()) - 5.78e6) < 0.05e6
    assert load_recipe("tomp50-trans2seg-no-query").adapter["use_query"] is False
    assert load_recipe("tomp50-trans2seg-no-projection").adapter["projection"] == "none"
    assert load_recipe("tomp50-trans2seg-ffn").adapter["fusion"] == "ffn"
    assert [s.side_only for s in load_recipe("tomp50-trans2seg-one-step").steps] == [False]


def base_recipe() -> dict:
    return tomllib.loads(recipe_path("tomp_tiny-synthetic").read_text())


def test_unknown_keys_are_named_with_the_valid_ones():
    data = base_recipe()
    data["steps"][0]["learning_rate"] = 1e-3
    with pytest.raises(RecipeError, match=r"steps\[0\]\.learning_rate.*valid keys.*\blr\b"):
        recipe_from_dict(data)
    data = base_recipe()
    data["adapter"]["d_modle"] = 32
    with pytest.raises(RecipeError, match=r"adapter\.d_modle \(did you mean 'd_model'\?\)"):
        recipe_from_dict(data)
    data = base_recipe()
    data["sead"] = 1
    with pytest.raises(RecipeError, match="did you mean 'seed'"):
        recipe_from_dict(data)


def test_wrong_types_and_values_are_refused():
    data = base_recipe()
    data["steps"][0]["epochs"] = "two"
    with pytest.raises(RecipeError, match="must be an integer"):
        recipe_from_dict(data)
    data = base_recipe()
    data["steps"][1]["scheduler"] = "linear"
    with pytest.raises(RecipeError, match="choose one of"):
        recipe_from_dict(data)
    data = base_recipe()
    data["data"]["datasets"][0]["kind"] = "otb"
    with pytest.raises(RecipeError, match="kind='otb' is unknown"):
        recipe_from_dict(data)
    data = base_recipe()
    del data["tracker"]
    with pytest.raises(RecipeError, match="tracker is required"):
        recipe_from_dict(data)


def test_data_roots_come_from_the_command_line(tmp_path):
    roots = {"synthetic": str(tmp_path), "tracker-pretraining": str(tmp_path)}
    recipe = recipe_from_dict(base_recipe(), roots)
    assert recipe.data.datasets[0].root == str(tmp_path)
    check_data_roots(recipe)
    with pytest.raises(RecipeError, match="match no dataset"):
        recipe_from_dict(base_recipe(), {"totb": str(tmp_path)})
    missing = recipe_from_dict(base_recipe(), {**roots, "synthetic": str(tmp_path / "nope")})
    with pytest.raises(FileNotFoundError, match="does not exist; pass --data synthetic=PATH"):
        check_data_roots(missing)


def test_adapter_dimensions_must_fit_tracker_and_side():
    data = base_recipe()
    data["adapter"]["main_dim"] = 128
    recipe = recipe_from_dict(data)
    with pytest.raises(RecipeError, match="adapter.main_dim=128 but the tracker 'tomp_tiny' gives 64"):
        recipe.adapter_config(fa.trackers.get("tomp_tiny"), (128,))
    data = base_recipe()
    data["adapter"]["side_dims"] = [256]
    with pytest.raises(RecipeError, match="side branch 'trans2seg_tiny'"):
        recipe_from_dict(data).adapter_config(fa.trackers.get("tomp_tiny"), (128,))
    data = base_recipe()
    data["adapter"]["projection"] = "none"
    narrow = dataclasses.replace(fa.trackers.get("tomp_tiny"), feature_dim=32, feature_norm_scale=None)
    with pytest.raises(RecipeError, match="d_model == main_dim"):
        recipe_from_dict(data).adapter_config(narrow, (128,))


def test_factory_kwargs_carry_the_checkpoint_so_adapter_json_can_rebuild_the_side():
    """Regression: adapter.json recorded only the side options, so load_fused lost the side's weights."""
    from fusion_adapter.train.recipe import ModelSpec

    spec = ModelSpec("trans2seg_tiny", checkpoint="side.safetensors", options={"strict": False})
    assert spec.factory_kwargs() == {"strict": False, "checkpoint": "side.safetensors"}
    assert ModelSpec("trans2seg_tiny").factory_kwargs() == {}


def test_datasets_sharing_a_source_take_one_data_root(tmp_path):
    recipe = recipe_from_dict(base_recipe(), {"synthetic": str(tmp_path), "tracker-pretraining": "pretrain"})
    assert [(d.name, d.data_key, d.root) for d in recipe.data.datasets] == [
        ("synthetic", "synthetic", str(tmp_path)),
        ("synthetic-opaque", "synthetic", str(tmp_path)),
        ("tracker-pretraining", "tracker-pretraining", "pretrain"),
    ]


def test_a_users_recipe_starts_from_a_bundled_one_and_states_only_what_differs(tmp_path):
    own = tmp_path / "mine.toml"
    own.write_text(
        'base = "tomp_tiny-synthetic"\nname = "mine"\nseed = 3\n[adapter]\nnum_layers = 1\n'
        '[[steps]]\nname = "only"\nepochs = 1\nsamples_per_epoch = 16\nbatch_size = 16\n'
    )
    base, mine = load_recipe("tomp_tiny-synthetic"), load_recipe(own)
    assert (mine.name, mine.description, mine.seed) == ("mine", "", 3)  # name and description are its own
    assert mine.adapter == {**base.adapter, "num_layers": 1}  # tables merge key by key
    assert [s.name for s in mine.steps] == ["only"]  # arrays of tables are replaced whole
    assert (mine.data, mine.augment, mine.tracker) == (base.data, base.augment, base.tracker)
    chained = tmp_path / "sub" / "chained.toml"
    chained.parent.mkdir()
    chained.write_text('base = "../mine.toml"\nname = "chained"\n')  # a path relative to the file
    assert load_recipe(chained).adapter == mine.adapter


def test_bad_bases_and_unknown_recipe_names_explain_themselves(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"'tomp_tiny-synthetc' is neither a file nor a bundled recipe "
                                                r"\(did you mean tomp_tiny-synthetic"):
        load_recipe("tomp_tiny-synthetc")
    (tmp_path / "a.toml").write_text('base = "b.toml"\nname = "a"\n')
    (tmp_path / "b.toml").write_text('base = "a.toml"\nname = "b"\n')
    with pytest.raises(RecipeError, match="recipe bases form a cycle: a.toml -> b.toml -> a.toml"):
        load_recipe(tmp_path / "a.toml")
    (tmp_path / "c.toml").write_text('base = 3\nname = "c"\n')
    with pytest.raises(RecipeError, match="base must be a recipe name or a path"):
        load_recipe(tmp_path / "c.toml")


@pytest.mark.parametrize(("table", "name"), [("tracker", "tomp_tiny"), ("side", "trans2seg_tiny")])
def test_a_typo_in_the_tracker_or_side_options_is_named_not_a_traceback(tmp_path, table, name):
    """Regression: a typo in [side] / [tracker] options raised the builder's bare TypeError."""
    from fusion_adapter.train import build_fused

    data = base_recipe()
    data[table]["options"] = {"pretraind": True}
    with pytest.raises(RecipeError, match=rf"\[{table}\] options: .*'pretraind'.*did you mean 'pretrained'"):
        build_fused(recipe_from_dict(data, {"synthetic": str(tmp_path), "tracker-pretraining": str(tmp_path)}))
    with pytest.raises(TypeError, match="pretraind"):  # an OptionError is a TypeError too
        (fa.trackers if table == "tracker" else fa.side_branches).create(name, pretraind=True)


def test_the_recipe_table_of_the_training_guide_names_every_bundled_recipe():
    """Regression: the table left out recipes that shipped (tomp_tiny-thermal and the OSTrack ones)."""
    import re
    from pathlib import Path

    page = (Path(__file__).parents[1] / "docs" / "training.md").read_text()
    section = page.split("## Recipes", 1)[1].split("\n\n**", 1)[0]
    named = set()
    for cell in re.findall(r"^\| (.+?) \|", section, flags=re.M):
        for name in re.findall(r"`([^`]+)`", cell):
            stem, _, rest = name.partition("{")
            options, _, tail = rest.partition("}")
            named.update(f"{stem}{o}{tail}" for o in options.split(",")) if rest else named.add(name)
    assert named == set(bundled_recipes())


def test_the_benchmark_recipes_load_and_are_named_after_their_files():
    """docs/results.md reports runs of benchmarks/recipes/*.toml by their recipe names."""
    from pathlib import Path

    files = sorted((Path(__file__).parents[1] / "benchmarks" / "recipes").glob("*.toml"))
    assert files
    for path in files:
        assert load_recipe(path).name == path.stem, path


@pytest.mark.parametrize(
    "name", ["tomp_tiny-synthetic", "tomp_tiny-synthetic-ffn", "tomp_tiny-depth-camouflage", "tomp_tiny-thermal"]
)
def test_the_tomp_tiny_demos_track_the_release_their_tables_were_measured_on(name):
    """docs/results.md measured the ToMP demos on release 1 of the bundled tomp_tiny; a newer release of the weights
    must not change what the recipes reproduce."""
    import torch
    from safetensors.torch import load_file

    from fusion_adapter.weights import bundled_weights

    spec = load_recipe(recipe_path(name)).tracker
    net = fa.trackers.create(spec.name, **spec.factory_kwargs())
    first = load_file(bundled_weights("tomp_tiny", "r1"))
    assert all(torch.equal(net.state_dict()[k], v) for k, v in first.items())

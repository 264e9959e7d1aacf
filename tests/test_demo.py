"""The demo end to end at tiny scale: render, track, train, track fused, report, results.json."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from fusion_adapter.cli import main

RECIPE = Path(__file__).parent / "data" / "demo-tiny.toml"


def test_demo_runs_end_to_end_and_reuses_its_work(tmp_path, capsys):
    out = tmp_path / "demo"
    args = ["demo", "--preset", "tiny", "--pretraining-preset", "tiny", "--recipe", str(RECIPE), "--out", str(out),
            "--workers", "1"]
    assert main(args) == 0
    numbers = json.loads((out / "results.json").read_text())
    assert set(numbers) == {"baseline", "fused"}
    for tracker in numbers.values():
        assert set(tracker) == {"transparent", "opaque"}
        for scores in tracker.values():
            assert set(scores) == {"suc", "pre", "npre"} and all(0 <= v <= 100 for v in scores.values())
    report = out / "report"
    assert (report / "qualitative.png").is_file()
    assert (out / "tracker-pretraining" / "manifest.json").is_file()   # the recipe's second data source
    assert any((report / "transparent").glob("*.png")) and any((report / "transparent").glob("*.md"))
    printed = capsys.readouterr().out
    assert "transparent SUC" in printed and "opaque SUC" in printed
    assert main(args) == 0
    assert "reusing the adapter" in capsys.readouterr().out


def test_demo_refuses_a_recipe_whose_data_it_cannot_render(tmp_path, capsys):
    recipe = tmp_path / "lasot.toml"
    recipe.write_text(RECIPE.read_text().replace('name = "tracker-pretraining"', 'name = "lasot"'))
    with pytest.raises(SystemExit) as stopped:
        main(["demo", "--preset", "tiny", "--recipe", str(recipe), "--out", str(tmp_path / "demo")])
    assert stopped.value.code == 2
    assert "trains on ['lasot'], which the demo does not render" in capsys.readouterr().err
    assert not (tmp_path / "demo").exists()


def test_the_rgbd_demo_scores_camouflaged_and_ordinary_sequences_with_the_f_score(tmp_path, capsys):
    out = tmp_path / "demo"
    recipe = Path(__file__).parent / "data" / "demo-rgbd-tiny.toml"
    assert main(["demo", "--preset", "rgbd-camo-tiny", "--recipe", str(recipe), "--out", str(out),
                 "--workers", "1"]) == 0
    numbers = json.loads((out / "results.json").read_text())
    for tracker in numbers.values():
        assert set(tracker) == {"camouflaged", "ordinary"}
        for scores in tracker.values():
            assert {"suc", "pre", "npre", "f"} <= set(scores) and all(0 <= v <= 100 for v in scores.values())
    assert (out / "results" / "fused-seed0" / "CamoGlassBall_2_confidence.txt").is_file()
    printed = capsys.readouterr().out
    assert "camouflaged SUC" in printed and "F-score" in printed


def test_the_rgbt_demo_scores_each_condition_with_lashers_metrics_beside_suc(tmp_path):
    from fusion_adapter import demo
    from fusion_adapter.train import recipe_path

    assert demo.demo_benchmark(recipe_path("tomp_tiny-thermal")) is demo.RGBT_DEMO
    assert demo.RGBT_DEMO.gain_splits == ("low-light", "camouflaged") and demo.RGBT_DEMO.keep_split == "ordinary"
    # rgbt-tiny renders one sequence per class and condition: test on those (the demo tests sequences 2).
    tiny = dataclasses.replace(demo.RGBT_DEMO, preset="rgbt-tiny",
                               splits=tuple((n, s.replace("videos:2", "videos:1")) for n, s in demo.RGBT_DEMO.splits))
    splits = demo.demo_splits(tmp_path / "rgbt", demo=tiny)
    prefixes = {"low-light": "LowLight", "camouflaged": "Camo"}
    for name, sequences in splits.items():
        assert sequences and all(s.name.startswith(prefixes[name]) if name in prefixes
                                 else not s.name.startswith(("LowLight", "Camo")) for s in sequences)
    demo.track_baseline(recipe_path("tomp_tiny-thermal"), splits, tmp_path / "frozen", workers=1)
    numbers = demo.score(splits, {"frozen": tmp_path / "frozen"}, lasher=True)["frozen"]
    for scores in numbers.values():
        assert set(scores) == {"suc", "pre", "npre", "pr", "npr", "sr"} and all(0 <= v <= 100 for v in scores.values())

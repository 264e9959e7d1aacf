"""``fusion-adapter track``: plain and fused trackers over a benchmark, resumable."""

from __future__ import annotations

import torch

import fusion_adapter as fa
from fusion_adapter.cli import main


def test_track_writes_results_and_resumes(synthetic_tiny, tmp_path, capsys):
    out = tmp_path / "results"
    args = ["track", "--tracker", "tomp_tiny", "--pretrained", "--dataset-root", str(synthetic_tiny), "--out", str(out),
            "--split", "classes:Beaker,GlassBall,OpaqueBall"]
    assert main(args) == 0
    written = sorted(p.name for p in out.glob("*.txt") if not p.name.endswith(("_time.txt", "_confidence.txt")))
    assert written == ["Beaker_1.txt", "GlassBall_1.txt", "OpaqueBall_1.txt"]
    first = (out / "Beaker_1.txt").read_text()
    assert len(first.splitlines()) == len(fa.data.load_totb(synthetic_tiny)["Beaker_1"].gt_boxes)
    assert "tracked 3 sequence(s)" in capsys.readouterr().out
    stamps = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    assert main([*args, "--resume"]) == 0
    rerun = capsys.readouterr().out
    assert "tracked 0 sequence(s)" in rerun and "3 already finished" in rerun
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == stamps  # nothing was tracked or written again


def test_track_pretrained_takes_an_earlier_release_and_records_it(synthetic_tiny, tmp_path):
    import json

    from fusion_adapter.state_dict import network_digest

    out = tmp_path / "r1"
    assert main(["track", "--tracker", "tomp_tiny", "--pretrained", "r1", "--dataset-root", str(synthetic_tiny),
                 "--split", "classes:Beaker", "--out", str(out)]) == 0  # fmt: skip
    record = json.loads((out / "Beaker_1_record.json").read_text())
    assert record["pretrained"] == "r1"
    assert record["network_sha256"] == network_digest(fa.trackers.create("tomp_tiny", pretrained="r1"))


def test_track_with_an_adapter_directory_runs_the_fused_tracker(synthetic_tiny, tmp_path, capsys):
    torch.manual_seed(0)
    adapter = fa.FeatureFusionAdapter(main_dim=64, side_dims=(128,), d_model=32, num_layers=1, nhead=4, dim_feedforward=64)
    side = fa.side_branches.create("trans2seg_tiny", pretrained=True)
    fa.save_adapter(tmp_path / "adapter", adapter, tracker="tomp_tiny", side=side)
    out = tmp_path / "fused"
    args = ["track", "--adapter", str(tmp_path / "adapter"), "--dataset-root", str(synthetic_tiny),
            "--split", "classes:Beaker,GlassBall", "--out", str(out)]
    assert main(args) == 0
    assert sorted(p.name for p in out.glob("*_1.txt")) == ["Beaker_1.txt", "GlassBall_1.txt"]
    # Regression: the printed eval command left out --split, so it scored the whole benchmark
    printed = capsys.readouterr().out
    assert f"fusion-adapter eval --dataset-root {synthetic_tiny} --split classes:Beaker,GlassBall --results {out}" in printed


def test_track_takes_threads_per_worker_and_records_them(synthetic_tiny, tmp_path, capsys):
    """Regression: track had no --threads, and its workers oversubscribed the cores with torch's default threads."""
    import json

    import pytest

    out = tmp_path / "results"
    args = ["track", "--tracker", "tomp_tiny", "--pretrained", "--dataset-root", str(synthetic_tiny), "--out", str(out),
            "--split", "classes:Beaker,GlassBall", "--workers", "2", "--threads", "1"]  # fmt: skip
    assert main(args) == 0
    assert "(2 workers x 1 thread)" in capsys.readouterr().out
    assert json.loads((out / "Beaker_1_record.json").read_text())["threads"] == 1
    for command in ("track", "train", "train-side", "vot", "demo", "pretrain-tracker"):
        with pytest.raises(SystemExit) as stopped:
            main([command, "--threads", "0"])
        assert stopped.value.code == 2
        assert "argument --threads: threads must be >= 1, got 0" in capsys.readouterr().err


def test_the_demos_write_under_runs_by_default():
    from pathlib import Path

    from fusion_adapter.demo import default_out
    from fusion_adapter.train import recipe_path

    assert default_out(recipe_path("tomp_tiny-synthetic")) == Path("runs/demo")
    assert default_out(recipe_path("tomp_tiny-depth-camouflage")) == Path("runs/demo-tomp_tiny-depth-camouflage")


def test_a_used_results_folder_needs_resume_or_restart(synthetic_tiny, tmp_path, capsys):
    """The one resume rule of every command that writes a run: a folder with results is refused, naming what it
    holds, unless --resume (finished sequences kept) or --restart (their files deleted, all tracked again)."""
    import pytest

    out = tmp_path / "results"
    args = ["track", "--tracker", "tomp_tiny", "--pretrained", "--dataset-root", str(synthetic_tiny), "--out", str(out),
            "--split", "classes:Beaker,GlassBall", "--quiet"]  # fmt: skip
    assert main(args) == 0
    quiet = capsys.readouterr().out
    assert "precision:" not in quiet and "tracked 2 sequence(s)" in quiet
    (out / "notes.md").write_text("mine")  # not a result: left alone by --restart
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "already holds the results of 2 sequence(s) (Beaker_1, GlassBall_1); pass --resume" in err
    assert "--restart to track every sequence again" in err
    stamp = (out / "Beaker_1.txt").stat().st_mtime_ns
    assert main([*args, "--resume"]) == 0 and "2 already finished" in capsys.readouterr().out
    assert (out / "Beaker_1.txt").stat().st_mtime_ns == stamp
    (out / "Beaker_1.txt").write_text("0\t0\t1\t1\n")  # a damaged file: --restart tracks it again
    assert main([*args, "--restart"]) == 0
    restarted = capsys.readouterr().out
    assert "deleted the results of 2 sequence(s)" in restarted and "tracked 2 sequence(s)" in restarted
    assert len((out / "Beaker_1.txt").read_text().splitlines()) > 1 and (out / "notes.md").read_text() == "mine"
    with pytest.raises(SystemExit):
        main([*args, "--resume", "--restart"])
    assert "not allowed with argument" in capsys.readouterr().err

"""``fusion-adapter track``: plain and fused trackers over a benchmark, resumable."""

from __future__ import annotations

import torch

import fusion_adapter as fa
from fusion_adapter.cli import main


def test_track_writes_results_and_resumes(synthetic_tiny, tmp_path, capsys):
    out = tmp_path / "results"
    args = ["track", "--tracker", "tomp_tiny", "--dataset-root", str(synthetic_tiny), "--out", str(out),
            "--split", "classes:Beaker,GlassBall,OpaqueBall"]
    assert main(args) == 0
    written = sorted(p.name for p in out.glob("*.txt") if not p.name.endswith(("_time.txt", "_confidence.txt")))
    assert written == ["Beaker_1.txt", "GlassBall_1.txt", "OpaqueBall_1.txt"]
    first = (out / "Beaker_1.txt").read_text()
    assert len(first.splitlines()) == len(fa.data.load_totb(synthetic_tiny)["Beaker_1"].gt_boxes)
    assert "tracked 3 sequence(s)" in capsys.readouterr().out
    stamps = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    assert main(args) == 0
    rerun = capsys.readouterr().out
    assert "tracked 0 sequence(s)" in rerun and "3 already finished" in rerun
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == stamps  # nothing was tracked or written again


def test_track_with_an_adapter_directory_runs_the_fused_tracker(synthetic_tiny, tmp_path):
    torch.manual_seed(0)
    adapter = fa.FeatureFusionAdapter(main_dim=64, side_dims=(128,), d_model=32, num_layers=1, nhead=4, dim_feedforward=64)
    side = fa.side_branches.create("trans2seg_tiny", pretrained=True)
    fa.save_adapter(tmp_path / "adapter", adapter, tracker="tomp_tiny", side=side)
    out = tmp_path / "fused"
    args = ["track", "--adapter", str(tmp_path / "adapter"), "--dataset-root", str(synthetic_tiny),
            "--split", "classes:Beaker,GlassBall", "--out", str(out)]
    assert main(args) == 0
    assert sorted(p.name for p in out.glob("*_1.txt")) == ["Beaker_1.txt", "GlassBall_1.txt"]

"""The got10k toolkit integration: the toolkit's experiments run a fused tracker unchanged, and its reports agree
with fa.eval on the same results (GOT-10k's pooled AO / SR, and the OTB protocol's success and precision)."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("got10k", reason="the got10k toolkit is not installed (pip install 'fusion-adapter[got10k]')")

from got10k.experiments import ExperimentDTB70, ExperimentGOT10k  # noqa: E402
from got10k.trackers import Tracker as Got10kTracker  # noqa: E402
from PIL import Image  # noqa: E402

import fusion_adapter as fa  # noqa: E402
from fusion_adapter.integrations import ToolkitMissingError  # noqa: E402
from fusion_adapter.integrations import got10k as fa_got10k  # noqa: E402
from tests.helpers import save_tiny_fused_adapter  # noqa: E402


def _got10k_val(synthetic_root: Path, root: Path) -> list[str]:
    """Lay the synthetic sequences out as GOT-10k's val subset (frames, labels, meta_info.ini, list.txt)."""
    val = root / "val"
    names = []
    for sequence in fa.data.load_totb(synthetic_root):
        folder = val / sequence.name
        folder.mkdir(parents=True)
        for index, frame in enumerate(sequence.frames.paths, start=1):
            shutil.copy(frame, folder / f"{index:08d}.jpg")
        height, width = sequence.frame(0).shape[:2]
        boxes = sequence.gt_boxes.copy()  # GOT-10k boxes lie inside the image: clip as its annotation does
        x1, y1 = boxes[:, 0].clip(0, width), boxes[:, 1].clip(0, height)
        x2, y2 = (boxes[:, 0] + boxes[:, 2]).clip(0, width), (boxes[:, 1] + boxes[:, 3]).clip(0, height)
        np.savetxt(folder / "groundtruth.txt", np.stack([x1, y1, x2 - x1, y2 - y1], 1), fmt="%.4f", delimiter=",")
        np.savetxt(folder / "absence.label", sequence.absent.astype(int), fmt="%d")
        np.savetxt(folder / "cover.label", np.where(sequence.absent, 0, 8), fmt="%d")
        np.savetxt(folder / "cut_by_image.label", np.zeros(len(sequence), int), fmt="%d")
        (folder / "meta_info.ini").write_text(f"[METAINFO]\nobject_class: {sequence.class_name}\n"
                                              f"resolution: ({width}, {height})\n")  # fmt: skip
        names.append(sequence.name)
    (val / "list.txt").write_text("\n".join(names) + "\n")
    return names


def _dtb70(got10k_val: Path, root: Path, names: list[str]) -> None:
    """The same sequences laid out as the toolkit's DTB70 dataset (img/00001.jpg, groundtruth_rect.txt)."""
    for name in names:
        (root / name / "img").mkdir(parents=True)
        for index, frame in enumerate(sorted((got10k_val / name).glob("*.jpg")), start=1):
            shutil.copy(frame, root / name / "img" / f"{index:05d}.jpg")
        shutil.copy(got10k_val / name / "groundtruth.txt", root / name / "groundtruth_rect.txt")


def test_got10k_experiment_runs_the_fused_tracker_and_its_reports_match_fa_eval(synthetic_tiny, tmp_path, monkeypatch):
    monkeypatch.setenv("MPLBACKEND", "Agg")
    adapter_dir = save_tiny_fused_adapter(tmp_path / "seed1" / "adapter")
    tracker = fa_got10k.tracker(adapter_dir, pretrained=True)
    assert isinstance(tracker, Got10kTracker) and tracker.is_deterministic
    identity = fa.load_adapter(adapter_dir)[1].adapter_sha256
    assert tracker.name == f"tomp_tiny-seed1-{identity[:8]}"  # the run folder and the adapter's identity
    assert tracker.online.net.adapter.training is False  # loaded for tracking: eval mode

    names = _got10k_val(synthetic_tiny, tmp_path / "GOT-10k")
    experiment = ExperimentGOT10k(
        str(tmp_path / "GOT-10k"), subset="val", result_dir=str(tmp_path / "results"),
        report_dir=str(tmp_path / "reports"),
    )  # fmt: skip
    experiment.run(tracker)  # the toolkit's own loop: PIL frames, init / update, its result files
    performance = experiment.report([tracker.name])[tracker.name]

    ours = tmp_path / "fa-results"
    assert fa_got10k.import_results(tmp_path / "results" / "GOT-10k" / tracker.name, ours) == sorted(names)
    assert all(len((ours / f"{n}_time.txt").read_text().split()) == len((ours / f"{n}.txt").read_text().split())
               for n in names)  # one time per frame, from the toolkit's first repetition  # fmt: skip
    dataset = fa.data.load_got10k(tmp_path / "GOT-10k", subset="val")
    scored = fa.eval.evaluate(dataset, {"fused": ours}, convention="got10k")["fused"]
    pooled = []
    for sequence in dataset:
        frames = scored.per_sequence[sequence.name].frames
        ious = frames.iou[1:][sequence.visible[1:]]  # GOT-10k: the first frame and absent frames do not count
        assert performance["seq_wise"][sequence.name]["ao"] == pytest.approx(ious.mean(), abs=1e-12)
        pooled.append(ious)
    pooled = np.concatenate(pooled)
    assert performance["overall"]["ao"] == pytest.approx(pooled.mean(), abs=1e-12)
    assert performance["overall"]["sr"] == pytest.approx((pooled > 0.5).mean(), abs=1e-12)
    curve = np.asarray(performance["overall"]["succ_curve"])[::5]  # 101 thresholds; fa.eval's 21 are every fifth
    assert curve == pytest.approx((pooled[:, None] > fa.eval.SUCCESS_THRESHOLDS[None]).mean(0), abs=1e-12)

    # The OTB protocol (OTB, LaSOT, UAV123, NfS, DTB70 experiments): the same results file by file.
    _dtb70(tmp_path / "GOT-10k" / "val", tmp_path / "DTB70", names)
    otb_results = tmp_path / "results" / "DTB70" / tracker.name
    otb_results.mkdir(parents=True)
    for name in names:
        shutil.copy(ours / f"{name}.txt", otb_results / f"{name}.txt")
    otb = ExperimentDTB70(str(tmp_path / "DTB70"), result_dir=str(tmp_path / "results"),
                          report_dir=str(tmp_path / "reports")).report([tracker.name])[tracker.name]  # fmt: skip
    sequences = [fa.data.load_image_folder(tmp_path / "DTB70" / name)[0] for name in names]
    otb_scored = fa.eval.evaluate(sequences, {"fused": otb_results}, convention="got10k")["fused"]
    assert otb["overall"]["success_score"] * 100 == pytest.approx(otb_scored.overall.success_auc, abs=1e-9)
    assert otb["overall"]["precision_score"] * 100 == pytest.approx(otb_scored.overall.precision, abs=1e-9)
    for name in names:
        assert otb["seq_wise"][name]["success_score"] * 100 == pytest.approx(
            otb_scored.per_sequence[name].success_auc, abs=1e-9
        )


class _Still:
    """A tracker that stays where it started, reporting a fixed confidence."""

    def initialize(self, image, box):
        self.box, self.shape = tuple(box), image.shape

    def track(self, image):
        return self.box, 0.25


def test_wrapper_takes_pil_images_and_plain_trackers_and_refuses_what_it_cannot_track(tmp_path, monkeypatch):
    tracker = fa_got10k.tracker(_Still(), name="still/one")
    assert tracker.name == "still_one"  # a result folder name
    image = Image.fromarray(np.zeros((12, 16), np.uint8))  # grey: converted to RGB as the toolkit does
    tracker.init(image, np.array([1, 2, 5, 6]))
    assert tracker.online.shape == (12, 16, 3)
    assert tracker.update(image).tolist() == [1.0, 2.0, 5.0, 6.0] and tracker.last_score == 0.25
    with pytest.raises(fa.FusionAdapterError, match="uint8"):
        tracker.update(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(fa.FusionAdapterError, match="cannot track with a int"):
        fa_got10k.tracker(42)
    with pytest.raises(fa.FusionAdapterError, match="already built"):
        fa_got10k.tracker(_Still(), params={"search_area_scale": 4.0})
    with pytest.raises(fa.FusionAdapterError, match="leave them out"):
        fa_got10k.tracker(_Still(), pretrained=True)
    with pytest.raises(fa.FusionAdapterError, match="adapter directory holds"):
        fa_got10k.tracker(tmp_path / "no-adapter", pretrained=True)
    with pytest.raises(fa.FusionAdapterError, match="GOT-10k result folder"):
        fa_got10k.import_results(tmp_path / "nowhere", tmp_path / "out")
    (tmp_path / "empty" / "seq").mkdir(parents=True)
    with pytest.raises(fa.FusionAdapterError, match="no GOT-10k results of repetition 1"):
        fa_got10k.import_results(tmp_path / "empty", tmp_path / "out")

    fa_got10k.tracker_class.cache_clear()
    monkeypatch.setitem(sys.modules, "got10k.trackers", None)  # as if the toolkit were not installed
    try:
        with pytest.raises(ToolkitMissingError, match=r"pip install 'fusion-adapter\[got10k\]'"):
            fa_got10k.tracker(_Still())
    finally:
        fa_got10k.tracker_class.cache_clear()


def test_two_runs_never_share_a_result_folder(tmp_path):
    """Regression: every run writes <run>/adapter and the default name was tracker + 'adapter', so scoring
    runs/seed2/adapter after runs/seed1/adapter reported seed 1's results ("Found results, skipping")."""
    names = {fa_got10k.tracker(save_tiny_fused_adapter(tmp_path / run / "adapter", seed=seed), pretrained=True).name
             for run, seed in (("seed1", 1), ("seed2", 2))}  # fmt: skip
    assert len(names) == 2
    again = save_tiny_fused_adapter(tmp_path / "copy" / "adapter", seed=1)  # the same run under another folder
    assert fa_got10k.tracker(again, pretrained=True).name.split("-")[-1] == sorted(names)[0].split("-")[-1]

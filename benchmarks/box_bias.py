"""Box-size bias of frozen and fused tomp_tiny at the scale the online tracker crops at.

    python benchmarks/box_bias.py --benchmark runs/results/synthetic runs/results/runs/tomp_tiny-synthetic-seed*/adapter

The online tracker cuts every search region at 5x the current box, so a network that predicts boxes
too small at that scale zooms in frame after frame until the target leaves the crop: a bias of about
-0.2 in log area was enough to halve the demo's SUC. This script crops test frames at exactly that
scale (no centre or scale jitter), reads the box at the score peak and reports the mean and median of
log(predicted area / true area) on the transparent test classes and the opaque test sequences, for
the frozen tracker and for each adapter given.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np


def log_area_bias(fused, sequences, frozen: bool, samples: int, batch: int = 16) -> np.ndarray:
    """log(predicted / true box area) at the score peak, on ``samples`` triplets of unjittered crops."""
    import torch

    import fusion_adapter as fa
    from fusion_adapter.data.processing import Augmentation, TripletCollate, TripletDataset
    from fusion_adapter.data.sampling import TripletSampler

    binding = fa.trackers.get("tomp_tiny")
    objective = binding.objective
    still = {"train": 0.0, "test": 0.0}
    crop = dataclasses.replace(binding.crop, center_jitter=still, scale_jitter=still)
    sampler = TripletSampler([sequences], max_gap=50, samples_per_epoch=samples, seed=7)
    no_augment = Augmentation(brightness=0.0, grayscale=0.0, flip=0.0)
    triplets = TripletDataset(sampler, crop, binding.normalization, no_augment)
    collate = TripletCollate(crop.crop_size, binding.normalization)
    biases = []
    with torch.no_grad():
        for start in range(0, samples, batch):
            data = collate([triplets[(0, i)] for i in range(start, min(start + batch, samples))])
            if frozen:
                with fused.disabled():
                    out = objective.forward(fused, data)
            else:
                out = objective.forward(fused, data)
            labels = objective.targets(data["test_boxes"])
            ltrb = out["bbox_preds"].reshape(labels["ltrb_target"].shape)[0].flatten(-2)   # (B, 4, F*F)
            peak = out["target_scores"].reshape(labels["label"].shape)[0].flatten(-2).argmax(-1)
            box = ltrb[torch.arange(len(peak)), :, peak] * objective.crop_size
            area = (box[:, 0] + box[:, 2]) * (box[:, 1] + box[:, 3])
            truth = data["test_boxes"][0]
            biases.append(torch.log(area / (truth[:, 2] * truth[:, 3])).numpy())
    return np.concatenate(biases)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("adapters", type=Path, nargs="+", help="trained adapter folders (adapter.json inside)")
    parser.add_argument("--benchmark", type=Path, required=True, help="the rendered totb-mini benchmark")
    parser.add_argument("--samples", type=int, default=192, help="crops per split (default: 192)")
    args = parser.parse_args()

    import torch

    import fusion_adapter as fa
    from fusion_adapter.demo import OPAQUE_TEST_SPLIT

    torch.set_num_threads(1)
    dataset = fa.data.load_totb(args.benchmark)
    splits = {"transparent": fa.data.apply_split(dataset, "totem-test"),
              "opaque": fa.data.apply_split(dataset, OPAQUE_TEST_SPLIT)}
    # The frozen row is the first adapter's fused tracker with the adapter disabled: the bundled tomp_tiny.
    rows = [("frozen tomp_tiny", args.adapters[0], True)] + [(str(path), path, False) for path in args.adapters]
    print("| network | transparent mean | transparent median | opaque mean | opaque median |")
    print("|---|---:|---:|---:|---:|")
    for name, adapter, frozen in rows:
        fused = fa.load_fused(adapter, pretrained=True).eval()
        cells = []
        for sequences in splits.values():
            bias = log_area_bias(fused, sequences, frozen, args.samples)
            cells += [f"{bias.mean():+.2f}", f"{np.median(bias):+.2f}"]
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()

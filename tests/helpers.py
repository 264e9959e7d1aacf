"""Helpers the tests share: TOTB-layout folders written by hand, the tiny training recipe, the data folder."""

from __future__ import annotations

import sys
import types
from pathlib import Path

import cv2
import numpy as np
import tomllib
import torch

from fusion_adapter.train import recipe_from_dict

DATA = Path(__file__).resolve().parent / "data"

#: Classes of the synthetic benchmark the session renders once (conftest's ``synthetic_tiny``):
#: TOTEM's three training classes, one test class of each kind and a second opaque class.
SYNTHETIC_CLASSES = ("Beaker", "GlassBall", "WubbleBubble", "OpaqueBall", "OpaqueBox")

SIZE = (24, 32)  # H, W


def frame_image(index: int) -> np.ndarray:
    """A BGR frame whose red channel encodes the index (survives JPEG)."""
    image = np.zeros((*SIZE, 3), np.uint8)
    image[..., 2] = 40 + 20 * index  # BGR: red
    return image


def write_sequence(
    folder: Path,
    n: int,
    *,
    frame_dir: str = "img",
    digits: int = 5,
    first: int = 1,
    boxes: list[str] | None = None,
    flags: bool = True,
    masks: bool = False,
    ext: str = ".jpg",
) -> Path:
    """A sequence folder with n frames, a groundtruth.txt and (optionally) flag files and masks."""
    frames = folder / frame_dir if frame_dir else folder
    frames.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        cv2.imwrite(str(frames / f"{i + first:0{digits}d}{ext}"), frame_image(i))
        if masks:
            (folder / "mask").mkdir(exist_ok=True)
            cv2.imwrite(str(folder / "mask" / f"{i + first:0{digits}d}.png"), np.full(SIZE, 255, np.uint8))
    lines = boxes if boxes is not None else [f"{2 + i},3,10,8" for i in range(n)]
    (folder / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    if flags:
        (folder / "full_occlusion.txt").write_text(",".join("1" if i == 1 else "0" for i in range(n)))
        (folder / "out_of_view.txt").write_text(",".join("1" if i == 2 else "0" for i in range(n)))
    return folder


def make_totb(root: Path, classes=("Beaker", "Bulb"), per_class: int = 2, n: int = 4) -> Path:
    """A TOTB-layout root with a class folder level and per-sequence attributes.txt."""
    for c in classes:
        for k in range(1, per_class + 1):
            seq = write_sequence(root / c / f"{c}_{k}", n, masks=(c == "Beaker"))
            (seq / "attributes.txt").write_text(",".join("1" if j in (0, k) else "0" for j in range(12)) + "\n")
    return root


TINY_RECIPE = """
name = "tiny-test"
seed = 7
[tracker]
name = "tomp_tiny"
[side]
name = "trans2seg_tiny"
[adapter]
d_model = 32
num_layers = 1
nhead = 4
dim_feedforward = 64
projection_dim = 64
[data]
max_gap = 4
num_workers = 0
[[data.datasets]]
name = "synthetic"
kind = "totb"
split = "totem-train"
[augment]
blur = 0.2
[[steps]]
name = "side-only"
side_only = true
epochs = 1
samples_per_epoch = 4
batch_size = 2
lr = 1e-3
[[steps]]
name = "fused"
epochs = 2
samples_per_epoch = 4
batch_size = 2
lr = 1e-3
"""


def tiny_recipe(root: Path, **top: object):
    data = tomllib.loads(TINY_RECIPE)
    data.update(top)
    return recipe_from_dict(data, {"synthetic": str(root)})


def save_pytracking_checkpoint(
    path: Path, state_dict: dict, net_type: str, constructor: tuple[str, str, dict], legacy: bool = False
) -> None:
    """torch.save a checkpoint shaped like pytracking's: the weights under 'net', and pickled objects of a fake
    ``ltr`` package (a NetConstructor, a statistics AverageMeter) that nothing here may import or run."""
    names = ["ltr", "ltr.admin", "ltr.admin.model_constructor", "ltr.admin.stats"]
    modules = {name: types.ModuleType(name) for name in names}

    class NetConstructor:
        def __init__(self, fun_name, fun_module, args, kwds):
            self.fun_name, self.fun_module, self.args, self.kwds = fun_name, fun_module, args, kwds

    class AverageMeter:
        def __init__(self):
            self.avg, self.count = 0.5, 3

    for cls, module in ((NetConstructor, "ltr.admin.model_constructor"), (AverageMeter, "ltr.admin.stats")):
        cls.__module__ = module
        cls.__qualname__ = cls.__name__
        setattr(modules[module], cls.__name__, cls)
    sys.modules.update(modules)
    fun_name, fun_module, kwds = constructor
    try:
        checkpoint = {
            "epoch": 300,
            "actor_type": f"{net_type}Actor",
            "net_type": net_type,
            "net": state_dict,
            "net_info": None,
            "constructor": NetConstructor(fun_name, fun_module, (), kwds),
            "stats": {"train": {"Loss/total": AverageMeter()}},
        }
        torch.save(checkpoint, path, _use_new_zipfile_serialization=not legacy)
    finally:
        for name in names:
            sys.modules.pop(name, None)


#: The small adapter options the integration tests use (tomp_tiny + trans2seg_tiny: 8,000 weights).
TINY_ADAPTER_OPTIONS = dict(d_model=16, num_layers=1, nhead=2, dim_feedforward=32, projection_dim=32)


def save_tiny_fused_adapter(directory: Path, seed: int = 0) -> Path:
    """A seeded, untrained tomp_tiny + bundled trans2seg_tiny adapter saved with fa.save_adapter (load_fused
    with pretrained=True rebuilds the whole fused tracker from it)."""
    import fusion_adapter as fa

    torch.manual_seed(seed)
    side = fa.side_branches.create("trans2seg_tiny", pretrained=True)
    adapter = fa.FeatureFusionAdapter.for_tracker("tomp_tiny", side, **TINY_ADAPTER_OPTIONS)
    return fa.save_adapter(directory, adapter, tracker="tomp_tiny", side=side)


def objective_batch(objective, sequences: int = 2, seed: int = 0, frames: list[int] | None = None) -> dict:
    """A training batch of random crops of an objective's size and frame counts, boxes near the crop centre, and
    ``meta`` naming ``frames`` (default 1..train+test frames) of each sequence (its proposals' seed)."""
    generator = torch.Generator().manual_seed(seed)
    size = objective.crop_size
    box = torch.tensor([size * 0.4, size * 0.35, size * 0.2, size * 0.25])
    train, test = objective.num_train_frames, objective.num_test_frames
    frames = list(range(1, train + test + 1)) if frames is None else frames
    return {
        "train_images": torch.randn(train, sequences, 3, size, size, generator=generator),
        "test_images": torch.randn(test, sequences, 3, size, size, generator=generator),
        "train_boxes": box + torch.randn(train, sequences, 4, generator=generator),
        "test_boxes": box + 3 * torch.randn(test, sequences, 4, generator=generator),
        "meta": [{"dataset": "synthetic", "sequence": f"seq{i}", "frames": frames, "index": i}
                 for i in range(sequences)],
    }

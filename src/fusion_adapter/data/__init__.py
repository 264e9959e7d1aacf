"""Sequence datasets: TOTB, LaSOT, GOT-10k, image folders and video files, with named splits; RGB-D and
RGB-T benchmarks (DepthTrack, VOT-RGBD, LasHeR, RGBT234) as stacked H x W x (3 + C) frames.

    ds = fa.data.load_dataset("totb", "TOTB", split="totem-test", on_error="skip")   # or fa.data.load_totb(...)
    print(ds.summary())
    seq = ds["Beaker_1"]; image = seq.frame(0); box = seq.init_box

Dataset kinds are a registry, like trackers and side branches: :func:`dataset_kinds` lists them,
:func:`register_dataset` (or the entry-point group ``fusion_adapter.datasets``) adds a reader, built on the
folder helpers of :mod:`fusion_adapter.data.folders`. Training crops and sampling live in
:mod:`~fusion_adapter.data.sampling` and :mod:`~fusion_adapter.data.processing`, frame sources and the
sequence record in :mod:`~fusion_adapter.data.sequence`, the synthetic renderer in
:mod:`~fusion_adapter.data.synthetic`.
"""

from .dataset import (
    SPLITS,
    TOTB_CLASSES,
    TOTEM_TEST_CLASSES,
    TOTEM_TRAIN_CLASSES,
    Dataset,
    DatasetError,
    DataWarning,
    SkippedSequence,
    apply_split,
    get_split,
)
from .multimodal import (
    DepthPreprocessing,
    ThermalPreprocessing,
    aux_channels,
    load_depthtrack,
    load_lasher,
    load_rgbt234,
    load_vot_rgbd,
    prepare_depth,
)
from .readers import (
    dataset_kinds,
    load_dataset,
    load_got10k,
    load_image_folder,
    load_lasot,
    load_totb,
    load_video,
    parse_boxes,
    register_dataset,
)
from .sequence import ATTRIBUTE_NAMES, ATTRIBUTES, FrameReadError, TrackingSequence

__all__ = [
    "ATTRIBUTES",
    "ATTRIBUTE_NAMES",
    "SPLITS",
    "TOTB_CLASSES",
    "TOTEM_TEST_CLASSES",
    "TOTEM_TRAIN_CLASSES",
    "DataWarning",
    "Dataset",
    "DatasetError",
    "DepthPreprocessing",
    "FrameReadError",
    "SkippedSequence",
    "ThermalPreprocessing",
    "TrackingSequence",
    "apply_split",
    "aux_channels",
    "dataset_kinds",
    "get_split",
    "load_dataset",
    "load_depthtrack",
    "load_got10k",
    "load_image_folder",
    "load_lasher",
    "load_lasot",
    "load_rgbt234",
    "load_totb",
    "load_video",
    "load_vot_rgbd",
    "parse_boxes",
    "prepare_depth",
    "register_dataset",
]

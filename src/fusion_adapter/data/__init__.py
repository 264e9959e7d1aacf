"""Sequence datasets: TOTB, LaSOT, GOT-10k, image folders and video files, with named splits.

ds = fa.data.load_totb("TOTB", split="totem-test", on_error="skip")
print(ds.summary())
seq = ds["Beaker_1"]; image = seq.frame(0); box = seq.init_box

Training data: ``TripletSampler`` draws 2 train + 1 test frames per sample, ``TripletDataset`` /
``make_loader`` cut the jittered crops and augment them in batches (kornia).
"""

from .dataset import (
    SPLITS,
    TOTB_CLASSES,
    TOTEM_TEST_CLASSES,
    TOTEM_TRAIN_CLASSES,
    Dataset,
    DatasetError,
    SkippedSequence,
    Split,
    apply_split,
    get_split,
    video_index,
)
from .processing import (
    Augmentation,
    CropSettings,
    TripletCollate,
    TripletDataset,
    cut_region,
    jittered_crop_box,
    make_loader,
)
from .readers import (
    DATASETS,
    build_sequence,
    find_frames,
    load_dataset,
    load_got10k,
    load_image_folder,
    load_lasot,
    load_totb,
    load_video,
    parse_attribute_line,
    parse_boxes,
    parse_flags,
    read_attribute_table,
)
from .sampling import EpochBatchIndices, SamplingError, Triplet, TripletSampler, sample_rng, usable_frames
from .sequence import (
    ATTRIBUTE_NAMES,
    ATTRIBUTES,
    FrameReadError,
    FrameSource,
    ImageFrames,
    TrackingSequence,
    VideoFrames,
    count_video_frames,
    read_image,
)

__all__ = [
    "Augmentation",
    "CropSettings",
    "EpochBatchIndices",
    "SamplingError",
    "Triplet",
    "TripletCollate",
    "TripletDataset",
    "TripletSampler",
    "cut_region",
    "jittered_crop_box",
    "make_loader",
    "sample_rng",
    "usable_frames",
    "ATTRIBUTES",
    "ATTRIBUTE_NAMES",
    "DATASETS",
    "SPLITS",
    "TOTB_CLASSES",
    "TOTEM_TEST_CLASSES",
    "TOTEM_TRAIN_CLASSES",
    "Dataset",
    "DatasetError",
    "FrameReadError",
    "FrameSource",
    "ImageFrames",
    "TrackingSequence",
    "SkippedSequence",
    "Split",
    "VideoFrames",
    "apply_split",
    "build_sequence",
    "count_video_frames",
    "find_frames",
    "get_split",
    "load_dataset",
    "load_got10k",
    "load_image_folder",
    "load_lasot",
    "load_totb",
    "load_video",
    "parse_attribute_line",
    "parse_boxes",
    "parse_flags",
    "read_attribute_table",
    "read_image",
    "video_index",
]

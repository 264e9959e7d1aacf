"""The online-tracking settings DiMP's and ATOM's trackers share, under pytracking's parameter-file names.

Sampling (sample size, search area, border handling), first-frame augmentation and the sample memory,
localisation on the score map and IoU-Net box refinement work the same in both families; a family's
parameter dataclass derives from :class:`OnlineTrackerParams`, adds its own classifier settings and
redeclares the fields whose defaults differ from dimp50's (ATOM: its augmentation, memory size, update
interval).
"""

from __future__ import annotations

from dataclasses import dataclass

from ...errors import FusionAdapterError
from .augmentation import DIMP_AUGMENTATION, AugmentationParams
from .iou_refine import BoxRefinementParams
from .localization import DEFAULT_LOCALIZATION, LocalizationParams
from .patches import BORDER_MODES

__all__ = ["OnlineTrackerParams"]

# The flat fields below are pytracking's parameter-file names; their defaults are these settings' own.
_REFINE = BoxRefinementParams()


@dataclass
class OnlineTrackerParams:
    """Settings shared by DiMP's and ATOM's online trackers (defaults: pytracking's dimp50 file, where ATOM's
    differs ATOMTrackerParams redeclares the field).

    ``image_sample_size`` None means the network's crop size. pytracking's dimp50 and ATOM files set no
    border mode, i.e. 'replicate'.
    """

    image_sample_size: int | None = None
    search_area_scale: float = 5.0
    border_mode: str = "replicate"
    patch_max_scale_change: float | None = None
    # First-frame augmentation and the sample memory.
    use_augmentation: bool = True
    augmentation: AugmentationParams = DIMP_AUGMENTATION
    update_classifier: bool = True
    train_skipping: int = 20
    sample_memory_size: int = 50
    learning_rate: float = 0.01
    init_samples_minimum_weight: float | None = 0.25
    # Localisation.
    advanced_localization: bool = True
    target_not_found_threshold: float = DEFAULT_LOCALIZATION.target_not_found_threshold
    distractor_threshold: float = DEFAULT_LOCALIZATION.distractor_threshold
    hard_negative_threshold: float = DEFAULT_LOCALIZATION.hard_negative_threshold
    target_neighborhood_scale: float = DEFAULT_LOCALIZATION.target_neighborhood_scale
    displacement_scale: float = DEFAULT_LOCALIZATION.displacement_scale
    hard_negative_learning_rate: float = 0.02
    update_scale_when_uncertain: bool = True
    target_inside_ratio: float = 0.2
    # IoU-Net box refinement.
    use_iou_net: bool = True
    iounet_augmentation: bool = False
    iounet_k: int = _REFINE.iounet_k
    num_init_random_boxes: int = _REFINE.num_init_random_boxes
    box_jitter_pos: float = _REFINE.box_jitter_pos
    box_jitter_sz: float = _REFINE.box_jitter_sz
    maximal_aspect_ratio: float = _REFINE.maximal_aspect_ratio
    box_refinement_iter: int = _REFINE.box_refinement_iter
    box_refinement_step_length: float | tuple[float, float] = _REFINE.box_refinement_step_length
    box_refinement_step_decay: float = _REFINE.box_refinement_step_decay
    box_refinement_space: str = _REFINE.box_refinement_space
    seed: int = 0
    device: str | None = None

    def __post_init__(self) -> None:
        if self.border_mode not in BORDER_MODES:
            raise FusionAdapterError(f"border_mode must be one of {BORDER_MODES}, got {self.border_mode!r}")
        if not isinstance(self.augmentation, AugmentationParams):
            raise TypeError("augmentation must be a trackers.common.AugmentationParams (e.g. DIMP_AUGMENTATION)")
        if self.search_area_scale <= 0:
            raise FusionAdapterError(f"search_area_scale must be > 0, got {self.search_area_scale}")
        if self.patch_max_scale_change is not None and self.patch_max_scale_change < 1:
            raise FusionAdapterError(f"patch_max_scale_change must be >= 1 or None, got {self.patch_max_scale_change}")
        if self.train_skipping < 1:
            raise FusionAdapterError(f"train_skipping must be >= 1, got {self.train_skipping}")
        if not 0.0 <= self.target_inside_ratio <= 0.5:
            raise FusionAdapterError(f"target_inside_ratio must be in [0, 0.5], got {self.target_inside_ratio}")
        samples = self.augmentation.num_samples if self.use_augmentation else 1
        if self.update_classifier and self.sample_memory_size < samples + 1:
            raise FusionAdapterError(
                f"sample_memory_size {self.sample_memory_size} cannot hold the {samples} initial samples and a new one"
            )
        self.box_refinement  # noqa: B018 (building it validates the refinement settings)

    @property
    def localization(self) -> LocalizationParams:
        """The thresholds of :func:`.localization.localize`."""
        return LocalizationParams.of(self)

    @property
    def box_refinement(self) -> BoxRefinementParams:
        """The settings of :func:`.iou_refine.refine_box`."""
        return BoxRefinementParams.of(self)

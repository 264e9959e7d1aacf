"""pytracking: a parameter file's ``fused(params.net, adapter_dir)`` runs a fused network in pytracking's own tracker
pattern (lazy NetWrapper, reload per tracker, memory frames re-fused from cache), ``fa.attach`` takes pytracking's
ToMPnet class with the ``tomp50`` binding, and result files load both ways.

pytracking is not on PyPI (its name there is another project), so the tests run on stand-ins written from its
published interfaces: ``NetWrapper`` / ``NetWithBackbone`` (``initialize()``, ``load_network()``, lazy ``.net``,
attribute fall-through, ``extract_backbone`` on 0..255 images), ``ToMPnet`` (``feature_extractor``, ``head``,
``extract_backbone_features``, ``get_backbone_head_feat``), the ToMP tracker's calls (``params.net.initialize()`` once
per tracker, backbone features of each new crop, memory features through ``head.extract_head_feat`` every frame), the
runner's result files (``<seq>.txt`` integer boxes, tab separated; ``_time.txt``; ``_object_presence_scores.txt``)
and the analysis' reader (tab or comma separated floats) and LaSOT-style rules.
"""

from __future__ import annotations

import pickle
import sys
import types
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

import fusion_adapter as fa
from fusion_adapter.integrations import TrainingModeWarning, fused_for_tracking
from fusion_adapter.integrations import pytracking as fa_pytracking
from fusion_adapter.trackers.tomp.training import gaussian_labels, ltrb_targets
from tests.helpers import TINY_ADAPTER_OPTIONS, save_pytracking_checkpoint, save_tiny_fused_adapter

MEAN, STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
CROP = 160  # tomp_tiny's crop size


# ---------------------------------------------------------------------------------------- stand-ins of pytracking
class ToMPnet(nn.Module):
    """pytracking's ltr ToMPnet: a backbone and a head under pytracking's names (a class foreign to the library)."""

    def __init__(self, feature_extractor: nn.Module, head: nn.Module, head_layer: str = "layer3") -> None:
        super().__init__()
        self.feature_extractor = feature_extractor
        self.head = head
        self.head_layer = [head_layer]
        self.output_layers = [head_layer]

    def extract_backbone_features(self, im: torch.Tensor, layers: list[str] | None = None) -> dict:
        return self.feature_extractor(im, self.output_layers if layers is None else layers)

    def get_backbone_head_feat(self, backbone_feat: dict) -> torch.Tensor:
        return backbone_feat[self.head_layer[0]]


LOADS: list[ToMPnet] = []


def tompnet_tiny() -> ToMPnet:
    """The builder a checkpoint's NetConstructor names (pytracking's ``ltr.models.tracking.tompnet.tompnet50``):
    a new network with random weights each call, which the checkpoint's weights then replace."""
    random = fa.trackers.create("tomp_tiny")
    net = ToMPnet(random.feature_extractor, random.head)
    LOADS.append(net)
    return net


def load_network(net_path: str, **kwargs) -> ToMPnet:
    """pytracking.utils.loading.load_network before torch 2.6 (a stand-in: the bundled tomp_tiny weights)."""
    net = tompnet_tiny()
    net.load_state_dict(fa.trackers.create("tomp_tiny", pretrained=True).state_dict())
    return net


def pytracking_checkpoint(path: Path, pretrained: bool = True) -> Path:
    """A tomp_tiny checkpoint shaped like pytracking's: weights under 'net' and a pickled NetConstructor naming
    :func:`tompnet_tiny` (pytracking's own torch.load refuses it on torch >= 2.6)."""
    state = fa.trackers.create("tomp_tiny", pretrained=pretrained).state_dict()
    save_pytracking_checkpoint(path, state, "ToMPnet", ("tompnet_tiny", __name__, {}))
    return path


class NetWrapper:
    """pytracking.features.net_wrappers.NetWrapper: ``.net`` is None until ``initialize()`` loads it; attributes it
    lacks fall through to ``.net``."""

    _rec_iter = 0

    def __init__(self, net_path, use_gpu=True, initialize=False, **kwargs):
        self.net_path = net_path
        self.use_gpu = use_gpu
        self.net = None
        self.net_kwargs = kwargs
        if initialize:
            self.initialize()

    def __getattr__(self, name):
        if self._rec_iter > 0:  # a lookup of a missing attribute while .net is being looked up
            self._rec_iter = 0
            return None
        self._rec_iter += 1
        try:
            return getattr(self.net, name)
        finally:
            self._rec_iter = 0

    def load_network(self):
        self.net = load_network(self.net_path, **self.net_kwargs)
        if self.use_gpu:
            self.cuda()
        self.eval()

    def initialize(self):
        self.load_network()


class NetWithBackbone(NetWrapper):
    """pytracking's NetWithBackbone: ``extract_backbone`` normalises 0..255 RGB crops and runs the backbone."""

    def __init__(self, net_path, use_gpu=True, initialize=False, image_format="rgb", mean=MEAN, std=STD, **kwargs):
        super().__init__(net_path, use_gpu, initialize, **kwargs)
        self.image_format = image_format
        self._mean = torch.tensor(mean).view(1, -1, 1, 1)
        self._std = torch.tensor(std).view(1, -1, 1, 1)

    def initialize(self, image_format="rgb", mean=MEAN, std=STD):
        super().initialize()

    def preprocess_image(self, im: torch.Tensor) -> torch.Tensor:
        return (im / 255 - self._mean) / self._std

    def extract_backbone(self, im: torch.Tensor):
        return self.net.extract_backbone_features(self.preprocess_image(im))


class TrackerParams:
    """pytracking.utils.TrackerParams: a plain attribute bag."""


class ToMP:
    """The call pattern of pytracking's ToMP tracker (unmodified there): ``initialize_features`` once per tracker,
    backbone features of each new crop, the memory's backbone features through ``head.extract_head_feat`` again every
    frame, then the head's filter predictor, classifier and box regressor. Crops are the whole frame resized."""

    def __init__(self, params: TrackerParams) -> None:
        self.params = params

    def initialize_features(self) -> None:
        if not getattr(self, "features_initialized", False):
            self.params.net.initialize()
        self.features_initialized = True

    def _crop(self, image: np.ndarray) -> torch.Tensor:
        im = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float()
        return F.interpolate(im, size=(CROP, CROP), mode="bilinear", align_corners=False)

    def _crop_box(self, box: np.ndarray) -> torch.Tensor:
        scale = np.array([CROP / self.image_wh[0], CROP / self.image_wh[1]] * 2)
        return torch.tensor(np.asarray(box, dtype=np.float64) * scale, dtype=torch.float32)

    def initialize(self, image: np.ndarray, info: dict) -> dict:
        self.initialize_features()
        self.net = self.params.net
        self.image_wh = (image.shape[1], image.shape[0])
        self.box = list(info["init_bbox"])
        with torch.no_grad():
            init_x = self.net.get_backbone_head_feat(self.net.extract_backbone(self._crop(image)))
        self.memory, self.memory_boxes = init_x, self._crop_box(self.box)[None]
        return {"time": 0.0}

    def track(self, image: np.ndarray, info: dict | None = None) -> dict:
        with torch.no_grad():
            test_x = self.net.get_backbone_head_feat(self.net.extract_backbone(self._crop(image)))
            train_feat = self.net.head.extract_head_feat(self.memory)
            self.test_feat = self.net.head.extract_head_feat(test_x)
            labels = gaussian_labels(self.memory_boxes, 10, 16, 0.05).unsqueeze(1)
            ltrb, _ = ltrb_targets(self.memory_boxes, 10, 16, CROP)
            cls_w, breg_w, cls_enc, breg_enc = self.net.head.get_filter_and_features_in_parallel(
                train_feat, self.test_feat, num_gth_frames=1, train_label=labels, train_ltrb_target=ltrb
            )
            scores = self.net.head.classifier(cls_enc, cls_w)
            self.net.head.bb_regressor(breg_enc, breg_w)
        # sample_memory_size 2: the first frame and the latest one
        self.memory = torch.cat([self.memory[:1], test_x])
        self.memory_boxes = torch.cat([self.memory_boxes[:1], self._crop_box(self.box)[None]])
        return {"target_bbox": list(self.box), "object_presence_score": float(scores.max())}


@pytest.fixture
def standin_pytracking(monkeypatch):
    """The stand-in modules under pytracking's import paths (what a parameter file imports)."""
    names = ("pytracking", "pytracking.features", "pytracking.features.net_wrappers", "pytracking.utils")
    modules = {name: types.ModuleType(name) for name in names}
    modules["pytracking.features.net_wrappers"].NetWrapper = NetWrapper
    modules["pytracking.features.net_wrappers"].NetWithBackbone = NetWithBackbone
    modules["pytracking.utils"].TrackerParams = TrackerParams
    for name, module in modules.items():
        monkeypatch.setitem(sys.modules, name, module)
    LOADS.clear()
    yield
    LOADS.clear()


@pytest.fixture(scope="module")
def adapter_dir(tmp_path_factory) -> Path:
    return save_tiny_fused_adapter(tmp_path_factory.mktemp("pytracking") / "adapter")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    return pytracking_checkpoint(tmp_path_factory.mktemp("pytracking-net") / "tomp_tiny.pth.tar")


def _parameter_file(adapter_dir: Path, checkpoint: Path, **options):
    """What a user writes in pytracking/parameter/tomp/tomp_fused.py (the runner calls it once per sequence)."""

    def parameters() -> TrackerParams:
        from pytracking.features.net_wrappers import NetWithBackbone
        from pytracking.utils import TrackerParams

        from fusion_adapter.integrations import pytracking as fa_pytracking

        params = TrackerParams()
        params.net = NetWithBackbone(net_path=str(checkpoint), use_gpu=False)
        params.net = fa_pytracking.fused(params.net, adapter_dir, **options)
        return params

    return parameters


def _reference_head_features(adapter_dir: Path, image: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """(fused, plain) head features of ``image``'s crop from fa.load_fused, outside any pytracking code."""
    fused = fa.load_fused(adapter_dir, pretrained=True).eval()
    crop = ToMP(None)._crop(image)
    with torch.no_grad():
        normalised = (crop / 255 - torch.tensor(MEAN).view(1, -1, 1, 1)) / torch.tensor(STD).view(1, -1, 1, 1)
        backbone = fused.get_backbone_head_feat(fused.extract_backbone_features(normalised))
        features = fused.head.extract_head_feat(backbone)
        with fused.disabled():
            plain = fused.head.extract_head_feat(backbone)  # the same backbone features: the adapter is the difference
    return features, plain


def test_parameter_file_fuses_every_network_pytracking_loads_with_one_adapter_pass_per_new_frame(
    standin_pytracking, adapter_dir, checkpoint, synthetic_tiny
):
    sequence = fa.data.load_totb(synthetic_tiny)["Beaker_1"]
    frames = [sequence.frame(i) for i in range(len(sequence))]
    params = _parameter_file(adapter_dir, checkpoint)()
    wrapper = params.net
    assert isinstance(wrapper, NetWithBackbone) and type(wrapper).__name__ == "FusedNetWithBackbone"
    assert wrapper.net is None and wrapper.fused_model is None and not LOADS  # lazy until the tracker initialises

    tracker = ToMP(params)
    tracker.initialize(frames[0], {"init_bbox": sequence.init_box})
    fused = wrapper.fused_model
    assert len(LOADS) == 1 and wrapper.net is fused and fused.net is LOADS[0]
    assert fused.adapter.training is False  # loaded for tracking: eval mode
    hooks = fused.hooks
    for k, frame in enumerate(frames[1:], start=1):
        out = tracker.track(frame)
        # frame 1 fuses the first memory frame and itself; every later frame only itself (memory from cache)
        assert hooks.fused_computed == k + 1 and hooks.fused_reused == 2 * (k - 1)  # memory: two frames
        assert np.isfinite(out["object_presence_score"])
    features, plain = _reference_head_features(adapter_dir, frames[-1])
    torch.testing.assert_close(tracker.test_feat, features, rtol=0, atol=1e-6)  # the adapter really ran
    assert not torch.allclose(tracker.test_feat, plain, atol=1e-3)

    again = ToMP(params)  # a new tracker on the same params (pytracking's next object or sequence): a reload
    again.initialize(frames[0], {"init_bbox": sequence.init_box})
    assert len(LOADS) == 2 and wrapper.fused_model is not fused and wrapper.fused_model.net is LOADS[1]
    assert fused.attached is False  # taken out of the network the reload replaced ...
    assert not LOADS[0].head.feature_extractor._forward_hooks and not LOADS[0].feature_extractor._forward_hooks
    again.track(frames[1])
    assert wrapper.fused_model.hooks.fused_computed == 2  # ... and fusing the new one

    fresh = _parameter_file(adapter_dir, checkpoint)()  # the runner builds params anew per sequence
    ToMP(fresh).initialize(frames[0], {"init_bbox": sequence.init_box})
    assert len(LOADS) == 3 and fresh.net.fused_model.net is LOADS[2]


def test_tracking_with_the_adapter_in_training_mode_warns_once(
    standin_pytracking, adapter_dir, checkpoint, synthetic_tiny
):
    sequence = fa.data.load_totb(synthetic_tiny)["Beaker_1"]
    params = _parameter_file(adapter_dir, checkpoint)()
    tracker = ToMP(params)
    tracker.initialize(sequence.frame(0), {"init_bbox": sequence.init_box})
    with warnings.catch_warnings():
        warnings.simplefilter("error", TrainingModeWarning)
        tracker.track(sequence.frame(1))  # eval mode: no warning
    params.net.fused_model.train()  # someone trains it back on
    with pytest.warns(TrainingModeWarning, match="call fused.eval"):
        tracker.track(sequence.frame(2))
    with warnings.catch_warnings():
        warnings.simplefilter("error", TrainingModeWarning)
        tracker.track(sequence.frame(3))  # once per adapter


def test_fused_refuses_what_is_not_a_network_wrapper_and_adapters_without_hook_points(standin_pytracking, tmp_path):
    side = fa.side_branches.create("trans2seg_tiny", pretrained=True)
    adapter = fa.FeatureFusionAdapter.for_tracker("tomp_tiny", side, **TINY_ADAPTER_OPTIONS)
    with pytest.raises(fa.FusionAdapterError, match="not the network"):
        fa_pytracking.fused(fa.trackers.create("tomp_tiny"), adapter, tracker="tomp_tiny", side=side)
    with pytest.raises(fa.FusionAdapterError, match=r"no load_network\(\)/net_path"):
        fa_pytracking.fused(object(), adapter, tracker="tomp_tiny", side=side)
    wrapper = NetWithBackbone(net_path="x", use_gpu=False)
    with pytest.raises(fa.FusionAdapterError, match="needs the hook points"):
        fa_pytracking.fused(wrapper, adapter, side=side)
    with pytest.raises(fa.FusionAdapterError, match="needs the side branch"):
        fa_pytracking.fused(wrapper, adapter, tracker="tomp_tiny")
    with pytest.raises(fa.FusionAdapterError, match="adapter directory holds"):
        fa_pytracking.fused(wrapper, tmp_path / "missing")
    wrapper.initialize()  # a wrapper already holding its network is fused right away
    fa_pytracking.fused(wrapper, adapter, tracker="tomp_tiny", side=side)
    assert wrapper.net is wrapper.fused_model and wrapper.fused_model.net is LOADS[-1]


def test_checkpoints_that_pytrackings_own_loading_refuses_load_weights_only(standin_pytracking, checkpoint):
    """With torch >= 2.6 pytracking's load_network fails on every real checkpoint (it pickles a NetConstructor);
    the wrapper reads it weights-only and builds the network with the constructor's builder."""
    with pytest.raises(pickle.UnpicklingError, match="Weights only load failed"):
        torch.load(checkpoint)  # what pytracking's loader does
    net = fa_pytracking.load_network(checkpoint)
    assert isinstance(net, ToMPnet) and net is LOADS[-1]
    bundled = fa.trackers.create("tomp_tiny", pretrained=True).state_dict()
    assert all(torch.equal(v, bundled[k]) for k, v in net.state_dict().items())
    with pytest.raises(FileNotFoundError, match="give net_path as an absolute path"):
        fa_pytracking.load_network("nowhere/tomp_tiny.pth.tar")


def test_the_wrapper_refuses_a_network_other_than_the_trained_ones_and_runs_the_same_one_disabled(
    standin_pytracking, checkpoint, tmp_path
):
    torch.manual_seed(0)
    net = fa.trackers.create("tomp_tiny", pretrained=True)
    side = fa.side_branches.create("trans2seg_tiny", pretrained=True)
    adapter = fa.FeatureFusionAdapter.for_tracker("tomp_tiny", side, **TINY_ADAPTER_OPTIONS)
    fa.attach(net, adapter, side, tracker="tomp_tiny", modules_to_save=["head.classifier"]).save(tmp_path / "run")
    other = _parameter_file(tmp_path / "run", pytracking_checkpoint(tmp_path / "random.pth.tar", pretrained=False))()
    with pytest.raises(fa.FusionAdapterError, match="not the ones this adapter was trained with.*verify=False"):
        other.net.initialize()
    fused_params = _parameter_file(tmp_path / "run", checkpoint)()
    plain_params = _parameter_file(tmp_path / "run", checkpoint, enabled=False)()
    fused_params.net.initialize()
    plain_params.net.initialize()
    assert plain_params.net.fused_model is None and not plain_params.net.net.head.feature_extractor._forward_hooks
    assert fused_params.net.fused_model.modules_to_save == ("head.classifier",)  # an e2e run's modules come along
    images = torch.rand(1, 3, CROP, CROP, generator=torch.Generator().manual_seed(0)) * 255
    reference = fa.load_fused(tmp_path / "run", pretrained=True).eval()
    with torch.no_grad():
        fused, plain = (p.net.head.extract_head_feat(p.net.get_backbone_head_feat(p.net.extract_backbone(images)))
                        for p in (fused_params, plain_params))  # fmt: skip
        normalised = (images / 255 - torch.tensor(MEAN).view(1, -1, 1, 1)) / torch.tensor(STD).view(1, -1, 1, 1)
        backbone = reference.get_backbone_head_feat(reference.extract_backbone_features(normalised))
        expected = reference.head.extract_head_feat(backbone)
        with reference.disabled():
            expected_plain = reference.head.extract_head_feat(backbone)
    assert torch.equal(fused, expected) and torch.equal(plain, expected_plain)


def test_attach_takes_pytrackings_own_tompnet_class_with_the_tomp50_binding():
    spec = fa.HookSpec(image_module="feature_extractor", feature_module="head.feature_extractor")
    assert fa.trackers.get("tomp50").hook_spec == spec == fa.trackers.get("tomp101").hook_spec
    ours = fa.trackers.create("tomp50")  # random weights; pytracking's ToMP-50 has these module names
    theirs = ToMPnet(ours.feature_extractor, ours.head).eval()
    side = fa.side_branches.create("trans2seg_tiny", pretrained=True)
    torch.manual_seed(0)
    adapter = fa.FeatureFusionAdapter.for_tracker("tomp50", side, **TINY_ADAPTER_OPTIONS)
    images = torch.rand(1, 3, 288, 288, generator=torch.Generator().manual_seed(0))

    def head_features(net):
        return net.head.extract_head_feat(net.get_backbone_head_feat(net.extract_backbone_features(images)))

    with torch.no_grad():
        plain = head_features(theirs)
        fused = fa.attach(theirs, adapter, side, tracker="tomp50").eval()  # the binding's checks pass a foreign class
        fused_features = head_features(fused)
        with fused.disabled():
            assert torch.equal(head_features(fused), plain)
        assert fused_features.shape == plain.shape and not torch.allclose(fused_features, plain, atol=1e-3)
        assert fused.detach() is theirs and torch.equal(head_features(theirs), plain)


# --------------------------------------------------------------------------------------------- result files
def _save_like_pytracking(results_dir: Path, name: str, output: dict) -> None:
    """What pytracking's runner writes per sequence: integer boxes and float times/scores, tab separated."""
    results_dir.mkdir(parents=True, exist_ok=True)
    np.savetxt(results_dir / f"{name}.txt", np.array(output["target_bbox"]).astype(int), delimiter="\t", fmt="%d")
    np.savetxt(results_dir / f"{name}_time.txt", np.array(output["time"], float), delimiter="\t", fmt="%f")
    scores = np.array(output["object_presence_score"], float)
    np.savetxt(results_dir / f"{name}_object_presence_scores.txt", scores, delimiter="\t", fmt="%f")


def _read_like_pytracking(path: Path) -> np.ndarray:
    """pytracking's analysis reader: float rows, tab separated, falling back to commas."""
    for delimiter in ("\t", ","):
        try:
            return np.loadtxt(path, delimiter=delimiter, dtype=np.float64, ndmin=2)
        except ValueError:
            continue
    raise ValueError(f"{path} is not a pytracking results file")


def _score_like_pytracking(pred: np.ndarray, gt: np.ndarray, visible: np.ndarray) -> tuple[float, float, float]:
    """pytracking's analysis on one LaSOT-style sequence (TOTB is read with LaSOT's rules): (SUC, PRE, NPRE)."""
    pred = pred[: len(gt)].copy()
    for i in range(1, len(pred)):  # zero-size boxes take the previous one
        if (pred[i, 2:] == 0).any():
            pred[i] = pred[i - 1]
    pred[0] = gt[0]
    valid = (gt[:, 2:] > 0).all(1) & visible
    tl = np.maximum(pred[:, :2], gt[:, :2])
    br = np.minimum(pred[:, :2] + pred[:, 2:] - 1, gt[:, :2] + gt[:, 2:] - 1)
    inter = np.clip(br - tl + 1, 0, None).prod(1)
    iou = inter / (pred[:, 2:].prod(1) + gt[:, 2:].prod(1) - inter)
    delta = (pred[:, :2] + 0.5 * (pred[:, 2:] - 1)) - (gt[:, :2] + 0.5 * (gt[:, 2:] - 1))
    center, norm = np.hypot(*delta.T), np.hypot(*(delta / gt[:, 2:]).T)
    iou[~valid], center[~valid], norm[~valid] = -1, np.inf, -1
    center[~visible], norm[~visible] = np.inf, np.inf
    success = (iou[:, None] > np.arange(0, 1.05, 0.05)[None]).mean(0)
    precision = (center[:, None] <= np.arange(51)[None]).mean(0)
    normalised = (norm[:, None] <= np.arange(51)[None] / 100).mean(0)
    return 100 * success.mean(), 100 * precision[20], 100 * normalised[20]


def test_result_files_load_both_ways(standin_pytracking, adapter_dir, checkpoint, synthetic_tiny, tmp_path):
    dataset = fa.data.load_totb(synthetic_tiny, split="classes:Opaque*")

    # pytracking's tracker and runner wrote these: fa.eval scores them as they are
    params = _parameter_file(adapter_dir, checkpoint)()
    theirs = tmp_path / "pytracking" / "tomp" / "tomp_fused"
    for sequence in dataset:
        tracker = ToMP(params)
        tracker.initialize(sequence.frame(0), {"init_bbox": sequence.init_box})
        outputs = [tracker.track(sequence.frame(i)) for i in range(1, len(sequence))]
        _save_like_pytracking(theirs, sequence.name, {
            "target_bbox": [list(sequence.init_box)] + [o["target_bbox"] for o in outputs],
            "time": [0.01] * len(sequence),
            "object_presence_score": [1.0] + [o["object_presence_score"] for o in outputs],
        })  # fmt: skip

    # fa.eval's runner wrote these: pytracking's analysis reads and scores them as they are
    ours = tmp_path / "ours"
    tracker = fused_for_tracking(adapter_dir, pretrained=True).online_tracker()
    fa.eval.run_tracker(tracker, dataset, ours, progress=False)

    evaluation = fa.eval.evaluate(dataset, {"pytracking": theirs, "ours": ours})
    for name, folder in (("pytracking", theirs), ("ours", ours)):
        for sequence in dataset:
            pred = _read_like_pytracking(folder / f"{sequence.name}.txt")
            suc, pre, npre = _score_like_pytracking(pred, sequence.gt_boxes, sequence.visible)
            scored = evaluation[name].per_sequence[sequence.name]
            assert (scored.success_auc, scored.precision, scored.norm_precision) == pytest.approx((suc, pre, npre))

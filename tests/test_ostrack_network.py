"""OSTrack network and objective: OSTrack's checkpoints load strictly, and two small networks computed by OSTrack's
own code (``tests/data/ostrack_small_{ce,plain}``: ``VisionTransformerCE`` / ``VisionTransformer``, ``finetune_track``,
``CenterPredictor``) are reproduced output by output, and their training loss."""

from __future__ import annotations

import json
import math

import pytest
import torch
from safetensors.torch import load_file

import fusion_adapter as fa
from fusion_adapter.state_dict import CheckpointError
from fusion_adapter.trackers.ostrack import OSTrackObjective, ctr_point_mask, ostrack_losses
from fusion_adapter.trackers.ostrack.training import generate_heatmap
from tests.helpers import DATA, objective_batch, save_pytracking_checkpoint

SMALL = dict(embed_dim=64, depth=4, num_heads=4, head_channels=32)
FIXTURES = {"ostrack_small_ce": dict(ce_loc=[1, 2]), "ostrack_small_plain": dict(ce_loc=[])}


def _fixture(name: str) -> tuple[dict[str, torch.Tensor], dict]:
    return load_file(str(DATA / f"{name}.safetensors")), json.loads((DATA / f"{name}.json").read_text())


def _checkpoint(tensors: dict[str, torch.Tensor], path) -> str:
    """The fixture's ``net.*`` saved as OSTrack's trainer saves them: under 'net' with pickled foreign objects."""
    state = {k[len("net.") :]: v for k, v in tensors.items() if k.startswith("net.")}
    save_pytracking_checkpoint(path, state, "OSTrack", ("build_ostrack", "lib.models.ostrack", {}))
    return str(path)


@pytest.mark.parametrize("name", sorted(FIXTURES))
def test_small_networks_load_strictly_and_reproduce_ostracks_outputs(name, tmp_path):
    tensors, meta = _fixture(name)
    net = fa.trackers.create("ostrack256", checkpoint=_checkpoint(tensors, tmp_path / "OSTrack_ep0300.pth.tar"),
                             **SMALL, **FIXTURES[name])  # fmt: skip
    assert not net.training
    for run, options in meta["runs"].items():
        with torch.no_grad():
            out = net(tensors["case.template"], tensors["case.search"], ce_template_mask=tensors.get(
                "case.ce_template_mask"), ce_keep_rate=options["ce_keep_rate"])  # fmt: skip
        expected = {k[len(f"out.{run}.") :]: v for k, v in tensors.items() if k.startswith(f"out.{run}.")}
        removed = sorted(k for k in expected if k.startswith("removed_indexes_s."))
        for key in ("pred_boxes", "score_map", "size_map", "offset_map", "backbone_feat"):
            torch.testing.assert_close(out[key], expected[key], atol=1e-5, rtol=0, msg=f"{run} {key}")
        if removed:
            assert len(out["removed_indexes_s"]) == len(removed)
            for index, key in enumerate(removed):
                torch.testing.assert_close(out["removed_indexes_s"][index], expected[key], atol=1e-5, rtol=0)
        else:
            assert "removed_indexes_s" not in out and out["attn"] is None  # OSTrack's plain ViT has neither
        loss = meta["loss"]
        if run == "eval":
            losses = ostrack_losses(out, tensors["loss.search_anno"][-1])
            for mine, theirs in (("total", "Loss/total"), ("loss_giou", "Loss/giou"), ("loss_l1", "Loss/l1"),
                                 ("loss_focal", "Loss/location"), ("mean_iou", "IoU")):  # fmt: skip
                assert float(losses[mine]) == pytest.approx(loss[theirs], rel=1e-5), mine


def test_ostrack_state_dicts_have_ostracks_key_layout():
    from fusion_adapter.trackers.ostrack import (
        OSTRACK256_CONFIG,
        OSTRACK384_CONFIG,
        CenterPredictor,
        OSTrack,
        VisionTransformer,
    )

    for config, template, search in ((OSTRACK256_CONFIG, 64, 256), (OSTRACK384_CONFIG, 144, 576)):
        with torch.device("meta"):  # the layout alone: build_ostrack's initialisation adds no tensors
            net = OSTrack(VisionTransformer(config), CenterPredictor(768, 256, config.search_feat_size, 16), config)
            shapes = {k: tuple(v.shape) for k, v in net.state_dict().items()}
            assert shapes["backbone.pos_embed"] == (1, 197, 768) and shapes["backbone.cls_token"] == (1, 1, 768)
            assert shapes["backbone.pos_embed_z"] == (1, template, 768)
            assert shapes["backbone.pos_embed_x"] == (1, search, 768)
            assert shapes["backbone.patch_embed.proj.weight"] == (768, 3, 16, 16)
            assert shapes["backbone.blocks.11.attn.qkv.weight"] == (2304, 768)
            assert shapes["backbone.blocks.11.mlp.fc1.weight"] == (3072, 768)
            assert shapes["box_head.conv1_ctr.0.weight"] == (256, 768, 3, 3)
            assert shapes["box_head.conv4_size.1.running_var"] == (32,)
            assert shapes["box_head.conv5_offset.weight"] == (2, 32, 1, 1)
            assert len(shapes) == 4 + 2 + 12 * 12 + 2 + 3 * (4 * 7 + 2)


def test_a_checkpoint_of_another_geometry_is_refused_naming_the_mismatch(tmp_path):
    tensors, _ = _fixture("ostrack_small_ce")
    path = _checkpoint(tensors, tmp_path / "small.pth.tar")
    with pytest.raises(
        CheckpointError,
        match=r"(?s)pos_embed_x: checkpoint \(1, 256, 64\), network \(1, 576, 64\).*"
        r"ostrack256 vs ostrack384",
    ):
        fa.trackers.create("ostrack384", checkpoint=path, **SMALL, ce_loc=[1, 2])
    with pytest.raises(TypeError, match="unknown OSTrack option"):
        fa.trackers.create("ostrack256", embed=64)
    with pytest.raises(fa.FusionAdapterError, match="ce_loc must name distinct blocks"):
        fa.trackers.create("ostrack256", **SMALL, ce_loc=[4])


def test_candidate_elimination_keeps_the_ceil_of_the_keep_ratio_per_block():
    torch.manual_seed(0)
    net = fa.trackers.create("ostrack256", **SMALL, ce_loc=[0, 2], ce_keep_ratio=[0.5, 0.9])
    template, search = torch.randn(1, 3, 128, 128), torch.randn(1, 3, 256, 256)
    with torch.no_grad():
        out = net(template, search, ce_template_mask=ctr_point_mask(8))
        kept_all = net(template, search, ce_keep_rate=1.0)
    first, second = out["removed_indexes_s"]
    assert first.shape == (1, 128) and second.shape == (1, 128 - math.ceil(0.9 * 128))
    dropped = torch.cat([first, second], 1).long()[0]
    assert torch.all(out["backbone_feat"][0, 64 + dropped] == 0)  # dropped tokens come back as zeros
    assert kept_all["removed_indexes_s"] == [None, None] and not torch.any(kept_all["backbone_feat"] == 0)
    assert ctr_point_mask(8).nonzero().tolist() == [[0, 27]] and ctr_point_mask(12).nonzero().tolist() == [[0, 65]]


def test_heatmap_is_centernets_gaussian_at_the_rounded_centre():
    heat = generate_heatmap(torch.tensor([[0.40, 0.30, 0.25, 0.20]]), 16)[0]
    assert heat.shape == (16, 16) and heat[round(16 * 0.4)][round(16 * 0.525)] == 1.0
    assert int((heat == 1).sum()) == 1 and float(heat.min()) == 0.0


def test_objective_trains_on_one_template_cut_from_the_train_crop_and_one_search_crop():
    objective = fa.trackers.get("ostrack_tiny").objective
    assert isinstance(objective, OSTrackObjective) and (objective.num_train_frames, objective.num_test_frames) == (1, 1)
    crop = fa.trackers.get("ostrack_tiny").crop
    assert (crop.crop_size, crop.search_area_factor, crop.center_jitter, crop.scale_jitter) == (
        128,
        4.0,
        {"train": 0.0, "test": 3.0},
        {"train": 0.0, "test": 0.25},
    )
    batch = objective_batch(objective, sequences=2)
    template = objective.template(batch["train_images"])
    assert torch.equal(template, batch["train_images"][0, :, :, 32:96, 32:96])  # factor 2 of a factor-4 crop
    torch.manual_seed(0)
    net = fa.trackers.create("ostrack_tiny").train()
    losses = objective.loss(net, batch)
    assert set(losses) == {"total", "loss_giou", "loss_l1", "loss_focal", "mean_iou"}
    losses["total"].backward()
    assert net.backbone.pos_embed_z.grad is not None and net.box_head.conv5_ctr.weight.grad is not None
    wide = OSTrackObjective(fa.trackers.ostrack.ostrack_crop(64, 5.0), feature_sz=4, template_size=32)
    images = torch.arange(64.0).expand(1, 1, 3, 64, 64).clone()
    assert wide.template(images).shape == (1, 3, 32, 32)  # 25.6 px of the crop resampled to 32


def test_two_step_training_moves_only_the_adapter_and_reloads_fused(synthetic_tiny, tmp_path):
    from fusion_adapter.train import TwoStepTrainer, build_fused
    from tests.helpers import tiny_recipe

    recipe = tiny_recipe(synthetic_tiny, tracker={"name": "ostrack_tiny"})
    fused = build_fused(recipe)
    net_before = {k: v.clone() for k, v in fused.net.state_dict().items()}
    adapter_before = {k: v.clone() for k, v in fused.adapter.state_dict().items()}
    result = TwoStepTrainer(fused, recipe, out_dir=tmp_path / "run", progress=False).fit()
    assert all(torch.equal(net_before[k], v) for k, v in fused.net.state_dict().items())  # BatchNorm stats too
    assert any(not torch.equal(adapter_before[k], v) for k, v in fused.adapter.state_dict().items())
    assert {"loss_focal", "loss_giou", "loss_l1"} <= set(result.final_losses)
    torch.manual_seed(recipe.seed)  # the run's network again: the frozen digest it recorded is checked
    reloaded = fa.load_fused(result.adapter_dir, net=fa.trackers.create("ostrack_tiny"), side=list(fused.side))
    assert reloaded.tracker_name == "ostrack_tiny" and reloaded.spec == fa.trackers.get("ostrack_tiny").hook_spec

"""Reduced precision: the setting, auto detection, the adapter's bf16 path, caches, training, records.

Accuracy guards: fused features in bf16 against fp32 at cosine >= 0.999 per map; a bf16 training step
lowers the loss as an fp32 step does on a fixed batch.
"""

from __future__ import annotations

import json
import logging
import os
import re
import subprocess
import sys
import warnings

import pytest
import torch
import torch.nn.functional as F

import fusion_adapter as fa
from fusion_adapter import precision as precisions
from fusion_adapter.cli import main
from fusion_adapter.nn import linear as linear_module
from fusion_adapter.train import RecipeError, TwoStepTrainer, build_fused
from tests.helpers import tiny_recipe
from tests.tiny_models import TINY_SPEC, tiny_adapter

COSINE = 0.999  # the stated tolerance: per map, bf16 against fp32
# What a bf16 run logs; on a CPU without fast bf16 it also says why: "precision: bf16 (CPU lacks ...) for the ..."
BF16_LINE = re.compile(r"precision: bf16( \(.*\))? for the adapter and side branch")


def cosine_per_map(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return F.cosine_similarity(a.float().flatten(1), b.float().flatten(1), dim=1)


@pytest.fixture
def fast_cpu(monkeypatch):
    """Pretend the CPU runs bf16 fast (or not), whatever this machine has."""

    def set_fast(fast: bool) -> None:
        monkeypatch.setattr(precisions, "cpu_fast", lambda name: (fast and name == "bf16", "test CPU"))
        monkeypatch.setattr(precisions, "_WARNED", set())

    return set_fast


@pytest.mark.parametrize(
    ("value", "name"),
    [("fp32", "fp32"), ("BF16", "bf16"), ("float16", "fp16"), ("bfloat16", "bf16"), (torch.bfloat16, "bf16"),
     ("auto", "auto")],
)  # fmt: skip
def test_precision_names_and_aliases(value, name):
    assert precisions.check_precision(value) == name


def test_bad_precisions_name_the_choices(tiny_parts, tmp_path):
    with pytest.raises(fa.FusionAdapterError, match="precision='int8' is unknown; choose one of 'auto', 'fp32'"):
        fa.attach(*tiny_parts, spec=TINY_SPEC, precision="int8")
    with pytest.raises(fa.FusionAdapterError, match="autocast_tracker must be True or False"):
        fa.attach(*tiny_parts, spec=TINY_SPEC, autocast_tracker="yes")
    with pytest.raises(RecipeError, match="precision='half-ish' is unknown; choose one of"):
        tiny_recipe(tmp_path, precision="half-ish")
    assert tiny_recipe(tmp_path, precision="auto").precision == "auto"


def test_auto_picks_bf16_where_it_is_fast_and_says_so(fast_cpu, caplog):
    fast_cpu(True)
    with caplog.at_level(logging.INFO, logger="fusion_adapter"):
        chosen = precisions.resolve("auto", "cpu")
    assert (chosen.name, chosen.requested, chosen.dtype) == ("bf16", "auto", torch.bfloat16)
    assert "precision auto on cpu: bf16 (auto: test CPU)" in caplog.text
    fast_cpu(False)
    assert precisions.resolve("auto").name == "fp32"


def test_bf16_on_a_cpu_without_fast_bf16_warns_once(fast_cpu):
    fast_cpu(False)
    with pytest.warns(precisions.PrecisionWarning, match="slower than fp32"):
        assert precisions.resolve("bf16").name == "bf16"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        precisions.resolve("bf16")  # once per process
    fast_cpu(True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        precisions.resolve("bf16")


def test_this_machines_detection_is_consistent():
    fast, reason = precisions.cpu_fast("bf16")
    flags = precisions.cpu_flags()
    assert fast == (bool({"amx_bf16", "avx512_bf16"} & flags) and linear_module.fused_bf16_available())
    assert reason and precisions.cpu_fast("bf16") == (fast, reason)  # detected once


@pytest.mark.parametrize(("relu", "residual"), [(False, False), (True, False), (False, True)])
def test_bf16_linear_takes_the_portable_path_where_onednn_cannot_run_bf16(monkeypatch, relu, residual):
    """An AVX2-only CPU (or an ONEDNN_MAX_CPU_ISA cap) has no fused bf16 kernel: linear() computes F.linear's
    values there instead of raising 'could not create a primitive descriptor'."""
    torch.manual_seed(0)
    x, weight, bias = (torch.randn(*shape).bfloat16() for shape in ((5, 16), (8, 16), (8,)))
    extra = torch.randn(5, 8).bfloat16() if residual else None
    expected = F.linear(x, weight, bias)
    expected = expected.relu() if relu else expected + extra if residual else expected
    monkeypatch.setattr(linear_module, "fused_bf16_available", lambda: False)
    assert torch.equal(linear_module.linear(x, weight, bias, relu=relu, residual=extra), expected)


def test_onednn_capped_at_avx2_runs_bf16_on_the_portable_path_and_auto_picks_fp32():
    """Under the switches of the CI's portability pass, whatever this CPU is: no fused kernel, bf16 still runs."""
    script = (
        "import torch, fusion_adapter as fa\n"
        "from fusion_adapter import precision as p\n"
        "from fusion_adapter.nn import linear\n"
        "assert not linear.fused_bf16_available()\n"
        "assert p.resolve('auto').name == 'fp32', p.resolve('auto')\n"
        "adapter = fa.FeatureFusionAdapter(main_dim=16, side_dims=(8,), d_model=16, num_layers=1, nhead=4,"
        " dim_feedforward=32).eval()\n"
        "with torch.no_grad(), torch.autocast('cpu', dtype=torch.bfloat16):\n"
        "    out = adapter(torch.randn(1, 16, 4, 4), [torch.randn(1, 8, 4, 4)])\n"
        "assert torch.isfinite(out).all()\n"
    )
    env = {**os.environ, "ONEDNN_MAX_CPU_ISA": "AVX2", "ATEN_CPU_CAPABILITY": "avx2"}
    env.pop("FUSION_ADAPTER_CPU_FAST", None)
    run = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr


@pytest.mark.parametrize(
    "options",
    [{}, {"use_query": False}, {"projection": "none", "d_model": 8}, {"fusion": "ffn"}, {"side_only": True},
     {"side_dims": (6, 5)}],
)  # fmt: skip
def test_adapter_in_bf16_matches_fp32(options):
    torch.manual_seed(0)
    side_dims = options.pop("side_dims", (6,))
    adapter = tiny_adapter(side_dims=side_dims, **options).eval()
    main_map = torch.randn(3, 8, 4, 4)
    sides = [torch.randn(3, c, 8, 8) for c in side_dims]
    with torch.no_grad():
        reference = adapter(main_map, sides)
        cast = precisions.LowPrecisionWeights(adapter, torch.bfloat16)(main_map, sides)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            autocast = adapter(main_map, sides)
    for out in (cast, autocast):
        assert out.dtype == torch.float32  # main's dtype: what the tracker hands in
        assert (cosine_per_map(out, reference) >= COSINE).all()
    assert not torch.equal(cast, reference)  # it did compute in bf16


def test_paper_sized_adapter_in_bf16_matches_fp32():
    torch.manual_seed(0)
    adapter = fa.FeatureFusionAdapter(main_dim=256, side_dims=(256,)).eval()
    main_map, side = torch.randn(2, 256, 6, 6), torch.randn(2, 256, 6, 6)
    with torch.no_grad():
        reference = adapter(main_map, [side])
        cast = precisions.LowPrecisionWeights(adapter, torch.bfloat16)(main_map, [side])
    assert (cosine_per_map(cast, reference) >= COSINE).all()
    norms = cast.flatten(1).norm(dim=1)  # the output norm still lands on the tracker's feature norm
    torch.testing.assert_close(norms, reference.flatten(1).norm(dim=1), rtol=1e-5, atol=0)


def test_fused_features_in_bf16_match_fp32_and_the_tracker_is_untouched(tiny_parts, images):
    net, adapter, side = tiny_parts
    net.eval()
    with torch.no_grad():
        before = net(images)
        fused = fa.attach(net, adapter, side, spec=TINY_SPEC).eval()
        backbone = net.feature_extractor(images)["layer3"]
        fp32 = net.head.feature_extractor(backbone)
        fused.precision = "bf16"
        bf16 = net.head.feature_extractor(net.feature_extractor(images)["layer3"])
        with fused.disabled():
            disabled = net(images)
        whole = fused(images)
    assert bf16.dtype == fp32.dtype == torch.float32
    assert (cosine_per_map(bf16, fp32) >= COSINE).all() and not torch.equal(bf16, fp32)
    assert torch.equal(disabled, before)  # the frozen tracker, bit for bit
    assert whole.dtype == torch.float32  # without autocast_tracker the head computes in float32
    assert fused.precision_record() == {
        "precision": "bfloat16", "precision_requested": "bf16", "tracker_precision": "float32"
    }  # fmt: skip
    fused.autocast_tracker = True
    parameters = dict(net.named_parameters())
    with torch.no_grad():
        assert fused(images).dtype == torch.bfloat16  # the whole network under autocast
        with fused.autocast():
            assert net.head.classifier.weight.dtype == torch.bfloat16  # cast once, in place while inside
        with fused.disabled():
            assert torch.equal(fused(images), before)  # ... but never inside disabled()
    assert all(p is parameters[n] and p.dtype == torch.float32 for n, p in net.named_parameters())
    assert fused.precision_record()["tracker_precision"] == "bfloat16"
    fused.detach()


def test_caches_keep_their_precision_and_never_mix(tiny_parts, images):
    net, adapter, side = tiny_parts
    fused = fa.attach(net, adapter, side, spec=TINY_SPEC).eval()
    hooks = fused.hooks
    with torch.no_grad():
        backbone = net.feature_extractor(images)["layer3"]
        fp32 = net.head.feature_extractor(backbone)
        fused.precision = "bf16"
        with pytest.raises(fa.FusionAdapterError, match="precision changed .* never reused"):
            net.head.feature_extractor(backbone)  # fp32 side features are not used for bf16
        backbone = net.feature_extractor(images)["layer3"]
        assert {s.features[0].dtype for s in hooks.side_cache._items.values()} == {torch.bfloat16}  # as computed
        computed = hooks.fused_computed
        bf16 = net.head.feature_extractor(backbone)
        again = net.head.feature_extractor(backbone.clone())
        assert hooks.fused_computed == computed + 3 and torch.equal(again, bf16)  # bf16 results reused in bf16
        assert not torch.equal(bf16, fp32) and (cosine_per_map(bf16, fp32) >= COSINE).all()
        fused.precision = "fp32"
        backbone = net.feature_extractor(images)["layer3"]
        assert torch.equal(net.head.feature_extractor(backbone), fp32)  # computed again in fp32, no bf16 entry
    assert hooks.fused_computed == computed + 6
    assert all(key.endswith(b"|fp32") for key in hooks.side_cache._items)
    fused.detach()


def test_low_precision_weights_follow_the_adapter(tiny_parts, images):
    net, adapter, side = tiny_parts
    fused = fa.attach(net, adapter, side, spec=TINY_SPEC, precision="bf16").eval()
    with torch.no_grad():
        first = fused(images)
        for p in adapter.parameters():
            p.mul_(0.5)  # an in-place update (an optimizer step): the cached bf16 copy must follow
        second = fused(images)
        fused.precision = "fp32"
        reference = fused(images)
    assert not torch.equal(first, second) and (cosine_per_map(second, reference) >= COSINE).all()
    fused.detach()


def fixed_batch(objective, batch: int = 2) -> dict[str, torch.Tensor]:
    """Random crops of the objective's shape with boxes near the centre (as benchmarks/train.py makes them)."""
    size = objective.crop_size
    generator = torch.Generator().manual_seed(0)
    centre = torch.tensor([size / 2 - 16, size / 2 - 16, 32.0, 32.0])
    return {
        "train_images": torch.rand(objective.num_train_frames, batch, 3, size, size, generator=generator),
        "test_images": torch.rand(objective.num_test_frames, batch, 3, size, size, generator=generator),
        "train_boxes": centre.expand(objective.num_train_frames, batch, 4).clone(),
        "test_boxes": (centre + torch.tensor([6.0, -4.0, 0.0, 0.0])).expand(objective.num_test_frames, batch, 4),
    }


def loss_in_fp32(fused, objective, batch) -> float:
    """The fp32 loss of the current weights: every curve is measured alike."""
    fused.precision = "fp32"
    with torch.no_grad():
        return float(objective.loss(fused, batch)["total"])


def test_a_bf16_training_step_lowers_the_loss_as_fp32_does(synthetic_tiny):
    adapter = {"d_model": 32, "num_layers": 1, "nhead": 4, "dim_feedforward": 64, "projection_dim": 64, "dropout": 0.0}
    curves = {}
    for name in ("fp32", "bf16"):
        fused = build_fused(tiny_recipe(synthetic_tiny, adapter=adapter))  # the same seed: the same adapter
        objective = fused.binding.objective
        batch = fixed_batch(objective)
        optimizer = torch.optim.AdamW(fused.adapter.parameters(), lr=1e-5)
        fused.train()
        curve = [loss_in_fp32(fused, objective, batch)]
        for _ in range(3):
            fused.precision = name
            loss = objective.loss(fused, batch)["total"]
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            curve.append(loss_in_fp32(fused, objective, batch))
        assert all(p.dtype == torch.float32 and p.grad.dtype == torch.float32 for p in fused.adapter.parameters())
        assert all(v.dtype == torch.float32 for state in optimizer.state.values() for v in state.values()
                   if torch.is_tensor(v) and v.is_floating_point())  # fmt: skip
        curves[name] = curve
        fused.detach()
    for curve in curves.values():
        assert all(after < before for before, after in zip(curve, curve[1:]))  # every step lowers the loss
    drops = {name: [a - b for a, b in zip(curve, curve[1:])] for name, curve in curves.items()}
    assert drops["bf16"] == pytest.approx(drops["fp32"], rel=0.05)


def test_trainer_in_bf16_resumes_exactly_and_keeps_the_frozen_weights(synthetic_tiny, tmp_path):
    recipe = tiny_recipe(synthetic_tiny, precision="bf16")

    def train(out, resume=False, recipe=recipe):
        return TwoStepTrainer(build_fused(recipe), recipe, out_dir=out, progress=False).fit(resume=resume)

    straight = train(tmp_path / "straight")
    trainer = TwoStepTrainer(build_fused(recipe), recipe, out_dir=tmp_path / "resumed", progress=False)
    trainer.loop.run(stop_after=2)
    assert trainer.fused.precision.name == "bf16"
    resumed = train(tmp_path / "resumed", resume=True)
    a = fa.load_adapter(tmp_path / "straight" / "adapter")[0].state_dict()
    b = fa.load_adapter(tmp_path / "resumed" / "adapter")[0].state_dict()
    assert all(v.dtype == torch.float32 and torch.equal(v, b[k]) for k, v in a.items())  # float32 master weights
    assert resumed.final_losses == straight.final_losses
    log = (tmp_path / "resumed" / "train.log").read_text()
    assert BF16_LINE.search(log) and "(unchanged)" in log
    with pytest.raises(RecipeError, match="precision"):
        train(tmp_path / "resumed", resume=True, recipe=tiny_recipe(synthetic_tiny, precision="fp32"))


def test_track_records_the_precision_and_refuses_to_mix_precisions(synthetic_tiny, tmp_path, capsys):
    torch.manual_seed(0)
    adapter = fa.FeatureFusionAdapter(main_dim=64, side_dims=(128,), d_model=32, num_layers=1, nhead=4,
                                      dim_feedforward=64)  # fmt: skip
    side = fa.side_branches.create("trans2seg_tiny", pretrained=True)
    fa.save_adapter(tmp_path / "adapter", adapter, tracker="tomp_tiny", side=side)
    out = tmp_path / "fused"
    args = ["track", "--adapter", str(tmp_path / "adapter"), "--dataset-root", str(synthetic_tiny),
            "--split", "classes:Beaker&videos:1", "--out", str(out)]  # fmt: skip
    assert main([*args, "--precision", "bf16"]) == 0
    assert BF16_LINE.search(capsys.readouterr().out)
    record = json.loads((out / "Beaker_1_record.json").read_text())
    assert (record["precision"], record["precision_requested"], record["tracker_precision"]) == (
        "bfloat16", "bf16", "float32"
    )  # fmt: skip
    assert main([*args, "--resume"]) == 1  # an fp32 run never keeps bf16 results
    assert "made with precision 'bfloat16' (this run: 'float32')" in capsys.readouterr().err
    whole = tmp_path / "whole"
    assert main(["track", "--tracker", "tomp_tiny", "--pretrained", "--dataset-root", str(synthetic_tiny),
                 "--split", "classes:Beaker&videos:1", "--out", str(whole), "--precision", "bf16",
                 "--autocast-tracker"]) == 0  # fmt: skip
    record = json.loads((whole / "Beaker_1_record.json").read_text())
    assert (record["precision"], record["tracker_precision"]) == ("bfloat16", "bfloat16")


def test_online_trackers_of_a_fused_model_carry_its_precision(tiny_parts):
    from fusion_adapter.eval.runner import run_provenance

    class Tracker:
        def initialize(self, image, box):
            return None

        def track(self, image):
            return torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=torch.bfloat16), torch.tensor(0.5, dtype=torch.bfloat16)

    tracker = Tracker()
    tracker.provenance = precisions.record(precisions.resolve("bf16"), autocast_tracker=True)
    run = run_provenance(tracker)
    assert (run["precision"], run["tracker_precision"]) == ("bfloat16", "bfloat16")
    assert run_provenance(Tracker())["precision"] == "float32"
    wrapped = precisions.AutocastTracker(Tracker(), precisions.resolve("bf16"))
    box, score = wrapped.track(None)
    assert box.dtype == score.dtype == torch.float32


def test_export_in_fp16_and_a_clear_refusal_for_bf16(tmp_path, capsys):
    from fusion_adapter.export import export_onnx, onnx_session, run_onnx

    torch.manual_seed(2)
    adapter = fa.FeatureFusionAdapter(16, (8,), d_model=32, num_layers=1, nhead=4, dim_feedforward=64).eval()
    out = export_onnx(adapter, tmp_path / "adapter.onnx", feature_size=(6, 6), precision="fp16", check=False)
    main_map, side = torch.randn(2, 16, 5, 7), torch.randn(2, 8, 5, 7)
    with torch.no_grad():
        expected = adapter(main_map, [side])
    got = run_onnx(onnx_session(out), [main_map, side])
    assert got.dtype == torch.float32 and (cosine_per_map(got, expected) >= COSINE).all()
    assert not torch.equal(got, expected) and next(adapter.parameters()).dtype == torch.float32  # a copy went fp16
    fa.save_adapter(tmp_path / "adapter", adapter)
    assert main(["export", str(tmp_path / "adapter"), "--out", str(tmp_path / "b.onnx"), "--precision", "bf16"]) == 1
    assert "no bfloat16 kernels" in capsys.readouterr().err and not (tmp_path / "b.onnx").exists()


def test_trainer_with_the_whole_step_in_bf16(synthetic_tiny, tmp_path):
    from fusion_adapter.train.trainer import _recipe_differences

    recipe = tiny_recipe(synthetic_tiny, precision="bf16", autocast_tracker=True)
    result = TwoStepTrainer(build_fused(recipe), recipe, out_dir=tmp_path / "run", progress=False).fit()
    assert result.steps == 6 and all(torch.isfinite(torch.tensor(v)) for v in result.final_losses.values())
    log = (tmp_path / "run" / "train.log").read_text()
    assert "the frozen tracker in bf16 (autocast_tracker)" in log and "(unchanged)" in log  # frozen weights intact
    older = tiny_recipe(synthetic_tiny).to_dict()
    del older["autocast_tracker"]  # a run of a release before the key: resumes as autocast_tracker = false
    assert _recipe_differences(older, tiny_recipe(synthetic_tiny).to_dict()) == []
    assert _recipe_differences(older, recipe.to_dict()) == [
        "autocast_tracker: False -> True", "precision: 'fp32' -> 'bf16'"
    ]  # fmt: skip

"""Precise RoI Pooling: fixture parity (values and both gradients), edge cases, gradcheck and input validation."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from safetensors import safe_open

from fusion_adapter.nn import PrRoIPool2D
from fusion_adapter.nn import prroi_pool as prroi_module
from fusion_adapter.nn.prroi_pool import prroi_pool2d

FIXTURE = Path(__file__).parent / "data" / "prroi_pool_cases.safetensors"


def _load_cases() -> list[dict]:
    with safe_open(str(FIXTURE), "pt") as f:
        cases = json.loads(f.metadata()["cases"])
        for case in cases:
            n = case["case"]
            for key in ("features", "rois", "grad_output", "output", "grad_features", "grad_rois"):
                case[key] = f.get_tensor(f"case{n}.{key}")
    return cases


CASES = _load_cases()


def _run(features: torch.Tensor, rois: torch.Tensor, ph: int, pw: int, scale: float, grad_output=None):
    features = features.detach().clone().requires_grad_()
    rois = rois.detach().clone().requires_grad_()
    out = PrRoIPool2D(ph, pw, scale)(features, rois)
    if grad_output is None:
        grad_output = torch.ones_like(out)
    (out * grad_output).sum().backward()
    return out, features.grad, rois.grad


# float32: atol 5e-5 (bins a few hundredths wide lose digits to float32 bin borders, see the fixture metadata);
# float64 from the same float32 inputs: only the float32 storage of the expected values remains.
@pytest.mark.parametrize("dtype, atol", [(torch.float32, 5e-5), (torch.float64, 1e-6)], ids=["float32", "float64"])
@pytest.mark.parametrize("case", CASES, ids=[f"case{c['case']}" for c in CASES])
def test_fixture_cases(case: dict, dtype: torch.dtype, atol: float) -> None:
    out, grad_features, grad_rois = _run(
        case["features"].to(dtype),
        case["rois"].to(dtype),
        case["pooled_height"],
        case["pooled_width"],
        case["spatial_scale"],
        case["grad_output"].to(dtype),
    )
    assert out.dtype == grad_features.dtype == grad_rois.dtype == dtype
    torch.testing.assert_close(out.double(), case["output"].double(), atol=atol, rtol=0)
    torch.testing.assert_close(grad_features.double(), case["grad_features"].double(), atol=atol, rtol=0)
    torch.testing.assert_close(grad_rois.double(), case["grad_rois"].double(), atol=atol, rtol=0)


def test_chunked_matches_unchunked(monkeypatch: pytest.MonkeyPatch) -> None:
    case = CASES[1]
    args = (case["features"].double(), case["rois"].double(), 5, 5, case["spatial_scale"], case["grad_output"].double())
    expected = _run(*args)
    monkeypatch.setattr(prroi_module, "_MAX_INTERMEDIATE", 1)  # one roi per matmul
    for got, want in zip(_run(*args), expected):
        torch.testing.assert_close(got, want, atol=1e-12, rtol=0)


def test_zero_area_rois_give_zero_output_and_zero_gradient() -> None:
    torch.manual_seed(0)
    features = torch.randn(2, 3, 8, 8, dtype=torch.float64)
    rois = torch.tensor(
        [
            [0, 2.0, 2.0, 2.0, 6.0],  # zero width
            [1, 1.0, 3.0, 5.0, 3.0],  # zero height
            [0, 6.0, 6.0, 2.0, 2.0],  # inverted
            [1, 4.0, 1.0, 4.0, 1.0],  # a point
        ],
        dtype=torch.float64,
    )
    out, grad_features, grad_rois = _run(features, rois, 3, 2, 1.0)
    assert torch.equal(out, torch.zeros_like(out))
    assert torch.isfinite(grad_rois).all() and torch.isfinite(grad_features).all()
    assert torch.equal(grad_rois, torch.zeros_like(grad_rois))
    assert torch.equal(grad_features, torch.zeros_like(grad_features))


def test_rois_outside_the_map_give_zero() -> None:
    torch.manual_seed(1)
    features = torch.randn(1, 2, 6, 7, dtype=torch.float64)  # support of the interpolant: x in (-1, 7), y in (-1, 6)
    rois = torch.tensor(
        [
            [0, -9.0, 1.0, -1.0, 4.0],  # left, beyond the zero band
            [0, 7.0, 0.0, 12.0, 5.0],  # right
            [0, 0.0, -5.0, 6.0, -1.0],  # above
            [0, 1.0, 6.0, 5.0, 9.0],  # below
        ],
        dtype=torch.float64,
    )
    out, grad_features, grad_rois = _run(features, rois, 2, 2, 1.0)
    assert torch.equal(out, torch.zeros_like(out))
    assert torch.equal(grad_features, torch.zeros_like(grad_features))
    assert torch.isfinite(grad_rois).all()
    # Inside the one-cell zero band the map is not zero yet.
    band, *_ = _run(features, torch.tensor([[0, -0.9, 1.0, -0.1, 4.0]], dtype=torch.float64), 2, 2, 1.0)
    assert band.abs().min() > 0


def test_batch_index_column_gets_zero_gradient() -> None:
    case = CASES[2]
    _, _, grad_rois = _run(case["features"], case["rois"], 3, 3, case["spatial_scale"], case["grad_output"])
    assert torch.equal(grad_rois[:, 0], torch.zeros_like(grad_rois[:, 0]))
    assert grad_rois[:, 1:].abs().sum() > 0


def test_gradcheck_float64() -> None:
    gen = torch.Generator().manual_seed(3)
    features = torch.randn(2, 2, 6, 7, dtype=torch.float64, generator=gen, requires_grad=True)
    # Generic positions strictly inside the map (scale 0.5): bin borders away from integer points.
    boxes = torch.tensor(
        [[1.37, 2.11, 9.83, 8.29], [3.13, 0.71, 11.47, 10.03], [0.53, 1.93, 6.17, 4.61]],
        dtype=torch.float64,
        requires_grad=True,
    )
    # The batch index is piecewise constant (truncated; integers sit on the jumps), so finite differences are taken
    # only on the coordinates; its zero gradient is checked separately.
    batch_index = torch.tensor([[1.0], [0.0], [1.0]], dtype=torch.float64)

    def fn(feat: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
        return prroi_pool2d(feat, torch.cat([batch_index, coords], dim=1), 3, 2, 0.5)

    assert torch.autograd.gradcheck(fn, (features, boxes), eps=1e-6, atol=1e-7)


def test_unit_bins_on_integer_points_equal_avg_pool_windows() -> None:
    torch.manual_seed(4)
    features = torch.randn(2, 3, 9, 11, dtype=torch.float64)
    windows = F.avg_pool2d(features, kernel_size=2, stride=1)  # window (i, j) averages points i..i+1, j..j+1
    rois = torch.tensor([[0, 2.0, 1.0, 7.0, 5.0], [1, 0.0, 3.0, 5.0, 7.0]], dtype=torch.float64)
    out = prroi_pool2d(features, rois, 4, 5, 1.0)
    torch.testing.assert_close(out[0], windows[0, :, 1:5, 2:7], atol=1e-12, rtol=0)
    torch.testing.assert_close(out[1], windows[1, :, 3:7, 0:5], atol=1e-12, rtol=0)


def test_empty_rois_and_bfloat16() -> None:
    features = torch.randn(2, 4, 8, 8, requires_grad=True)
    out = prroi_pool2d(features, torch.zeros(0, 5), 3, 3, 1.0)
    assert out.shape == (0, 4, 3, 3)
    out.sum().backward()
    assert torch.equal(features.grad, torch.zeros_like(features))

    rois = torch.tensor([[1, 0.5, 1.5, 6.0, 7.0], [0, 2.0, 2.0, 5.0, 4.0]])
    ref = prroi_pool2d(features.detach(), rois, 3, 3, 1.0)
    low = prroi_pool2d(features.detach().bfloat16(), rois.bfloat16(), 3, 3, 1.0)
    assert low.dtype == torch.bfloat16
    torch.testing.assert_close(low.float(), ref, atol=0.05, rtol=0.05)


@pytest.mark.parametrize(
    "features, rois, message",
    [
        (torch.zeros(2, 8, 8), torch.zeros(1, 5), "features must be a 4-D tensor"),
        (torch.zeros(1, 2, 8, 8), torch.zeros(1, 4), r"rois must be a \(K, 5\) tensor"),
        (torch.zeros(1, 2, 8, 8), torch.zeros(5), r"rois must be a \(K, 5\) tensor"),
        (torch.zeros(2, 2, 8, 8), torch.tensor([[2.0, 0, 0, 4, 4]]), "batch_index 2 out of range"),
        (torch.zeros(2, 2, 8, 8), torch.tensor([[0.0, 0, 0, 4, 4], [-1.0, 0, 0, 4, 4]]), "batch_index -1 out of range"),
    ],
    ids=["features-3d", "rois-k4", "rois-1d", "batch-too-large", "batch-negative"],
)
def test_bad_input_raises_value_error(features: torch.Tensor, rois: torch.Tensor, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        PrRoIPool2D(2, 2, 1.0)(features, rois)

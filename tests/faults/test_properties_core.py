"""Property-based tests of the core: attach.py's content fingerprints and the pairing built on them."""

from __future__ import annotations

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import fusion_adapter as fa
from fusion_adapter.attach import fingerprints
from tests.tiny_models import TINY_SPEC, TinySide, TinyTracker, tiny_adapter

SETTINGS = settings(max_examples=40, deadline=2000)

shapes = st.tuples(st.integers(1, 5), st.integers(1, 3), st.integers(1, 9), st.integers(1, 9))


@st.composite
def batches(draw: st.DrawFn) -> tuple[torch.Tensor, list[int]]:
    """A float batch (any values, NaN and infinities included) and a batch order of its samples: any order,
    with repeats and omissions."""
    shape = draw(shapes)
    values = draw(arrays(np.float32, shape, elements=st.floats(width=32)))
    order = draw(st.lists(st.integers(0, shape[0] - 1), min_size=1, max_size=9))
    return torch.from_numpy(values), order


@SETTINGS
@given(batches())
def test_fingerprints_are_batch_invariant(case):
    batch, order = case
    digests = fingerprints(batch)
    assert fingerprints(batch[order]) == [digests[i] for i in order]  # copies in any batch order
    assert [fingerprints(batch[i : i + 1])[0] for i in range(len(batch))] == digests  # alone
    strided = batch.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)  # another memory layout, same values
    assert fingerprints(strided) == digests
    for i in range(len(batch)):
        for j in range(len(batch)):
            if batch[i].numpy().tobytes() == batch[j].numpy().tobytes():
                assert digests[i] == digests[j]


#: normal float32 values (subnormals lose the precision that tells weighted positions apart)
normal = st.floats(width=32, allow_nan=False, allow_infinity=False).filter(lambda v: abs(v) >= 2.0**-126)


@SETTINGS
@given(
    shape=shapes,
    values=st.lists(normal, min_size=1, max_size=6),
    where=st.lists(st.integers(0, 10**6), min_size=2, max_size=5),
)
def test_the_same_values_at_other_positions_get_another_fingerprint(shape, values, where):
    """An object moved on a plain background (same values, other places): what XOR and samples alone miss."""
    numel = shape[1] * shape[2] * shape[3]
    samples = torch.zeros(len(where), numel)
    for row, start in enumerate(where):
        for k, value in enumerate(values):
            samples[row, (start + k) % numel] = value
    batch = samples.view(len(where), *shape[1:])
    digests = fingerprints(batch)
    for i in range(len(where)):
        for j in range(len(where)):
            same = torch.equal(samples[i], samples[j])
            assert (digests[i] == digests[j]) == same, f"rows {i} and {j} (equal values: {same})"


@SETTINGS
@given(batches())
def test_a_changed_element_changes_the_fingerprint(case):
    batch, order = case
    changed = batch.clone()
    flat = changed.view(len(batch), -1)
    flat[0, order[0] % flat.shape[1]] = torch.nan if not torch.isnan(flat[0, order[0] % flat.shape[1]]) else 1.0
    assert fingerprints(changed)[0] != fingerprints(batch)[0]


@SETTINGS
@given(order=st.lists(st.integers(0, 3), min_size=1, max_size=8), seed=st.integers(0, 2**16), reuse=st.booleans())
def test_copies_in_any_batch_order_pair_with_their_own_side_features(order, seed, reuse):
    torch.manual_seed(seed)
    net, side = TinyTracker().eval(), TinySide()
    fused = fa.attach(net, tiny_adapter().eval(), side, spec=TINY_SPEC)
    try:
        images = torch.rand(4, 3, 32, 32)
        with torch.no_grad():
            features = net.feature_extractor(images)["layer3"]  # the image hook files each image's side features
            with fused.disabled():
                main = net.head.feature_extractor(features)
            expected = fused.adapter(main[order], [side(images)[order]])
        with torch.set_grad_enabled(not reuse):  # without autograd fused results are reused, with it never
            fused_out = net.head.feature_extractor(features[order].clone())
        torch.testing.assert_close(fused_out.detach(), expected, rtol=1e-5, atol=1e-6)
    finally:
        fused.detach()

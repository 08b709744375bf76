"""Fused warping + correlation equals warping every plane, then correlating."""
import io
import math

import numpy as np
import onnxruntime
import pytest
import torch

from casstereo_core.candidates import candidate_hypotheses
from casstereo_core.cascade import CascadeStage
from casstereo_core.export import OPSET
from casstereo_core.fused_correlation import (gathered_interpolation, shifted_correlation, tent_interpolation,
                                              window_taps, windowed_correlation)
from casstereo_core.hypotheses import residual_hypotheses, volume_hypotheses
from casstereo_core.presets import load_preset
from casstereo_core.volumes import group_sum, groupwise_correlation, normalize_groups
from casstereo_core.warping import gather_columns, warp_right


def _features(seed, shape=(2, 8, 5, 37)):
    g = torch.Generator().manual_seed(seed)
    left = torch.randn(*shape, generator=g, dtype=torch.float64).requires_grad_()
    right = torch.randn(*shape, generator=g, dtype=torch.float64).requires_grad_()
    return left, right


def _reference(left, right, planes, groups):
    return groupwise_correlation(left, warp_right(right, planes)[0], groups)


def _same_value_and_gradient(fused, reference, inputs):
    assert fused.shape == reference.shape
    assert torch.allclose(fused, reference, atol=1e-12)
    weights = torch.randn(fused.shape, generator=torch.Generator().manual_seed(9), dtype=fused.dtype)
    got = torch.autograd.grad((fused * weights).sum(), inputs)
    want = torch.autograd.grad((reference * weights).sum(), inputs)
    for a, b in zip(got, want):
        assert torch.allclose(a, b, atol=1e-12)


def test_shifted_correlation_matches_warping_every_plane():
    left, right = _features(0)
    # integer and fractional planes, one beyond the image (all zero), as a first stage's
    values = [0.0, 0.25, 1.0, 1.75, 2.5, 6.0, 17.3, 36.0, 36.5, 40.25]
    planes = torch.tensor(values, dtype=torch.float64).view(1, -1, 1, 1).expand(2, -1, 5, 37)
    fused = torch.stack(list(shifted_correlation(left, right, values, 4)), dim=2)
    assert (fused[:, :, -1] == 0).all() and (fused[:, :, 4, :, :3] == 0).all()
    _same_value_and_gradient(fused, _reference(left, right, planes, 4), (left, right))


def test_windowed_correlation_matches_warping_every_plane():
    left, right = _features(1)
    g = torch.Generator().manual_seed(2)
    center = torch.rand(2, 1, 5, 37, generator=g, dtype=torch.float64) * 40
    center[0, 0, 0, :4] = torch.tensor([0.0, 0.5, 36.0, 2.0])  # windows at and beyond the image edges
    planes = residual_hypotheses(center, 8, 0.6, 48.0)
    span = 7 * 0.6
    fused = windowed_correlation(left, right, planes, 2, window_taps(span))
    _same_value_and_gradient(fused, _reference(left, right, planes, 2), (left, right))


def test_exported_forms_equal_the_gathers():
    """The exported graph's tap sampling (nearest GridSample) and tent-weight interpolation
    equal eager PyTorch's gathers, in value and gradient."""
    g = torch.Generator().manual_seed(6)
    right = torch.randn(2, 8, 5, 37, generator=g, dtype=torch.float64).requires_grad_()
    column = torch.randint(0, 37, (2, 1, 5, 37), generator=g).to(torch.float64)
    gathered = torch.gather(right, 3, column.long().expand(2, 8, 5, 37))
    _same_value_and_gradient(gather_columns(right, column), gathered, (right,))
    taps = [torch.randn(2, 4, 5, 37, generator=g, dtype=torch.float64).requires_grad_() for _ in range(5)]
    position = torch.rand(2, 6, 5, 37, generator=g, dtype=torch.float64) * 4
    position[0, 0, 0, :3] = torch.tensor([0.0, 2.0, 4.0])  # on the taps, the last included
    _same_value_and_gradient(tent_interpolation(taps, position),
                             gathered_interpolation(torch.stack(taps, dim=2), position), taps)


class _VolumeParts(torch.nn.Module):
    """Cosine normalisation, a warped group-wise correlation and a group sum: the pieces whose
    exported forms (grouped 1x1 convolutions, a row grid without concatenation) differ."""

    def forward(self, left, right, planes):
        left, right = normalize_groups(left, 4), normalize_groups(right, 4)
        return groupwise_correlation(left, warp_right(right, planes)[0], 4), group_sum(left * right, 2)


def test_exported_group_reductions_and_warping_match_eager():
    g = torch.Generator().manual_seed(7)
    left, right = torch.randn(2, 1, 8, 5, 37, generator=g)
    planes = torch.rand(1, 3, 5, 37, generator=g) * 20
    buffer = io.BytesIO()
    torch.onnx.export(_VolumeParts(), (left, right, planes), buffer, dynamo=False, opset_version=OPSET,
                      input_names=["left", "right", "planes"])
    graph = onnxruntime.InferenceSession(buffer.getvalue(), providers=["CPUExecutionProvider"])
    got = graph.run(None, {"left": left.numpy(), "right": right.numpy(), "planes": planes.numpy()})
    want = _VolumeParts()(left, right, planes)
    assert got[0].shape == (1, 4, 3, 5, 37) and got[1].shape == (1, 2, 5, 37)
    for a, b in zip(got, want):
        np.testing.assert_allclose(a, b.numpy(), atol=1e-5)


def test_window_taps_cover_windows_whose_ends_fall_on_integers():
    assert window_taps(1.75) == 4 and window_taps(2.0) == 5
    left, right = _features(3, (1, 4, 3, 20))
    starts = torch.tensor([0.0, 1.0, 3.0, 7.0, 12.0], dtype=torch.float64).view(1, 1, 1, 5)
    starts = starts.repeat_interleave(4, dim=-1).expand(1, 1, 3, 20)
    planes = starts + torch.arange(5, dtype=torch.float64).view(1, -1, 1, 1) * 0.5
    fused = windowed_correlation(left, right, planes, 2, window_taps(2.0))
    _same_value_and_gradient(fused, _reference(left, right, planes, 2), (left, right))


def test_windowed_correlation_refuses_planes_wider_than_its_taps():
    left, right = _features(8, (1, 4, 3, 20))
    planes = (torch.arange(6, dtype=torch.float64) * 1.0).view(1, -1, 1, 1).expand(1, 6, 3, 20) + 2.0
    with pytest.raises(ValueError, match="more than its 4 taps"):
        windowed_correlation(left, right, planes, 2, window_taps(2.0) - 1)


@pytest.mark.parametrize("preset,index", [("light_cas", 1), ("light_cas", 2), ("light_cas_candidates", 2)])
def test_refining_stages_fuse_their_volumes(preset, index):
    """light_cas's stage 3 has a fixed window, its stage 2 a neighbour-spread one that is
    measured, light_cas_candidates' stage 3 three windows apart (each correlated at its own
    taps); every fused volume equals the plane-by-plane one (cosine correlation)."""
    spec = load_preset(preset).stages[index]
    stage = CascadeStage(spec).double()
    g = torch.Generator().manual_seed(4)
    h, w = 6, 40
    feats = [torch.randn(1, spec.channels, h, w, generator=g, dtype=torch.float64) for _ in range(2)]
    center = torch.rand(1, 1, h, w, generator=g, dtype=torch.float64) * 60
    spread = torch.rand(1, 1, h, w, generator=g, dtype=torch.float64) * 12 if spec.spread else None
    hypotheses = residual_hypotheses(center, spec.planes, spec.interval, 192.0, spread)
    if spec.candidates:
        hypotheses = candidate_hypotheses(hypotheses, center, spec, 192.0)
        span = (max(spec.windows) - 1) * spec.interval / spec.stride
        assert float((hypotheses.amax(1) - hypotheses.amin(1)).max()) / spec.stride > window_taps(span)
    planes = volume_hypotheses(hypotheses, spec.upsample_planes) / spec.stride
    taps = stage.volume.window_taps(planes)
    assert taps > 0
    if not spec.spread:
        assert taps == window_taps((max(spec.windows) - 1) * spec.upsample_planes * spec.interval / spec.stride)
    volume = stage.volume.cost_volume((feats[0], None), (feats[1], None), planes, None)
    unit = [normalize_groups(f, spec.groups) for f in feats]
    expected = _reference(unit[0], unit[1], planes, spec.groups)
    assert torch.allclose(volume, expected, atol=1e-12)


def test_first_stage_builds_its_uniform_planes():
    spec = load_preset("light_cas").stages[0]
    stage = CascadeStage(spec).eval()
    g = torch.Generator().manual_seed(5)
    feats = [torch.randn(1, spec.channels, 4, 32, generator=g) for _ in range(2)]
    with torch.no_grad():
        out = stage((feats[0], None), [(feats[1], None)], None, 192.0)
    assert out.hypotheses.shape == (1, spec.planes, 4, 32)
    assert torch.equal(out.hypotheses[0, :, 0, 0], torch.arange(spec.planes) * spec.interval)
    assert math.isclose(out.probability.sum(dim=1).mean().item(), 1.0, rel_tol=1e-5)

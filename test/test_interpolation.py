"""The graph-friendly interpolations give F.interpolate's values and gradients."""
import pytest
import torch
import torch.nn.functional as F

from casstereo_core.interpolation import along_planes, linear_weights, upsample_bilinear


@pytest.mark.parametrize("source,target", [(24, 48), (16, 48), (7, 20), (48, 24), (5, 5)])
def test_along_planes_is_trilinear_interpolation_along_d_forward_and_backward(source: int, target: int) -> None:
    torch.manual_seed(source * 100 + target)
    scores = torch.randn(2, source, 5, 6, requires_grad=True)
    ours = along_planes(scores, target)
    reference = F.interpolate(scores.unsqueeze(1), size=(target, 5, 6), mode="trilinear",
                              align_corners=False).squeeze(1)
    assert ours.shape == (2, target, 5, 6)
    assert torch.allclose(ours, reference, atol=1e-5)
    upstream = torch.randn_like(reference)
    (ours_grad,) = torch.autograd.grad(ours, scores, upstream)
    (reference_grad,) = torch.autograd.grad(reference, scores, upstream)
    assert torch.allclose(ours_grad, reference_grad, atol=1e-5)


def test_linear_weights_are_convex_blends_of_at_most_two_neighbours() -> None:
    for source, target in [(24, 48), (16, 48), (3, 10)]:
        for row in linear_weights(source, target):
            assert sum(row) == pytest.approx(1.0)
            nonzero = [i for i, v in enumerate(row) if v]
            assert len(nonzero) <= 2 and nonzero[-1] - nonzero[0] <= 1


@pytest.mark.parametrize("factor", [1, 2, 4, 8])
def test_upsample_bilinear_is_f_interpolate_forward_and_backward(factor: int) -> None:
    torch.manual_seed(factor)
    x = torch.randn(2, 1, 7, 9, requires_grad=True)
    ours = upsample_bilinear(x, factor)
    reference = F.interpolate(x, scale_factor=factor, mode="bilinear", align_corners=False)
    assert ours.shape == reference.shape == (2, 1, 7 * factor, 9 * factor)
    assert torch.allclose(ours, reference, atol=1e-6)
    upstream = torch.randn_like(reference)
    (ours_grad,) = torch.autograd.grad(ours, x, upstream)
    (reference_grad,) = torch.autograd.grad(reference, x, upstream)
    assert torch.allclose(ours_grad, reference_grad, atol=1e-5)

"""x-axis warping: known shifts, fractional accuracy, out-of-view masking."""
import numpy as np
import torch

from casstereo_core.warping import warp_right


def _features(seed=0, shape=(2, 5, 7, 40)):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed))


def test_integer_shift_is_exact():
    right = _features()
    disp = torch.full((2, 3, 7, 40), 0.0)
    disp[:, 1] = 3
    disp[:, 2] = 11
    warped, valid = warp_right(right, disp)
    assert warped.shape == (2, 5, 3, 7, 40) and valid.shape == (2, 1, 3, 7, 40)
    assert torch.equal(warped[:, :, 0], right)
    assert torch.equal(warped[:, :, 1, :, 3:], right[..., :-3])
    assert torch.equal(warped[:, :, 2, :, 11:], right[..., :-11])
    assert not valid[:, :, 1, :, :3].any() and valid[:, :, 1, :, 3:].all()
    assert (warped[:, :, 2, :, :11] == 0).all()


def test_fractional_shift_matches_linear_interpolation():
    right = _features(1, (1, 2, 3, 50)).double()
    disp = torch.full((1, 1, 3, 50), 2.37, dtype=torch.float64)
    warped, valid = warp_right(right, disp)
    x = np.arange(50)
    for c in range(2):
        for y in range(3):
            expected = np.interp(x - 2.37, x, right[0, c, y].numpy())
            got = warped[0, c, 0, y].numpy()
            ok = valid[0, 0, 0, y].numpy()
            assert np.abs(got[ok] - expected[ok]).max() < 1e-4
    assert not valid[0, 0, 0, :, :3].any() and valid[0, 0, 0, :, 3:].all()


def test_per_pixel_disparity():
    right = _features(2, (1, 4, 6, 30))
    gen = torch.Generator().manual_seed(3)
    disp = torch.randint(0, 10, (1, 2, 6, 30), generator=gen).float()
    warped, valid = warp_right(right, disp)
    for d in range(2):
        for y in range(6):
            for x in range(30):
                src = x - int(disp[0, d, y, x])
                if src >= 0:
                    assert torch.equal(warped[0, :, d, y, x], right[0, :, y, src])
                    assert valid[0, 0, d, y, x]
                else:
                    assert not valid[0, 0, d, y, x] and (warped[0, :, d, y, x] == 0).all()


def test_shape_mismatch_is_named():
    try:
        warp_right(torch.zeros(1, 2, 4, 5), torch.zeros(1, 3, 4, 6))
    except ValueError as exc:
        assert "B x C x H x W" in str(exc) and "(1, 3, 4, 6)" in str(exc)
    else:
        raise AssertionError("no error")


def test_exported_form_matches_the_eager_gathers():
    """The GridSample form that ONNX export traces agrees with the eager gathers, borders
    and out-of-image hypotheses included."""
    from casstereo_core.warping import _grid_sampled
    torch.manual_seed(0)
    right = torch.rand(2, 5, 7, 13)
    disparity = torch.rand(2, 3, 7, 13) * 18 - 2  # some beyond either border
    warped, valid = warp_right(right, disparity)
    source = torch.arange(13.0).view(1, 1, 1, 13) - disparity
    exported, exported_valid = _grid_sampled(right, source, (source >= 0) & (source <= 12))
    assert torch.equal(valid, exported_valid) and not bool(valid.all()) and bool(valid.any())
    assert torch.allclose(warped, exported, atol=1e-5)

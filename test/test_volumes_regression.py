"""Cost volumes, soft-argmin, confidence and convex upsampling."""
import pytest
import torch
import torch.nn.functional as F

from casstereo_core.regression import confidence, nearby_soft_argmin, single_modal_soft_argmin, soft_argmin
from casstereo_core.upsampling import ConvexUpsampler
from casstereo_core.volumes import concatenation, groupwise_correlation


def test_groupwise_correlation_is_group_mean_of_products():
    g = torch.Generator().manual_seed(0)
    left = torch.randn(1, 8, 3, 4, generator=g)
    warped = torch.randn(1, 8, 5, 3, 4, generator=g)
    vol = groupwise_correlation(left, warped, 2)
    assert vol.shape == (1, 2, 5, 3, 4)
    expected = (left[:, 4:].unsqueeze(2) * warped[:, 4:]).mean(dim=1)
    assert torch.allclose(vol[:, 1], expected)


def test_concatenation_masks_invalid_hypotheses():
    left = torch.ones(1, 3, 2, 2)
    warped = torch.zeros(1, 3, 4, 2, 2)
    valid = torch.ones(1, 1, 4, 2, 2, dtype=torch.bool)
    valid[..., 1, :, :] = False
    vol = concatenation(left, warped, valid)
    assert vol.shape == (1, 6, 4, 2, 2)
    assert (vol[:, :3, 1] == 0).all() and (vol[:, :3, 0] == 1).all()


def test_soft_argmin_and_confidence():
    hyp = torch.arange(10.0).view(1, 10, 1, 1).expand(1, 10, 2, 2)
    scores = torch.full((1, 10, 2, 2), -1e4)
    scores[:, 7] = 0
    disp, prob = soft_argmin(scores, hyp)
    assert torch.allclose(disp, torch.full((1, 1, 2, 2), 7.0))
    conf = confidence(prob, hyp, disp, 1.0)
    assert torch.allclose(conf, torch.ones(1, 1, 2, 2))
    flat_disp, flat_prob = soft_argmin(torch.zeros(1, 10, 2, 2), hyp)
    flat_conf = confidence(flat_prob, hyp, flat_disp, 1.0)
    assert torch.allclose(flat_disp, torch.full((1, 1, 2, 2), 4.5))
    assert 0 <= flat_conf.min() and flat_conf.max() < 0.5


def test_single_modal_soft_argmin_takes_the_dominant_mode():
    hyp = torch.arange(10.0).view(1, 10, 1, 1)
    probability = torch.full((1, 10, 1, 1), 1e-9)
    probability[:, 2], probability[:, 3], probability[:, 8] = 0.4, 0.2, 0.4  # a depth edge: two surfaces
    scores = probability.log()
    mean, full = soft_argmin(scores, hyp)
    assert mean.item() == pytest.approx(0.4 * 2 + 0.2 * 3 + 0.4 * 8, abs=1e-4)  # between the surfaces
    mode, prob = single_modal_soft_argmin(scores, hyp, 1)
    assert mode.item() == pytest.approx((0.4 * 2 + 0.2 * 3) / 0.6, abs=1e-4) and torch.allclose(prob, full)
    wide, _ = single_modal_soft_argmin(scores, hyp, 9)
    assert torch.allclose(wide, mean)


def test_nearby_soft_argmin_keeps_the_planes_near_the_mode_wherever_they_lie_along_d():
    """Two windows along D (planes 20-23 and 5-8): the regression keeps the planes within
    reach of the most probable one's disparity, not of its index."""
    hyp = torch.tensor([20.0, 21, 22, 23, 5, 6, 7, 8]).view(1, 8, 1, 1)
    probability = torch.tensor([0.05, 0.1, 0.05, 0.0, 0.2, 0.4, 0.2, 0.0]).view(1, 8, 1, 1) + 1e-9
    mode, full = nearby_soft_argmin(probability.log(), hyp, 2.0)
    assert mode.item() == pytest.approx((0.2 * 5 + 0.4 * 6 + 0.2 * 7) / 0.8, abs=1e-4)
    assert torch.allclose(full.sum(1), torch.ones(1, 1, 1))
    assert nearby_soft_argmin(probability.log(), hyp, 20.0)[0].item() == pytest.approx(soft_argmin(probability.log(), hyp)[0].item())


def test_convex_upsampling_is_a_convex_combination():
    torch.manual_seed(0)
    up = ConvexUpsampler(6, 4)
    coarse = torch.rand(2, 1, 5, 7) * 50
    fine = up(coarse, torch.randn(2, 6, 5, 7))
    assert fine.shape == (2, 1, 20, 28)
    assert fine.min() >= coarse.min() - 1e-4 and fine.max() <= coarse.max() + 1e-4
    const = up(torch.full((1, 1, 5, 7), 12.5), torch.randn(1, 6, 5, 7))
    assert torch.allclose(const, torch.full_like(const, 12.5), atol=1e-4)


def test_convex_upsampling_layout_maps_mask_channels_to_sub_pixels():
    """Mask channel k*f*f + a*f + b weights neighbour k (3x3 order) of fine pixel
    (i*f + a, j*f + b); trained weights depend on this layout."""
    f, h, w = 2, 4, 5
    up = ConvexUpsampler(3, f)
    last = up.mask[2]
    torch.nn.init.zeros_(last.weight)
    bias = torch.full((9, f, f), -50.0)
    for a in range(f):
        for b in range(f):
            bias[(2 * a) * 3 + 2 * b, a, b] = 50.0  # corner neighbour (2a-1, 2b-1)
    with torch.no_grad():
        last.bias.copy_(bias.flatten())
    coarse = torch.arange(h * w, dtype=torch.float32).view(1, 1, h, w)
    with torch.no_grad():
        fine = up(coarse, torch.randn(1, 3, h, w))[0, 0]
    for y in range(h * f):
        for x in range(w * f):
            i, a, j, b = y // f, y % f, x // f, x % f
            src = coarse[0, 0, min(max(i + 2 * a - 1, 0), h - 1), min(max(j + 2 * b - 1, 0), w - 1)]
            assert float(fine[y, x]) == pytest.approx(float(src), abs=1e-4)


def _upsampler_with_weights(column_weights: tuple[float, float, float]) -> ConvexUpsampler:
    """A 2x upsampler whose every fine pixel weighs its 3x3 neighbours by column, whatever the
    features: each neighbour of column c gets column_weights[c] / 3."""
    up = ConvexUpsampler(3, 2)
    last = up.mask[2]
    torch.nn.init.zeros_(last.weight)
    logits = torch.tensor(column_weights).div(3).log().repeat(3)  # neighbour k = 3 * row + column
    with torch.no_grad():
        last.bias.copy_(logits.repeat_interleave(4))
    return up


@pytest.mark.parametrize("right_columns, mode", [((30.0, 30.5), (30.0, 30.5)), ((30.0, 33.0), (10.0, 10.0))])
def test_convex_upsampling_takes_the_best_supported_surface_at_a_depth_edge(right_columns, mode):
    """At inference a fine pixel straddling an edge takes the neighbour whose surface (values
    within MODE_RADIUS) carries the most weight, not the blend between surfaces, and not
    merely the heaviest neighbour; training, and edge_spread None, blend."""
    up = _upsampler_with_weights((0.4, 0.35, 0.25))
    coarse = torch.tensor([10.0, *right_columns]).repeat(3, 1).view(1, 1, 3, 3)
    features = torch.randn(1, 3, 3, 3)
    blend = 0.4 * 10 + 0.35 * right_columns[0] + 0.25 * right_columns[1]
    with torch.no_grad():
        trained = up(coarse, features)[0, 0, 2:4, 2:4]
        up.eval()
        picked = up(coarse, features)[0, 0, 2:4, 2:4]
        up.edge_spread = None
        blended = up(coarse, features)[0, 0, 2:4, 2:4]
    assert torch.allclose(trained, torch.full_like(trained, blend), atol=1e-4)
    assert torch.allclose(blended, trained)
    assert ((picked >= mode[0]) & (picked <= mode[1])).all(), picked


def test_convex_upsampling_blends_on_a_smooth_surface_at_inference():
    """Neighbours spreading less than edge_spread (a slanted surface) keep the sub-pixel blend."""
    up = _upsampler_with_weights((0.4, 0.35, 0.25)).eval()
    coarse = torch.tensor([10.0, 11.0, 12.0]).repeat(3, 1).view(1, 1, 3, 3)
    with torch.no_grad():
        fine = up(coarse, torch.randn(1, 3, 3, 3))[0, 0, 2:4, 2:4]
    assert torch.allclose(fine, torch.full_like(fine, 0.4 * 10 + 0.35 * 11 + 0.25 * 12), atol=1e-4)


def test_mode_pick_in_edge_columns_only_equals_the_pick_everywhere():
    """Eager inference runs the best-supported search only in coarse columns holding an edge
    pixel; the result must be the dense pick's (the exported graph's) on every pixel."""
    from casstereo_core.upsampling import EDGE_SPREAD, _best_supported, _mode_at_edges
    g = torch.Generator().manual_seed(3)
    b, f2, n = 2, 4, 300
    weights = torch.randn(b, 9, f2, n, generator=g).mul(2).softmax(dim=1)
    surfaces = torch.randint(0, 3, (b, 9, 1, n), generator=g).float() * 6
    flat = torch.rand(n, generator=g) < 0.7  # most columns see one surface, as in an image
    neighbours = torch.where(flat, surfaces[:, :1], surfaces) + torch.rand(b, 9, 1, n, generator=g) * 0.4
    blend = (weights * neighbours).sum(dim=1)
    spread = (weights * (neighbours - blend.unsqueeze(1)).abs()).sum(dim=1)
    expected = torch.where(spread > EDGE_SPREAD, _best_supported(weights, neighbours), blend)
    got = _mode_at_edges(blend, weights, neighbours, EDGE_SPREAD)
    clear = (spread - EDGE_SPREAD).abs() > 1e-4  # rounding may flip pixels at the threshold
    assert clear.float().mean() > 0.99
    assert 0.05 < (spread > EDGE_SPREAD).any(dim=1).any(dim=0).float().mean() < 0.5
    assert torch.equal(got[clear], expected[clear])


@pytest.mark.parametrize("factor", [1, 2, 4])
def test_convex_upsampling_to_a_coarser_grid_is_the_mean_of_the_full_resolution_blend(factor):
    """Upsampled to a grid ``factor`` times the input's (the next stage's), blending gives the
    full-resolution output averaged over each of that grid's pixels, in training and with the
    pick off at inference alike; a factor that does not divide the upsampler's is refused."""
    g = torch.Generator().manual_seed(5)
    up = ConvexUpsampler(6, 8)
    disparity = torch.rand(2, 1, 5, 7, generator=g) * 40
    features = torch.randn(2, 6, 5, 7, generator=g)
    for train in (True, False):
        up.train(train)
        up.edge_spread = None
        with torch.no_grad():
            full = up(disparity, features)
            coarse = up(disparity, features, factor)
        assert coarse.shape == (2, 1, 5 * factor, 7 * factor)
        assert torch.allclose(coarse, F.avg_pool2d(full, 8 // factor), atol=1e-4)
    with pytest.raises(ValueError, match="does not divide"):
        up(disparity, features, 3)


def test_cosine_groups_are_unit_vectors_and_correlate_to_one_with_themselves():
    from casstereo_core.volumes import normalize_groups
    g = torch.Generator().manual_seed(1)
    feats = torch.rand(2, 8, 3, 5, generator=g) * 7
    unit = normalize_groups(feats, 4)
    norms = unit.view(2, 4, 2, 3, 5).norm(dim=2)
    assert torch.allclose(norms, torch.ones_like(norms), atol=1e-6)
    self_corr = groupwise_correlation(unit, unit.unsqueeze(2), 4)
    assert torch.allclose(self_corr * 2, torch.ones_like(self_corr), atol=1e-6)


def test_2d_aggregation_scores_start_from_the_matching_prior():
    from casstereo_core.regularization import PRIOR_GAIN, CostAggregation2D
    torch.manual_seed(0)
    agg = CostAggregation2D(in_channels=2, volume_planes=4, context_channels=3, channels=8,
                            hourglasses=1, planes=8, groups=2).eval()
    for head in agg.heads:
        torch.nn.init.zeros_(head.weight)
        torch.nn.init.zeros_(head.bias)
    volume = torch.zeros(1, 2, 4, 8, 8)
    volume[:, :, 2] = 1.0
    scores = agg(volume, torch.zeros(1, 3, 8, 8))[0]
    assert scores.shape == (1, 8, 8, 8)
    assert scores.argmax(dim=1).unique().tolist() in ([4], [5])
    assert scores.max() <= PRIOR_GAIN + 1e-5


def test_groupwise_correlation_names_channels_that_do_not_split_into_groups():
    left, warped = torch.zeros(1, 6, 2, 3), torch.zeros(1, 6, 4, 2, 3)
    with pytest.raises(ValueError, match="6 channels do not split into 4 groups"):
        groupwise_correlation(left, warped, 4)
    assert groupwise_correlation(left, warped, 3).shape == (1, 3, 4, 2, 3)

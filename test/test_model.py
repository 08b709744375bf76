"""Every preset builds, runs forward at an odd size, and trains end to end."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import casstereo_core
from casstereo_core import StereoEstimator
from casstereo_core.cascade import build_model
from casstereo_core.loss import block_histogram, cascade_loss, distribution_loss
from casstereo_core.presets import load_preset
from casstereo_core.regression import single_modal_soft_argmin, soft_argmin


def _pair(h, w, seed=0):
    rng = np.random.default_rng(seed)
    left = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    return left, np.roll(left, -5, axis=1)


@pytest.mark.parametrize("name", casstereo_core.presets())
def test_forward_at_odd_size(name):
    est = StereoEstimator.from_preset(name)
    left, right = _pair(67, 131)
    out = est.predict(left, right)
    stages = len(est.preset.stages)
    assert out.disparity.shape == (67, 131) and out.disparity.dtype == np.float32
    assert out.confidence.shape == (67, 131) and 0 <= out.confidence.min() <= out.confidence.max() <= 1
    assert len(out.stages) == stages and all(s.shape == (67, 131) for s in out.stages)
    assert set(out.timings_ms) >= {"features", "total", *(f"stage{k + 1}" for k in range(stages))}
    assert np.all(out.disparity[np.isfinite(out.disparity)] <= est.preset.max_disparity + 1e-3)


def test_default_preset_at_kitti_size():
    est = StereoEstimator.from_preset("light_cas")
    left, right = _pair(375, 1242)
    out = est.predict(left, right)
    assert out.disparity.shape == (375, 1242) and len(out.stages) == 3


def test_inference_upsamples_a_stage_followed_by_another_to_the_next_stages_grid_only():
    """At inference a refining stage followed by another gives as ``full`` its disparity on
    the next stage's grid, each value repeated over the pixels it covers (all that the next
    stage's window centre needs, which it takes as ``at_next``, not averaged back from the
    repeat); the first and the last stage's, and every stage's in training (for the loss), are
    the full-resolution upsampling."""
    model = StereoEstimator.from_pretrained().model
    preset = model.preset
    left, right = (torch.from_numpy(v).permute(2, 0, 1)[None].float() / 255 for v in _pair(128, 256))
    with torch.no_grad():
        for train in (False, True):
            out = model.train(train)(left, right)
            for k, (stage, after) in enumerate(zip(out.stages, [*preset.stages[1:], None])):
                coarse = 0 < k and after is not None and not train
                s = after.stride if coarse else 2
                repeated = F.interpolate(F.avg_pool2d(stage.full, s), scale_factor=s, mode="nearest")
                assert stage.full.shape == (1, 1, 128, 256)
                assert ((stage.full - repeated).abs().max() < 1e-4) == coarse, (train, s)
                assert (stage.at_next is not None) == coarse
                if coarse:
                    assert stage.at_next.shape == (1, 1, 128 // s, 256 // s)
                    assert torch.equal(F.interpolate(stage.at_next, scale_factor=s, mode="nearest"), stage.full)
    model.eval()


@pytest.mark.parametrize("name", ["gwcnet_cas", "light_cas"])
def test_inference_runs_each_views_pyramid_alone_as_the_batch_would(name):
    """In eval mode the views' features come from one pass each (so the right view's can be
    released after a stage's volume) and equal the two-view batch's that training runs."""
    preset = load_preset(name)
    torch.manual_seed(0)
    model = build_model(preset).eval()
    m = preset.input_multiple
    left, right = torch.rand(2, 1, 3, 2 * m, 3 * m)
    with torch.no_grad():
        views = model.view_features(left, right)
        batched = model.features(torch.cat([left, right]))
    assert len(views) == len(preset.stages)
    for (lf, rf), (both, concat) in zip(views, batched):
        assert lf[0].untyped_storage().data_ptr() != rf[0].untyped_storage().data_ptr()
        torch.testing.assert_close(torch.cat([lf[0], rf[0]]), both, rtol=1e-4, atol=1e-5)
        if concat is not None:
            torch.testing.assert_close(torch.cat([lf[1], rf[1]]), concat, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("name", ["light_cas_fine", "light_cas", "gwcnet_cas"])
def test_top_down_path_starts_at_the_backbones_coarsest_level(name):
    """A first stage finer than the backbone's coarsest level takes that level top-down; one
    at it has no such path (so the shipped weights keep their keys)."""
    preset = load_preset(name)
    model = build_model(preset)
    context = preset.stages[0].stride < max(model.features.backbone.channels)
    assert context == (name == "light_cas_fine")
    assert (model.features.levels[0].top_down is not None) == context


def test_light_cas_fine_first_stage_features_see_the_eighth_level():
    torch.manual_seed(0)
    preset = load_preset("light_cas_fine")
    model = build_model(preset).eval()
    m = preset.input_multiple
    image = torch.rand(1, 3, 2 * m, 3 * m)
    with torch.no_grad():
        before = model.features(image)[0][0]
        for p in model.features.backbone.layer8.parameters():
            p.add_(0.5)
        after = model.features(image)[0][0]
    assert before.shape[-1] == 3 * m // 4 and (before - after).abs().max() > 1e-3


def test_each_stage_frees_the_right_views_features_before_its_regularisation():
    import weakref

    preset = load_preset("gwcnet_cas")
    torch.manual_seed(0)
    model = build_model(preset).eval()
    m = preset.input_multiple
    left, right = torch.rand(2, 1, 3, 2 * m, 3 * m)
    pyramids = []
    model.features.register_forward_hook(
        lambda _m, _i, out: pyramids.append([weakref.ref(f) for f, _ in out]))
    alive = []
    for k, stage in enumerate(model.stages):
        stage.regularization.register_forward_pre_hook(
            lambda _m, _i, k=k: alive.append((k, pyramids[1][k]() is not None, pyramids[0][k]() is not None)))
    with torch.no_grad():
        model(left, right)
    assert len(pyramids) == 2  # one pass per view
    assert alive == [(0, False, True), (1, False, True)]  # right freed, left kept for the upsampler


# bf16 for the cascades only: a single-volume preset builds the volumes of its cascade's first
# stage, and on CPUs without bf16 instructions its emulated pass took about a minute.
_GRADIENT_CASES = [(name, precision) for name in casstereo_core.presets() for precision in ("fp32", "bf16")
                   if precision == "fp32" or len(load_preset(name).stages) > 1]


@pytest.mark.parametrize("name, precision", _GRADIENT_CASES)
def test_gradients_reach_every_parameter(name, precision):
    """Also under bf16 autocast (`casstereo train --precision bf16`): every volume and
    regression path accepts bf16 features."""
    preset = load_preset(name)
    torch.manual_seed(0)
    model = build_model(preset).train()
    m = preset.input_multiple
    left = torch.rand(2, 3, 2 * m, 4 * m)
    right = torch.roll(left, -3, dims=-1)
    gt = torch.full((2, 1, 2 * m, 4 * m), 3.0)
    if model.refinement is not None:  # its head starts at zero, which stops the gradient before it
        torch.nn.init.normal_(model.refinement.head.weight, std=0.1)
    for stage in model.stages:  # so does a volume filter's, and a candidate scoring's
        if stage.volume_filter is not None:
            torch.nn.init.normal_(stage.volume_filter.regularization.heads[0][-1].weight, std=0.1)
        if getattr(stage.regularization, "candidate_scoring", None) is not None:
            torch.nn.init.normal_(stage.regularization.candidate_scoring.head.weight, std=0.1)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
        out = model(left, right, max_disparity=2.0 * m, all_heads=True)
    assert out.disparity.dtype == torch.float32
    loss, per_stage = cascade_loss(out, gt, preset.loss_weights, 2.0 * m)
    loss.backward()
    assert len(per_stage) == len(preset.stages) and torch.isfinite(loss)
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
    assert not missing, f"no gradient reaches {missing[:5]}"


def test_bf16_autocast_training_step_follows_fp32():
    """Under bf16 autocast (as `casstereo train --precision bf16`) the trained network's
    disparity stays in fp32 and close to fp32's, and the gradient of a batch points the same way."""
    from casstereo_core.data import heldout_set
    samples = heldout_set(2, 128, 256, 192)
    left, right = (torch.stack([torch.from_numpy(getattr(s, view)).permute(2, 0, 1) for s in samples]).float() / 255
                   for view in ("left", "right"))
    gt = torch.stack([torch.from_numpy(s.disparity)[None] for s in samples])
    est = StereoEstimator.from_pretrained()
    model, preset = est.model.train(), est.preset
    results = {}
    for bf16 in (False, True):
        model.zero_grad()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = model(left, right, all_heads=True)
        loss, _ = cascade_loss(out, gt, preset.loss_weights, preset.max_disparity)
        loss.backward()
        grad = torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])
        results[bf16] = out.disparity.detach(), loss.item(), grad
    (d32, l32, g32), (d16, l16, g16) = results[False], results[True]
    assert d16.dtype == torch.float32 and torch.isfinite(d16).all()
    assert (d16 - d32).abs().mean() < 0.25 and abs(l16 - l32) < 0.05 * l32
    cosine = float(torch.nn.functional.cosine_similarity(g16, g32, dim=0))
    # 0.997 on an AVX512-BF16 EPYC; one pair alone gives 0.78-0.996 there (see full_precision)
    assert cosine > 0.9


def test_single_modal_regression_applies_at_inference_only():
    from casstereo_core.data import heldout_set
    sample = heldout_set(1, 128, 256, 192)[0]
    left, right = (torch.from_numpy(v).permute(2, 0, 1)[None].float() / 255 for v in (sample.left, sample.right))
    shipped = StereoEstimator.from_pretrained().model
    preset = shipped.preset
    plain = build_model(preset.over_all_planes())
    plain.load_state_dict(shipped.state_dict())
    with torch.no_grad():
        for model in (shipped, plain):
            model.eval()
        modal, mean = shipped(left, right), plain(left, right)
        changed = (modal.stages[0].disparity - mean.stages[0].disparity).abs() > 0.1
        assert 0 < changed.float().mean() < 0.5  # where stage 1 is two-moded, not everywhere
        for model in (shipped, plain):
            model.train()
        trained, trained_plain = shipped(left, right), plain(left, right)
        assert all(torch.equal(a.disparity, b.disparity) for a, b in zip(trained.stages, trained_plain.stages))
    # asked for in training (`casstereo train --single-modal`), it regresses each stage as at inference
    out = shipped(left, right, single_modal_training=True)
    for stage, spec in zip(out.stages, preset.stages):
        if spec.single_modal_radius:
            expected, _ = single_modal_soft_argmin(stage.scores, stage.hypotheses, spec.single_modal_radius)
        else:
            expected, _ = soft_argmin(stage.scores, stage.hypotheses)
        assert torch.allclose(stage.disparity, expected)
    assert not torch.equal(out.stages[0].disparity, trained.stages[0].disparity)
    out.stages[0].full.mean().backward()
    assert all(p.grad is not None for p in shipped.stages[0].regularization.parameters())
    shipped.zero_grad(set_to_none=True)
    shipped.eval()


def test_loss_ignores_invalid_ground_truth():
    preset = load_preset("light_cas")
    torch.manual_seed(0)
    model = build_model(preset).train()
    left = torch.rand(1, 3, 64, 64)
    out = model(left, left, all_heads=True)
    gt = torch.full((1, 1, 64, 64), float("nan"))
    gt[..., :32, :] = 2.0
    gt2 = gt.clone()
    gt2[..., 32:, :] = 500.0
    for weight in (0.0, 0.5):
        loss_half, _ = cascade_loss(out, gt, preset.loss_weights, preset.max_disparity, weight)
        loss_out_of_range, _ = cascade_loss(out, gt2, preset.loss_weights, preset.max_disparity, weight)
        assert torch.isfinite(loss_half) and torch.equal(loss_half, loss_out_of_range)
    with_distribution, _ = cascade_loss(out, gt, preset.loss_weights, preset.max_disparity, 0.5)
    assert with_distribution > cascade_loss(out, gt, preset.loss_weights, preset.max_disparity)[0]


def test_block_histogram_holds_each_blocks_ground_truth():
    """A 2x2 block of 10, 10, 20, 20 over planes 0, 4, 8, ...: 10 splits between planes 8 and
    12, 20 sits on plane 20; invalid pixels and values out of the window do not land."""
    gt = torch.tensor([[10.0, 10.0, 13.0, float("nan")], [20.0, 20.0, 90.0, 14.0]]).view(1, 1, 2, 4)
    hypotheses = (torch.arange(12.0) * 4).view(1, 12, 1, 1).expand(1, 12, 1, 2)
    target, weight = block_histogram(gt, hypotheses, 64.0)
    assert torch.allclose(target[0, :, 0, 0], torch.tensor([0, 0, .25, .25, 0, .5, 0, 0, 0, 0, 0, 0]))
    assert torch.allclose(weight.flatten(), torch.tensor([1.0, 0.5]))  # NaN invalid, 90 beyond 64
    assert torch.allclose((target * hypotheses).sum(1).flatten(), torch.tensor([15.0, 13.5]))
    window = 30.0 + torch.arange(4.0).view(1, 4, 1, 1).expand(1, 4, 1, 2)  # planes 30..33
    assert torch.equal(block_histogram(gt, window, 64.0)[1], torch.zeros(1, 1, 1, 2))


def test_block_histogram_looks_to_the_candidate_windows_where_the_own_one_misses():
    """Windows [low | own | high] along D: a block of 30s, outside the own window, lands in
    the high one; one of 20s lands in the own window only, though the low one holds it too."""
    gt = torch.tensor([[30.0, 30.0, 20.0, 20.0], [30.0, 30.0, 20.0, 20.0]]).view(1, 1, 2, 4)
    low = torch.tensor([19.0, 20.0, 21.0]).view(1, 3, 1, 1).expand(1, 3, 1, 2)
    own = torch.tensor([20.0, 21.0, 22.0, 23.0]).view(1, 4, 1, 1).expand(1, 4, 1, 2)
    high = torch.tensor([29.5, 30.5, 31.5]).view(1, 3, 1, 1).expand(1, 3, 1, 2)
    target, weight = block_histogram(gt, torch.cat([low, own, high], 1), 64.0, (3, 4, 3))
    assert torch.allclose(target[0, :, 0, 0], torch.tensor([0, 0, 0, 0, 0, 0, 0, .5, .5, 0]))
    assert torch.allclose(target[0, :, 0, 1], torch.tensor([0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0]))
    assert torch.allclose(weight.flatten(), torch.ones(2))


def test_distribution_loss_is_minimised_by_the_target():
    """Scores trained on the cross-entropy alone reach the block histogram's distribution."""
    torch.manual_seed(0)
    gt = torch.rand(2, 1, 8, 16) * 40 + 2
    hypotheses = (torch.arange(12.0) * 4).view(1, 12, 1, 1).expand(2, 12, 2, 4)
    target, _ = block_histogram(gt, hypotheses, 64.0)
    scores = torch.zeros(2, 12, 2, 4, requires_grad=True)
    optimizer = torch.optim.Adam([scores], lr=0.1)
    for _ in range(300):
        optimizer.zero_grad()
        distribution_loss(scores, hypotheses, gt, 64.0).backward()
        optimizer.step()
    entropy = -torch.special.xlogy(target, target).sum(1).mean()  # every block lands whole here
    assert abs(float(distribution_loss(scores, hypotheses, gt, 64.0).detach()) - float(entropy)) < 0.01
    assert (torch.softmax(scores.detach(), 1) - target).abs().max() < 0.03


def test_four_stages_work():
    raw = {
        "name": "four", "backbone": "light", "max_disparity": 96,
        "stages": [
            {"stride": 8, "planes": 24, "interval": 4, "volume_planes": 12, "channels": 32, "groups": 8,
             "concat": 4, "regularization_channels": 8, "hourglasses": 1},
            {"stride": 4, "planes": 12, "interval": 2, "volume_planes": 4, "channels": 16, "groups": 4,
             "concat": 0, "regularization_channels": 8, "hourglasses": 1},
            {"stride": 2, "planes": 8, "interval": 1, "volume_planes": 4, "channels": 16, "groups": 4,
             "concat": 0, "regularization_channels": 8, "hourglasses": 0, "spread": True},
            {"stride": 2, "planes": 4, "interval": 0.5, "volume_planes": 4, "channels": 8, "groups": 2,
             "concat": 0, "regularization_channels": 4, "hourglasses": 0},
        ],
        "loss_weights": [0.5, 0.7, 1.0, 2.0],
    }
    from casstereo_core.presets import parse_preset
    est = StereoEstimator.from_preset(parse_preset(raw))
    out = est.predict(*_pair(70, 90))
    assert len(out.stages) == 4 and "stage4" in out.timings_ms


def test_conv3d_matches_stock_on_the_batch1_slow_path():
    """regularization.Conv3d (oneDNN always) agrees with nn.Conv3d in value and gradient on a
    batch-1 volume small enough for PyTorch's heuristic to pick its reference kernel."""
    from casstereo_core.regularization import Conv3d

    torch.manual_seed(0)
    fast = Conv3d(8, 16, 3, 1, 1, bias=False)
    stock = torch.nn.Conv3d(8, 16, 3, 1, 1, bias=False)
    stock.load_state_dict(fast.state_dict())
    volume = torch.rand(1, 8, 12, 15, 20, requires_grad=True)
    ours, ref = fast(volume), stock(volume)
    assert torch.allclose(ours, ref, atol=1e-5)
    (grad_ours,) = torch.autograd.grad(ours.square().sum(), volume)
    (grad_ref,) = torch.autograd.grad(ref.square().sum(), volume)
    assert torch.allclose(grad_ours, grad_ref, atol=1e-4)


@pytest.mark.parametrize("dims", [2, 3])
def test_batch_norm_folded_at_inference_equals_the_modules_run_in_turn(dims):
    """ConvBN's inference path (the batch norm folded into the convolution) gives what the
    convolution, batch norm and ReLU give run one after another; training runs them as is."""
    from casstereo_core.features import conv_bn
    from casstereo_core.regularization import conv3d_bn

    torch.manual_seed(0)
    block = conv_bn(6, 8) if dims == 2 else conv3d_bn(6, 8)
    norm = block[1]
    norm.running_mean.uniform_(-1, 1)
    norm.running_var.uniform_(0.2, 3)
    norm.weight.data.uniform_(-2, 2)
    norm.bias.data.uniform_(-1, 1)
    x = torch.randn(2, 6, *(5,) * (dims - 2), 9, 11)
    block.eval()
    with torch.no_grad():
        folded = block(x)
        in_turn = block[2](block[1](block[0](x)))
    assert (folded == 0).float().mean() > 0.2  # the ReLU cut something
    torch.testing.assert_close(folded, in_turn, rtol=1e-5, atol=1e-5)
    block.train()
    assert torch.equal(block(x), block[2](block[1](block[0](x))))


def test_window_coverage_counts_each_stage():
    """The first stage's planes span the whole range, so it covers every valid pixel; an
    infinite tolerance covers all and a negative infinite one none, at every stage."""
    from casstereo_core.coverage import StageCoverage, network_output
    from casstereo_core.data import heldout_set
    model = build_model(load_preset("light_cas")).eval()
    sample = heldout_set(1, 64, 128, 192.0)[0]
    rows = {}
    for tolerance in (2.0, float("inf"), float("-inf")):
        counts = StageCoverage()
        counts.add(model, sample.left, sample.right, sample.disparity, 192.0, tolerance)
        rows[tolerance] = counts.rows()
        gt = np.nan_to_num(sample.disparity)
        assert counts.valid == int(((gt > 0) & (gt < 192.0)).sum())
    assert [r[0] for r in rows[2.0]] == [1, 2, 3]
    assert rows[2.0][0][1] == 100.0 and all(0.0 <= r[2] <= 100.0 for r in rows[2.0])
    assert all(r[1] == 100.0 for r in rows[float("inf")]) and all(r[1] == 0.0 for r in rows[float("-inf")])
    out = network_output(model, sample.left, sample.right, 192.0)
    half = np.zeros(gt.shape, bool)
    half[:, :64] = True
    masked = StageCoverage()
    masked.add_output(out, sample.disparity, 192.0, mask=half)
    assert masked.valid == int(((gt > 0) & (gt < 192.0) & half).sum()) > 0


def test_window_coverage_counts_any_window_but_not_the_gaps_between():
    """A stage with windows [10-12 | 30-33 | 60-62] covers truths of 11, 31 and 61, not 45."""
    from casstereo_core.cascade import CascadeOutput, StageOutput
    from casstereo_core.coverage import StageCoverage
    planes = torch.tensor([10.0, 11, 12, 30, 31, 32, 33, 60, 61, 62]).view(1, 10, 1, 1).expand(1, 10, 1, 4)
    gt = np.array([[11.0, 31.0, 45.0, 61.0]], np.float32)
    full = torch.from_numpy(gt)[None, None]
    stage = StageOutput(full, full, torch.full((1, 10, 1, 4), 0.1), planes, [], torch.zeros(1, 10, 1, 4), (3, 4, 3))
    counts = StageCoverage()
    counts.add_output(CascadeOutput([stage], full, full), gt, 192.0)
    assert counts.rows() == [(1, 75.0, 0.0, 0.0)]


def test_upsampling_oracle_takes_the_3x3_neighbour_nearest_the_truth():
    """At half resolution [[10, 20, 40]], full-resolution truths are reached through the
    neighbours the convex upsampling mixes (a 20 in the 10's block, a 10 in the 20's), not from
    two blocks away (the 10's block cannot reach 40), and beside the nearest value a pixel keeps
    its error; StageCoverage counts the oracle's bad-2."""
    from casstereo_core.cascade import CascadeOutput, StageOutput
    from casstereo_core.coverage import StageCoverage, upsampling_oracle
    half = torch.tensor([[[[10.0, 20.0, 40.0]]]])
    truth = torch.tensor([[[[10.0, 20.0, 10.0, 25.0, 40.0, 40.0],
                            [40.0, 10.0, 20.0, 20.0, 20.0, 31.0]]]])
    full = F.interpolate(half, scale_factor=2, mode="nearest")
    stage = StageOutput(half, full, torch.ones(1, 1, 1, 3), half, [], torch.zeros(1, 1, 1, 3), (1,))
    chosen = upsampling_oracle(stage, truth)
    assert chosen.tolist() == [[[[10.0, 20.0, 10.0, 20.0, 40.0, 40.0], [20.0, 10.0, 20.0, 20.0, 20.0, 40.0]]]]
    counts = StageCoverage()
    counts.add_output(CascadeOutput([stage], full, full), truth[0, 0].numpy(), 192.0, tolerance=100.0)
    assert counts.rows() == [(1, 100.0, 100.0 * 6 / 12, 100.0 * 3 / 12)]


def test_window_oracle_centres_a_refining_stage_on_the_truth():
    """Guided at stage 3, the stages before it are unchanged and stage 3's window holds the
    truth but at depth steps; the candidate oracle's guide is nowhere farther from the truth
    than stage 2's disparity, and nearer on some pixels; a guide unknown everywhere changes
    nothing; stage 1 has no window to guide."""
    from casstereo_core.coverage import StageCoverage, network_output
    from casstereo_core.data import heldout_set
    model = build_model(load_preset("light_cas")).eval()
    sample = heldout_set(1, 64, 128, 192.0)[0]
    gt = np.asarray(sample.disparity, np.float32)
    plain = network_output(model, sample.left, sample.right, 192.0)
    guided = network_output(model, sample.left, sample.right, 192.0, oracle=(3, gt))
    assert torch.equal(plain.stages[1].full, guided.stages[1].full)
    coverage = {}
    for name, out in (("plain", plain), ("guided", guided)):
        counts = StageCoverage()
        counts.add_output(out, gt, 192.0)
        coverage[name] = counts.rows()[2][1]
    assert coverage["guided"] > 90.0 > coverage["plain"]
    from casstereo_core.coverage import candidate_oracle
    guide = candidate_oracle(model, sample.left, sample.right, gt, 192.0, 3, 2)
    known = np.isfinite(gt) & (gt > 0)
    previous = plain.stages[1].full[0, 0].numpy()
    assert np.array_equal(np.isfinite(guide), known)
    assert np.all(np.abs(guide - gt)[known] <= np.abs(previous - gt)[known] + 1e-4)
    assert np.mean(np.abs(guide - gt)[known] < np.abs(previous - gt)[known] - 1.0) > 0.001
    unknown = network_output(model, sample.left, sample.right, 192.0, oracle=(3, np.full_like(gt, np.nan)))
    assert torch.equal(unknown.stages[2].full, plain.stages[2].full)
    with pytest.raises(ValueError, match="refining stage, 2 to 3, got 1"):
        network_output(model, sample.left, sample.right, 192.0, oracle=(1, gt))


def test_candidate_choice_counts_where_the_stage_takes_a_candidate():
    """With the candidate head's bias far down the stage never leaves its own window (never
    right on the opportunity, never wrong where the own window holds the truth); far up it
    always does; the matching prior's counts do not depend on the head."""
    from casstereo_core.coverage import CandidateChoice
    from casstereo_core.data import heldout_set
    model = build_model(load_preset("light_cas_candidates")).eval()
    sample = heldout_set(1, 64, 128, 192.0)[0]
    head = model.stages[2].regularization.candidate_scoring.head
    tallies = {}
    for bias in (-1e4, 1e4):
        torch.nn.init.constant_(head.bias, bias)
        tallies[bias] = CandidateChoice()
        tallies[bias].add(model, sample.left, sample.right, sample.disparity, 192.0, 3)
    shut, open_ = tallies[-1e4], tallies[1e4]
    gt = np.nan_to_num(sample.disparity)
    assert shut.valid == int(((gt > 0) & (gt < 192.0)).sum())
    assert shut.opportunity > 0 and shut.opportunity + shut.own <= shut.valid
    assert shut.network_right == 0 and shut.network_wrong == 0
    assert open_.network_wrong > 0 and 0 < open_.network_right <= open_.opportunity
    assert (shut.prior_right, shut.prior_wrong) == (open_.prior_right, open_.prior_wrong)
    with pytest.raises(ValueError, match="stage 2 of light_cas_candidates has no candidate windows"):
        shut.add(model, sample.left, sample.right, sample.disparity, 192.0, 2)


def test_error_regions_script_tables_network_and_sgbm(tmp_path):
    from test_evaluate import textured_pair, write_test_scene
    write_test_scene(tmp_path / "mb" / "Alpha", textured_pair("Alpha", 64, 128, 12, 1), ndisp=40)
    script = Path(__file__).resolve().parent.parent / "scripts" / "error_regions.py"
    done = subprocess.run([sys.executable, str(script), "--pairs", "1", "--data", str(tmp_path / "mb"), "--stages"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "held-out synthetic, 1 pairs" in done.stdout and "mb, 1 pairs (0 skipped)" in done.stdout
    tables = [t for t in done.stdout.split("\n\n") if t.startswith("| region")]
    assert len(tables) == 4  # per source: the regions, then the stages
    for table, stage_table in zip(tables[::2], tables[1::2]):
        rows = [line.split("|")[1:-1] for line in table.splitlines()][2:]
        assert [r[0].strip() for r in rows] == ["out of view", "occluded", "near a depth edge", "flat",
                                               "textured", "all"]
        shares = [float(r[1]) for r in rows[:-1]]
        assert sum(shares) == pytest.approx(100.0, abs=0.3)
        assert 0.0 <= float(rows[-1][2]) < 100.0 and 0.0 <= float(rows[-1][4]) < 100.0
        stage_rows = [line.split("|")[1:-1] for line in stage_table.splitlines()][2:]
        assert "stage 3 bad-2 %" in stage_table and len(stage_rows) == 6
        for row, stage_row in zip(rows, stage_rows):  # the last stage is the network's disparity
            assert stage_row[0] == row[0] and float(stage_row[3]) == float(row[2])
            assert float(stage_row[5]) <= float(stage_row[4]) <= float(stage_row[1]) + 1e-9
    fitted = subprocess.run([sys.executable, str(script), "--pairs", "1", "--scale", "auto", "--plane-fit"],
                            capture_output=True, text=True, timeout=300)
    assert fitted.returncode == 0, fitted.stderr
    assert "shipped weights, scale auto, plane fitting; dense" in fitted.stdout


def test_occlusion_from_disparity_finds_what_the_z_buffers_hide():
    from casstereo_core.data import heldout_set
    from casstereo_core.error_regions import occlusion_from_disparity
    row = np.full((1, 16), 4.0)
    row[0, 10:14] = 8.0  # a nearer bar: its right-view columns 2-5 cover background columns 6-9
    row[0, 15] = np.nan
    assert np.flatnonzero(occlusion_from_disparity(row)).tolist() == [6, 7, 8, 9]
    recalls, precisions = [], []
    for s in heldout_set(3, 256, 512, 192):
        found = occlusion_from_disparity(s.disparity)
        columns = np.arange(s.disparity.shape[1])[None]
        in_view = np.isfinite(s.disparity) & (columns - np.nan_to_num(s.disparity) >= 0)
        hidden = s.occlusion & in_view
        recalls.append((found & hidden).sum() / max(hidden.sum(), 1))
        precisions.append((found & hidden).sum() / max(found.sum(), 1))
    assert min(recalls) > 0.75 and min(precisions) > 0.9


def test_single_modal_radius_script_scores_each_variant_and_marks_the_presets():
    script = Path(__file__).resolve().parent.parent / "scripts" / "single_modal_radius.py"
    done = subprocess.run([sys.executable, str(script), "--pairs", "1", "--radii", "0,0,0", "4,4,0"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    rows = [line.split("|")[1:-1] for line in done.stdout.splitlines() if line.startswith("| ")][2:]
    assert [r[0].strip() for r in rows] == ["0,0,0", "4,4,0 (preset)"]
    assert all(0.0 < float(r[2]) < 100.0 for r in rows) and rows[0][1:] != rows[1][1:]
    bad = subprocess.run([sys.executable, str(script), "--radii", "4,4"], capture_output=True, text=True,
                         timeout=300)
    assert bad.returncode == 2 and bad.stderr.strip() == "error: each --radii entry needs 3 radii >= 0"


def _added_to_cascade(preset: str, fresh: str):
    """A random light_cas network (eval mode), the preset built on its weights with the part
    under ``fresh`` untrained, and one small held-out pair: left, right B x 3 x H x W and its
    ground truth B x 1 x H x W."""
    from casstereo_core.data import heldout_set
    from casstereo_core.estimator import to_tensor
    from casstereo_core.weights import load_into
    torch.manual_seed(0)
    cascade = build_model(load_preset("light_cas")).eval()
    model = build_model(load_preset(preset))
    load_into(model, cascade.state_dict(), "cascade", fresh=(fresh,))
    sample = heldout_set(1, 64, 128, 192.0)[0]
    left, right = (to_tensor(v, torch.device("cpu")) for v in (sample.left, sample.right))
    gt = torch.from_numpy(np.asarray(sample.disparity, np.float32))[None, None]
    return cascade, model, (left, right, gt)


def test_refinement_starts_as_the_identity_and_trains_alone():
    """Added to cascade weights, an untrained refinement all but returns the cascade's
    disparity (its gate starts almost shut); the unrefined disparity is a training head;
    trained alone on one pair its loss falls and the cascade's parameters do not move."""
    from casstereo_core.train import trainable, train_mode
    cascade, model, (left, right, gt) = _added_to_cascade("light_cas_refine", "refinement.")
    with torch.no_grad():
        change = model.eval()(left, right).disparity - cascade(left, right).disparity
    assert 0 < change.abs().max() and change.abs().mean() < 0.02
    frozen = {k: v.clone() for k, v in model.state_dict().items() if not k.startswith("refinement.")}
    optimizer = torch.optim.Adam(trainable(model, "refinement"), lr=3e-3)
    train_mode(model, "refinement")
    losses = []
    for _ in range(15):
        out = model(left, right, all_heads=True)
        refined, unrefined = out.stages[-1].full, out.stages[-1].aux_full[-1]
        loss, _ = cascade_loss(out, gt, model.preset.loss_weights, 192.0)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] and (refined - unrefined).abs().mean() > change.abs().mean()
    assert refined.min() >= 0
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in frozen.items())


def test_volume_filter_starts_at_zero_and_trains_alone():
    """Added to cascade weights, an untrained volume filter leaves the disparity exactly as it
    was; trained alone on one pair its stage's loss falls, it no longer scores zero, and the
    cascade's parameters do not move."""
    from casstereo_core.train import trainable, train_mode
    cascade, model, (left, right, gt) = _added_to_cascade("light_cas_hybrid", "stages.1.volume_filter.")
    with torch.no_grad():
        assert torch.equal(model.eval()(left, right).disparity, cascade(left, right).disparity)
    frozen = {k: v.clone() for k, v in model.state_dict().items() if ".volume_filter." not in k}
    optimizer = torch.optim.Adam(trainable(model, "volume_filter"), lr=3e-3)
    train_mode(model, "volume_filter")
    assert model.stages[1].volume_filter.training and not model.stages[1].regularization.training
    losses = []
    for _ in range(15):
        out = model(left, right, all_heads=True)
        valid = torch.isfinite(gt) & (gt > 0)
        loss = torch.nn.functional.smooth_l1_loss(out.stages[1].full[valid], gt[valid])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    volume = torch.randn(1, 8, 16, 8, 16)
    assert losses[-1] < losses[0] and model.stages[1].volume_filter(volume).abs().max() > 0
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in frozen.items())


def test_candidates_start_from_the_saved_stage_and_train_alone():
    """Added to light_cas weights, untrained candidate scoring leaves the disparity as it was
    when the candidate planes' scores are held far down, and near it as it starts; trained
    alone on one pair its stage's loss falls and nothing else moves."""
    from casstereo_core.train import trainable, train_mode
    fresh = "stages.2.regularization.candidate_scoring."
    cascade, model, (left, right, gt) = _added_to_cascade("light_cas_candidates", fresh)
    scoring = model.stages[2].regularization.candidate_scoring
    with torch.no_grad():
        saved = cascade(left, right).disparity
        start = model.eval()(left, right).disparity
        scoring.head.bias -= 1e4
        assert torch.allclose(model(left, right).disparity, saved, atol=1e-3)
        scoring.head.bias += 1e4
    assert (start - saved).abs().mean() < 0.5
    frozen = {k: v.clone() for k, v in model.state_dict().items() if not k.startswith(fresh)}
    optimizer = torch.optim.Adam(trainable(model, "candidate_scoring"), lr=3e-3)
    train_mode(model, "candidate_scoring")
    losses = []
    for _ in range(15):
        out = model(left, right, all_heads=True, single_modal_training=True)
        loss = cascade_loss(out, gt, (0.0, 0.0, 1.0), 192.0, 0.5)[0]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] and scoring.head.weight.abs().max() > 0
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in frozen.items())

"""SGBM fusion: the selector's evidence, the shipped selector on a constructed error, its
training (real forward and backward passes), its file, and its place in predict, bench, eval
and the node's parameters."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from casstereo_core import StereoEstimator
from casstereo_core.data import render_pair
from casstereo_core.fusion import (CANDIDATE_GAP, FEATURES, FusionSelector, SGBMFusion, as_uint8, fuse,
                                   fusion_features, load_selector, save_selector)
from casstereo_core.fusion_training import fusion_example, fusion_loss, train_selector
from casstereo_core.sgbm import SGBM
from casstereo_core.weights import WeightsError, write_safetensors

H, W, TOP = 192, 384, 64.0
PATCH = (slice(60, 140), slice(150, 280))
OFFSET = 9.0


@pytest.fixture(scope="module")
def scene():
    """A procedural pair, SGBM's disparity on it, and a 'network' disparity equal to the truth
    but OFFSET px off inside PATCH (the error the fusion is for)."""
    sample = render_pair(11, H, W, TOP, augment=False)
    truth = np.nan_to_num(sample.disparity, nan=0.0).astype(np.float32)
    network = truth.copy()
    network[PATCH] += OFFSET
    sgbm = SGBM.for_max_disparity(TOP).predict(sample.left, sample.right).disparity
    return sample.left, sample.right, truth, network, sgbm


def _bad2(disparity, truth, where):
    return float((np.abs(disparity - truth)[where] > 2.0).mean())


def test_features_are_zero_away_from_candidates(scene):
    left, right, truth, network, sgbm = scene
    features, candidates = fusion_features(network, sgbm, np.full((H, W), 0.8, np.float32), left, right)
    assert features.shape == (FEATURES, H, W) and features.dtype == np.float32
    expected = np.isfinite(sgbm) & (np.abs(np.nan_to_num(sgbm) - network) > CANDIDATE_GAP)
    np.testing.assert_array_equal(candidates, expected)
    assert 0.3 < candidates[PATCH].mean() and candidates.mean() < 0.5  # the patch, and SGBM's own errors
    assert not features[:, ~candidates].any() and np.isfinite(features).all()
    assert (features[-1] == candidates).all()  # the last channel marks them
    # the census cost of the offset disparity is higher than of SGBM's where SGBM is right
    right_there = candidates & (np.abs(np.nan_to_num(sgbm) - truth) < 1.0)
    assert (features[2][right_there] > features[3][right_there]).mean() > 0.8  # 5x5 box


def test_shipped_selector_mends_the_offset_patch_and_keeps_the_rest(scene):
    left, right, truth, network, sgbm = scene
    fused, switched = fuse(network, sgbm, np.full((H, W), 0.8, np.float32), left, right, load_selector())
    outside = np.ones((H, W), bool)
    outside[PATCH] = False
    assert _bad2(network, truth, PATCH) == 1.0
    assert _bad2(fused, truth, PATCH) < 0.5
    assert _bad2(fused, truth, outside) < 0.01  # network right there: few SGBM errors taken
    assert switched[PATCH].mean() > 0.5 and switched[outside].mean() < 0.02
    np.testing.assert_array_equal(fused[~switched], network[~switched])
    np.testing.assert_array_equal(fused[switched], sgbm[switched])


def test_fuse_rejects_mismatched_shapes(scene):
    left, right, _, network, sgbm = scene
    with pytest.raises(ValueError, match="differ in size"):
        fuse(network[:-1], sgbm, np.ones((H, W), np.float32), left, right, load_selector())


def test_training_lowers_the_loss_and_the_gradient_reaches_every_layer(scene):
    left, right, truth, network, sgbm = scene
    example = fusion_example(network, sgbm, np.full((H, W), 0.8, np.float32), left, right, truth)
    assert set(np.unique(example.target.numpy())) <= {0.0, 1.0}
    assert (example.weight[~torch.from_numpy(np.isfinite(sgbm))] == 0).all()
    selector = FusionSelector()
    logits = selector(example.features[None])[:, 0]
    fusion_loss(logits, example.target[None], example.weight[None]).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in selector.parameters())
    losses = []
    train_selector([example], steps=60, batch=4, crop=96, on_step=lambda step, loss: losses.append(loss))
    assert len(losses) == 60 and np.mean(losses[-10:]) < 0.7 * np.mean(losses[:10])
    with pytest.raises(ValueError, match="at least 256x256"):
        train_selector([example], steps=1, crop=256)


def test_selector_file_round_trip_and_errors(tmp_path, scene):
    selector = FusionSelector(width=8).eval()
    path = tmp_path / "selector.safetensors"
    save_selector(path, selector, {"recipe": "test"})
    loaded = load_selector(path)
    features = torch.from_numpy(fusion_features(*_inputs(scene))[0])[None]
    with torch.no_grad():
        torch.testing.assert_close(loaded(features), selector(features))
    with pytest.raises(WeightsError, match="weights file not found: .*missing.safetensors"):
        load_selector(tmp_path / "missing.safetensors")
    write_safetensors(tmp_path / "other.safetensors", selector.state_dict(), {"format": "casstereo-weights-1"})
    with pytest.raises(WeightsError, match="other.safetensors: metadata 'format' is 'casstereo-weights-1'"):
        load_selector(tmp_path / "other.safetensors")
    write_safetensors(tmp_path / "wide.safetensors", selector.state_dict(),
                      {"format": "casstereo-fusion-1", "width": "16"})
    with pytest.raises(WeightsError, match="wide.safetensors: tensor 'body.0.weight' has shape"):
        load_selector(tmp_path / "wide.safetensors")
    (tmp_path / "cut.safetensors").write_bytes(path.read_bytes()[:100])
    with pytest.raises(WeightsError, match="cut.safetensors: not a readable safetensors file"):
        load_selector(tmp_path / "cut.safetensors")


def _inputs(scene):
    left, right, _, network, sgbm = scene
    return network, sgbm, np.full((H, W), 0.8, np.float32), left, right


def test_image_types_fuse_alike(scene):
    left, right, _, network, _ = scene
    fusion = SGBMFusion()
    confidence = np.full((H, W), 0.8, np.float32)

    def fused(left, right):
        return fusion(fusion.match(left, right, TOP).result(), network, confidence, left, right)[0]
    reference = fused(left, right)
    for convert in (lambda im: im.astype(np.uint16) * 257, lambda im: im.astype(np.float32) / 255.0):
        np.testing.assert_array_equal(fused(convert(left), convert(right)), reference)
    mono = as_uint8(left[..., :1])
    assert mono.shape == (H, W) and mono.dtype == np.uint8


def test_predict_runs_it_before_propagation_and_times_it(scene):
    left, right, *_ = scene
    estimator = StereoEstimator.from_pretrained()
    plain = estimator.predict(left, right, max_disparity=TOP)
    fused = estimator.predict(left, right, max_disparity=TOP, sgbm_fusion=True)
    assert "sgbm_fusion" in fused.timings_ms and "sgbm_fusion" not in plain.timings_ms
    np.testing.assert_array_equal(fused.stages[-1], plain.disparity)
    fusion = SGBMFusion()
    expected = fusion(fusion.match(left, right, TOP).result(), plain.disparity, plain.confidence, left, right)[0]
    np.testing.assert_array_equal(fused.disparity, expected)
    assert (fused.disparity != plain.disparity).any()
    both = estimator.predict(left, right, max_disparity=TOP, sgbm_fusion=True, propagation=True)
    from casstereo_core.propagation import propagate
    np.testing.assert_array_equal(both.disparity, propagate(expected, left, right)[0])


def test_bench_eval_and_node_parameters_take_it():
    from casstereo_core.bench import make_runner
    runner = make_runner("light_cas+sgbm_fusion+plane_fit", "cpu", "fp32")
    assert runner.sgbm_fusion and runner.plane_fit and not runner.propagation
    import argparse

    from casstereo_core.evaluate import add_arguments, network_settings
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert parser.parse_args(["--sgbm-fusion"]).sgbm_fusion and not parser.parse_args([]).sgbm_fusion
    assert "SGBM fusion on" in network_settings(runner)
    from casstereo_ros.params import StereoParams
    assert StereoParams().sgbm_fusion is False and StereoParams(sgbm_fusion=True).sgbm_fusion


def test_training_script_writes_a_selector_and_scores_thresholds(tmp_path):
    script = Path(__file__).resolve().parent.parent / "scripts" / "train_fusion.py"
    out = tmp_path / "selector.safetensors"
    done = subprocess.run([sys.executable, str(script), "--presets", "light_cas", "--pairs", "1", "--steps", "3",
                           "--tuning-pairs", "1", "--thresholds", "0.5", "0.9", "--out", str(out)],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert isinstance(load_selector(out), FusionSelector)
    rows = [line.split("|")[1:-1] for line in done.stdout.splitlines() if line.startswith("| light_cas")]
    assert [r[1].strip() for r in rows] == ["network alone", "0.5 (module)", "0.9"]
    assert all(0.0 < float(cell.split("/")[0]) < 100.0 for r in rows for cell in r[2:])
    bad = subprocess.run([sys.executable, str(script), "--thresholds", "1.5"], capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode == 2 and bad.stderr.startswith("error: --thresholds must lie in (0, 1)")

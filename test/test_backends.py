"""Inference backends and ONNX export: the exported graph (warping included) runs in
onnxruntime and OpenVINO and matches PyTorch; bad combinations are one-line errors."""
import warnings

import numpy as np
import onnx
import onnxruntime
import pytest
import torch

from casstereo_core import StereoEstimator
from casstereo_core.cli import main
from casstereo_core.data import heldout_set

PARITY_PX = 0.05


@pytest.fixture(scope="module")
def pair():
    sample = heldout_set(1, 192, 320)[0]
    return sample.left, sample.right


@pytest.fixture(scope="module")
def reference(pair):
    est = StereoEstimator.from_pretrained()
    return {m: est.predict(*pair, max_disparity=m) for m in (None, 90.0)}


@pytest.mark.parametrize("backend", ["onnxruntime", "openvino"])
def test_backend_matches_torch(backend, pair, reference):
    est = StereoEstimator.from_pretrained(backend=backend)
    assert est.backend.name == backend
    for max_disparity, expected in reference.items():
        out = est.predict(*pair, max_disparity=max_disparity)
        both = np.isfinite(out.disparity) & np.isfinite(expected.disparity)
        assert both.mean() > 0.99
        assert np.abs(out.disparity - expected.disparity)[both].mean() < PARITY_PX
        assert np.abs(out.confidence - expected.confidence).mean() < 0.01
        assert len(out.stages) == len(expected.stages) and "network" in out.timings_ms
    # max_disparity is a graph input, not a constant baked in at export
    capped = est.predict(*pair, max_disparity=40.0).disparity
    assert np.nanmax(capped) <= 40.0 + 1e-3 < np.nanmax(reference[None].disparity)


@pytest.mark.parametrize("backend", ["onnxruntime", "openvino"])
def test_backend_follows_a_change_of_input_size(backend, pair):
    """OpenVINO compiles per input size: a frame of a new size runs at that size, and the
    first size again after it."""
    est, torch_est = StereoEstimator.from_pretrained(backend=backend), StereoEstimator.from_pretrained()
    for left, right in [(v[:128, :256] for v in pair), pair]:
        out, expected = est.predict(left, right), torch_est.predict(left, right)
        assert out.disparity.shape == left.shape[:2]
        both = np.isfinite(out.disparity) & np.isfinite(expected.disparity)
        assert both.mean() > 0.99
        assert np.abs(out.disparity - expected.disparity)[both].mean() < PARITY_PX


def test_torch_bf16_autocast_runs_close_to_fp32(pair, reference):
    from casstereo_core.estimator import bf16_is_native
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        est = StereoEstimator.from_pretrained(precision="bf16")
    # where the CPU would emulate bf16, the estimator says so once
    emulated = [w for w in caught if "bf16 is emulated" in str(w.message)]
    assert len(emulated) == (0 if bf16_is_native(torch.device("cpu")) else 1)
    out = est.predict(*pair)
    expected = reference[None].disparity
    both = np.isfinite(out.disparity) & np.isfinite(expected)
    assert out.disparity.dtype == np.float32 and both.mean() > 0.99
    gap = np.abs(out.disparity - expected)[both]
    # bf16 rounding can flip the single-modal pick where stage 1 is two-moded, moving a
    # patch to the other surface (9 % of this pair by over 1 px with the phase-5 weights;
    # bad-2 on the 40-pair set is the same in both), so most pixels, not the mean, must agree
    assert np.median(gap) < 0.2 and (gap < 1.0).mean() > 0.85 and gap.mean() < 1.0


def test_openvino_bf16_runs_close_to_torch(pair, reference):
    """bf16 where the CPU has bf16 instructions (AMX, AVX-512 BF16), fp32 elsewhere."""
    est = StereoEstimator.from_pretrained(backend="openvino", precision="bf16")
    out = est.predict(*pair)
    expected = reference[None].disparity
    both = np.isfinite(out.disparity) & np.isfinite(expected)
    assert both.mean() > 0.99 and np.abs(out.disparity - expected)[both].mean() < 0.5


@pytest.mark.parametrize("precision", ["bf16", "int8"])
def test_openvino_below_fp32_keeps_the_warping_grids_fp32(pair, precision):
    """The CPU plugin lowers to bf16 what lies upstream of a convolution, the warping's column
    arithmetic too; every GridSample's grid must come from an fp32 node, with no bf16
    reorder between."""
    import openvino

    if "BF16" not in openvino.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES"):
        pytest.skip("this CPU has no bf16 instructions: OpenVINO runs bf16 as fp32")
    est = StereoEstimator.from_pretrained(backend="openvino", precision=precision)
    est.predict(*pair)
    runtime = est.backend.compiled.get_runtime_model()
    samplers = [op for op in runtime.get_ordered_ops() if op.get_rt_info()["layerType"].astype(str) == "GridSample"]
    assert len(samplers) >= 10
    for sampler in samplers:
        source = sampler.input_value(1).get_node()
        while True:
            info = source.get_rt_info()
            assert info["runtimePrecision"].astype(str) == "f32", sampler.get_friendly_name()
            if info["layerType"].astype(str) not in ("Reorder", "Reshape"):
                break
            source = source.input_value(0).get_node()


@pytest.mark.parametrize("kwargs, message", [
    ({"backend": "tensorrt"}, "unknown backend 'tensorrt'; use torch, onnxruntime, openvino"),
    ({"backend": "onnxruntime", "precision": "bf16"}, "backend onnxruntime runs fp32;"),
    ({"backend": "openvino", "precision": "fp16"}, "fp16 needs a CUDA device"),
    ({"backend": "openvino", "compile": True}, "compile applies to backend torch, not openvino"),
])
def test_bad_backend_combinations(kwargs, message):
    with pytest.raises(ValueError, match=message):
        StereoEstimator.from_preset("light_cas", **kwargs)


def test_max_disparity_above_the_range_is_refused_before_any_backend(pair):
    est = StereoEstimator.from_preset("light_cas", backend="onnxruntime")
    with pytest.raises(ValueError, match="exceeds the preset's range 192"):
        est.predict(*pair, max_disparity=300.0)


def test_export_cli_writes_a_graph_for_any_size(tmp_path, pair, reference, capsys):
    out = tmp_path / "light.onnx"
    assert main(["export", "-o", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out and out.is_file()
    assert not list(tmp_path.glob(".*tmp"))
    graph = onnx.load(str(out))
    meta = {p.key: p.value for p in graph.metadata_props}
    assert '"name": "light_cas"' in meta["preset"] and "light_cas.safetensors" in meta["weights"]
    # the one average pool centres stage 2 on stage 1's full-resolution disparity; stage 3
    # takes stage 2's on its own grid (no interpolation, so no bf16 rounding in OpenVINO)
    assert [node.op_type for node in graph.graph.node].count("AveragePool") == 1
    session = onnxruntime.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    left, right = (np.ascontiguousarray(v.transpose(2, 0, 1)[None], dtype=np.float32) / 255.0 for v in pair)
    confidence, *stages = session.run(None, {"left": left, "right": right,
                                             "max_disparity": np.array(192.0, np.float32)})
    assert confidence.shape == (1, 1, 192, 320) and len(stages) == 3
    assert np.abs(stages[-1][0, 0] - reference[None].disparity).mean() < PARITY_PX
    # narrower than the graph's example and than the first stage's largest shift (16 < 24
    # columns at 1/8): every stage still matches PyTorch
    narrow = heldout_set(1, 64, 128)[0]
    expected = StereoEstimator.from_pretrained().predict(narrow.left, narrow.right)
    feeds = {"left": narrow.left, "right": narrow.right}
    feeds = {k: np.ascontiguousarray(v.transpose(2, 0, 1)[None], dtype=np.float32) / 255.0 for k, v in feeds.items()}
    _, *stages = session.run(None, {**feeds, "max_disparity": np.array(192.0, np.float32)})
    for got, want in zip(stages, expected.stages):
        assert np.abs(got[0, 0] - want).mean() < PARITY_PX


@pytest.mark.parametrize("name, message", [("model.pt", "must end in .onnx"),
                                           ("missing/model.onnx", "does not exist")])
def test_export_errors_leave_nothing(tmp_path, capsys, name, message):
    assert main(["export", "-o", str(tmp_path / name)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and err.count("\n") == 1
    assert not list(tmp_path.rglob("*.onnx*")) and not list(tmp_path.rglob("*.pt"))


def test_a_refinement_exports_and_matches_torch(pair):
    """The refinement's warping and neighbour shifts export: onnxruntime runs a preset that has
    one (its head perturbed so that it moves the disparity) as PyTorch does."""
    from casstereo_core.cascade import build_model
    from casstereo_core.presets import load_preset
    torch.manual_seed(0)
    model = build_model(load_preset("light_cas_refine")).eval()
    model.set_edge_spread(None)  # a random network's edge picks are near-ties that flip between backends
    torch.nn.init.normal_(model.refinement.head.weight, std=0.3)
    expected = StereoEstimator(model, trained=True).predict(*pair)
    out = StereoEstimator(model, trained=True, backend="onnxruntime").predict(*pair)
    both = np.isfinite(out.disparity) & np.isfinite(expected.disparity)
    assert both.mean() > 0.99
    assert np.abs(out.disparity - expected.disparity)[both].mean() < PARITY_PX
    model.refinement = None
    unrefined = StereoEstimator(model, trained=True).predict(*pair).disparity
    assert np.nanmean(np.abs(unrefined - expected.disparity)) > 4 * PARITY_PX


@pytest.mark.parametrize("backend", ["onnxruntime", "openvino"])
def test_an_exported_graph_runs_when_no_pixel_is_on_a_depth_edge(backend, pair):
    """The mode pick's edge columns are a data-dependent shape in the exported graph; with a
    threshold that no pixel passes the set is empty, and the graph still runs as PyTorch does."""
    model = StereoEstimator.from_pretrained().model
    model.set_edge_spread(1e9)
    expected = StereoEstimator(model, trained=True).predict(*pair).disparity
    out = StereoEstimator(model, trained=True, backend=backend).predict(*pair).disparity
    model.set_edge_spread(None)
    assert np.array_equal(StereoEstimator(model, trained=True).predict(*pair).disparity, expected, equal_nan=True)
    both = np.isfinite(out) & np.isfinite(expected)
    assert both.mean() > 0.99
    assert np.abs(out - expected)[both].mean() < PARITY_PX


def _volume_filter(model):
    """Perturb light_cas_hybrid's volume filter head so that it moves the disparity; returns
    what shuts it."""
    head = model.stages[1].volume_filter.regularization.heads[0][-1].weight
    torch.nn.init.normal_(head, std=1.0)
    return head.zero_


def _candidates(model):
    """Raise light_cas_candidates' candidate scores so that they win on some pixels; returns
    what shuts them."""
    bias = model.stages[2].regularization.candidate_scoring.head.bias
    bias += 5.0
    return lambda: bias.sub_(1e4)


@pytest.mark.parametrize("preset, added", [("light_cas_hybrid", _volume_filter),
                                           ("light_cas_candidates", _candidates)])
def test_an_added_part_exports_and_matches_torch(pair, preset, added):
    """onnxruntime runs a preset with a 3D volume filter beside a 2D stage, or with candidate
    windows at the last stage, made to move the disparity, as PyTorch does."""
    from casstereo_core.cascade import build_model
    from casstereo_core.presets import load_preset
    torch.manual_seed(0)
    model = build_model(load_preset(preset)).eval()
    model.set_edge_spread(None)  # a random network's edge picks are near-ties that flip between backends
    with torch.no_grad():
        shut = added(model)
    expected = StereoEstimator(model, trained=True).predict(*pair)
    out = StereoEstimator(model, trained=True, backend="onnxruntime").predict(*pair)
    both = np.isfinite(out.disparity) & np.isfinite(expected.disparity)
    assert both.mean() > 0.99
    assert np.abs(out.disparity - expected.disparity)[both].mean() < PARITY_PX
    with torch.no_grad():
        shut()
    without = StereoEstimator(model, trained=True).predict(*pair).disparity
    assert np.nanmean(np.abs(without - expected.disparity)) > 4 * PARITY_PX

"""int8 in OpenVINO: the shipped graph runs quantised and close to PyTorch; `casstereo quantize`
writes a graph for its weights and for no others; a missing or stale graph and a backend
without int8 are one-line errors."""
import shutil

import cv2
import numpy as np
import pytest

from casstereo_core import StereoEstimator
from casstereo_core.cli import main
from casstereo_core.data import heldout_set
from casstereo_core.quantization import int8_graph_path
from casstereo_core.weights import read_weights, save_weights, shipped_weights


@pytest.fixture(scope="module")
def pair():
    sample = heldout_set(1, 256, 512)[0]
    return sample.left, sample.right


@pytest.fixture(scope="module")
def expected(pair):
    return StereoEstimator.from_pretrained().predict(*pair)


def gap_to(expected, out) -> np.ndarray:
    both = np.isfinite(out.disparity) & np.isfinite(expected.disparity)
    assert both.mean() > 0.99
    return np.abs(out.disparity - expected.disparity)[both]


def int8_convolutions(estimator: StereoEstimator) -> int:
    """Convolutions of the compiled network that run on 8-bit inputs."""
    runtime = estimator.backend.compiled.get_runtime_model()
    return sum(op.get_rt_info()["layerType"].astype(str) == "Convolution"
               and op.get_rt_info()["runtimePrecision"].astype(str) in ("u8", "i8")
               for op in runtime.get_ordered_ops())


def test_the_shipped_int8_graph_runs_quantised_and_close_to_torch(pair, expected):
    est = StereoEstimator.from_pretrained(backend="openvino", precision="int8")
    gap = gap_to(expected, est.predict(*pair))
    assert np.median(gap) < 0.1 and gap.mean() < 0.3
    assert int8_convolutions(est) >= 20


def test_quantize_writes_a_graph_for_its_weights_only(tmp_path, pair, expected, capsys):
    weights = tmp_path / "mine.safetensors"
    shutil.copy(shipped_weights("light_cas"), weights)
    assert main(["quantize", "--weights", str(weights), "--pairs", "2"]) == 0
    graph = int8_graph_path(weights)
    assert graph.name == "mine.int8.xml" and graph.is_file() and graph.with_suffix(".bin").is_file()
    assert str(graph) in capsys.readouterr().out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.int8.bin", "mine.int8.xml", "mine.safetensors"]
    est = StereoEstimator.from_pretrained(weights=weights, backend="openvino", precision="int8")
    assert np.median(gap_to(expected, est.predict(*pair))) < 0.2 and int8_convolutions(est) >= 20

    tensors, preset, metadata = read_weights(weights)
    first = sorted(tensors)[0]
    tensors[first] = tensors[first] * 1.01
    save_weights(weights, tensors, preset, metadata)
    with pytest.raises(ValueError, match="mine.int8.xml was quantised from other weights than .*mine.safetensors; "
                                         "make it with `casstereo quantize --weights"):
        StereoEstimator.from_pretrained(weights=weights, backend="openvino", precision="int8")


def test_a_missing_int8_graph_is_a_one_line_cli_error(tmp_path, pair, capsys):
    weights = tmp_path / "bare.safetensors"
    shutil.copy(shipped_weights("light_cas"), weights)
    left = tmp_path / "left.png"
    cv2.imwrite(str(left), pair[0])
    assert main(["infer", str(left), str(left), "-o", str(tmp_path / "d.pfm"), "--weights", str(weights),
                 "--backend", "openvino", "--precision", "int8"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err
    assert f"no int8 graph for {weights}" in err and "casstereo quantize --weights" in err


@pytest.mark.parametrize("kwargs, message", [
    ({"precision": "int8"}, "backend torch runs fp32 or fp16 or bf16; for int8 use backend openvino"),
    ({"precision": "int8", "backend": "onnxruntime"}, "backend onnxruntime runs fp32; for int8 use backend openvino"),
    ({"precision": "int8", "backend": "openvino"}, "precision int8 needs trained weights"),
])
def test_int8_is_openvino_with_trained_weights(kwargs, message):
    with pytest.raises(ValueError, match=message):
        StereoEstimator.from_preset("light_cas", **kwargs)

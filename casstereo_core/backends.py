"""Inference backends: the network in PyTorch, or exported to ONNX and run by ONNX Runtime
or OpenVINO. Each maps a padded pair to (confidence, per-stage disparities)."""
from __future__ import annotations

import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from .cascade import CascadeStereo
from .export import export_onnx, output_names
from .timing import Timer

if TYPE_CHECKING:
    import openvino

BACKENDS = ("torch", "onnxruntime", "openvino")
PRECISIONS = ("fp32", "fp16", "bf16", "int8")
AUTOCAST = {"fp32": None, "fp16": torch.float16, "bf16": torch.bfloat16}  # torch's precisions
BACKEND_PRECISIONS = {"torch": ("fp32", "fp16", "bf16"), "onnxruntime": ("fp32",),
                      "openvino": ("fp32", "bf16", "int8")}
Maps = tuple[torch.Tensor, list[torch.Tensor]]


class TorchBackend:
    """The PyTorch model itself, optionally under fp16/bf16 autocast and torch.compile."""

    name = "torch"

    def __init__(self, model: CascadeStereo, device: torch.device, precision: str, compile: bool = False) -> None:
        self.device, self.dtype = device, AUTOCAST[precision]
        self.model = torch.compile(model) if compile else model

    def __call__(self, left: torch.Tensor, right: torch.Tensor, max_disparity: float | None,
                 timer: Timer) -> Maps:
        """left, right: 1 x 3 x H x W on the device. Returns confidence 1 x 1 x H x W and the
        stages' disparities, each 1 x 1 x H x W, coarse to fine."""
        with torch.autocast(self.device.type, dtype=self.dtype or torch.float32, enabled=self.dtype is not None):
            out = self.model(left, right, max_disparity=max_disparity, timer=timer)
        return out.confidence, [stage.full for stage in out.stages]


class _OnnxBackend:
    """Shared part of the ONNX runtimes: export once into a temporary file, load, run."""

    name = ""

    def __init__(self, model: CascadeStereo, threads: int, precision: str = "fp32") -> None:
        self.max_disparity = float(model.preset.max_disparity)
        self.outputs = output_names(len(model.preset.stages))
        self._open(model, threads, precision)

    def _open(self, model: CascadeStereo, threads: int, precision: str) -> None:
        """Export ``model`` into a temporary ONNX file and load it."""
        with tempfile.TemporaryDirectory(prefix="casstereo-") as folder:
            self._load(export_onnx(model, Path(folder) / "model.onnx"), threads, precision)

    def _load(self, path: Path, threads: int, precision: str) -> None:
        raise NotImplementedError

    def _run(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        raise NotImplementedError

    def __call__(self, left: torch.Tensor, right: torch.Tensor, max_disparity: float | None,
                 timer: Timer) -> Maps:
        """As TorchBackend.__call__ (CPU tensors)."""
        feeds = {"left": left.contiguous().numpy(), "right": right.contiguous().numpy(),
                 "max_disparity": np.array(max_disparity or self.max_disparity, dtype=np.float32)}
        with timer("network"):
            maps = [torch.from_numpy(np.asarray(m)) for m in self._run(feeds)]
        return maps[0], maps[1:]


class OnnxRuntimeBackend(_OnnxBackend):
    """ONNX Runtime's CPU execution provider."""

    name = "onnxruntime"

    def _load(self, path: Path, threads: int, precision: str) -> None:
        import onnxruntime

        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads
        options.log_severity_level = 3
        self.session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])

    def _run(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        return self.session.run(self.outputs, feeds)


def openvino_config(threads: int, precision: str = "fp32") -> dict[str, object]:
    """OpenVINO CPU plugin settings: `threads` threads, latency first, fp32, bf16 or int8. Left
    to itself the plugin picks bf16 on CPUs with AMX or AVX-512 BF16 (0.2 px mean off torch's
    output on one) and fp32 elsewhere, so fp32 is asked for explicitly. bf16, and what an int8
    graph does not quantise, run in bf16 where the CPU has bf16 instructions and in fp32
    elsewhere."""
    return {"INFERENCE_NUM_THREADS": threads, "PERFORMANCE_HINT": "LATENCY",
            "INFERENCE_PRECISION_HINT": {"fp32": "f32", "bf16": "bf16", "int8": "bf16"}[precision]}


def keep_grids_fp32(model: openvino.Model) -> None:
    """Make every GridSample's sampling grid (B x H x N x 2, normalised columns) an output of
    ``model`` too. In bf16 the CPU plugin lowers the nodes upstream of a convolution, the
    warping's column arithmetic among them (a column of ~400 in bf16 is a multiple of 2), but
    keeps what feeds a graph output in fp32. With the grids in bf16 the int8 graph's final
    disparity on a real scene came out 0.2 px too large (bad-1 10 -> 18 %), and plain bf16's
    was 0.1 px off fp32's; with them in fp32, 0.08 and 0.05 px off fp32's on average."""
    model.add_outputs([op.input_value(1) for op in model.get_ordered_ops() if op.get_type_name() == "GridSample"])


def compile_openvino(model: openvino.Model, size: tuple[int, int], config: dict[str, object]) -> openvino.CompiledModel:
    """The exported network compiled for one input size H x W (static shapes: in bf16 10-20 %
    faster than the dynamic graph, in fp32 the same); below fp32, its warping grids stay fp32."""
    import openvino

    static = model.clone()
    shape = [1, 3, *size]
    static.reshape({"left": shape, "right": shape, "max_disparity": []})
    if config["INFERENCE_PRECISION_HINT"] != "f32":
        keep_grids_fp32(static)
    return openvino.Core().compile_model(static, "CPU", config)


class OpenVinoBackend(_OnnxBackend):
    """OpenVINO's CPU plugin, compiled for the input size on its first frame of that size
    (about a second; the last size's network is kept). int8 runs the quantised graph that
    ``casstereo quantize`` wrote beside ``weights`` instead of exporting the network."""

    name = "openvino"

    def __init__(self, model: CascadeStereo, threads: int, precision: str = "fp32",
                 weights: Path | None = None) -> None:
        self.weights = weights
        super().__init__(model, threads, precision)

    def _open(self, model: CascadeStereo, threads: int, precision: str) -> None:
        if precision != "int8":
            super()._open(model, threads, precision)
            return
        from .quantization import read_int8_graph

        if self.weights is None:
            raise ValueError("precision int8 needs trained weights and their int8 graph (casstereo quantize)")
        self._setup(read_int8_graph(self.weights), threads, precision)

    def _load(self, path: Path, threads: int, precision: str) -> None:
        import openvino

        self._setup(openvino.Core().read_model(str(path)), threads, precision)

    def _setup(self, model: openvino.Model, threads: int, precision: str) -> None:
        self.model = model
        self.config = openvino_config(threads, precision)
        self.size: tuple[int, int] | None = None

    def _run(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        size = feeds["left"].shape[-2:]
        if size != self.size:
            self.compiled = compile_openvino(self.model, size, self.config)
            self.request = self.compiled.create_infer_request()
            self.size = size
        result = self.request.infer(feeds)
        return [result[self.compiled.output(name)] for name in self.outputs]


def make_backend(name: str, model: CascadeStereo, device: torch.device, precision: str,
                 compile: bool = False, weights: Path | None = None) -> TorchBackend | _OnnxBackend:
    """The backend ``name`` for ``model`` (``compile``: torch.compile, torch only; ``weights``:
    the file it was loaded from, whose int8 graph precision int8 runs);
    ValueError naming an unsupported combination."""
    if name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r}; use {', '.join(BACKENDS)}")
    allowed = BACKEND_PRECISIONS[name]
    if precision not in allowed:
        other = next(backend for backend, precisions in BACKEND_PRECISIONS.items() if precision in precisions)
        raise ValueError(f"backend {name} runs {' or '.join(allowed)}; for {precision} use backend {other}")
    if name == "torch":
        return TorchBackend(model, device, precision, compile)
    if compile:
        raise ValueError(f"compile applies to backend torch, not {name}")
    if device.type != "cpu":
        raise ValueError(f"backend {name} runs on the CPU; use device cpu (or backend torch for {device})")
    try:
        if name == "onnxruntime":
            return OnnxRuntimeBackend(model, torch.get_num_threads(), precision)
        return OpenVinoBackend(model, torch.get_num_threads(), precision, weights)
    except ImportError as exc:
        raise ValueError(f"backend {name} needs the {exc.name} package: pip install {exc.name}") from None

"""StereoEstimator: the inference API (padding, scaling, devices, precision, timings)."""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from .allocator import keep_freed_memory
from .backends import PRECISIONS, make_backend
from .cascade import CascadeStereo, build_model
from .fusion import SGBMFusion
from .presets import Preset, load_preset
from .plane_fit import fit_planes
from .propagation import propagate
from .scaling import range_fill_scale
from .timing import SectionTimer
from .weights import DEFAULT_PRESET, WeightsError, load_into, read_weights, runnable_preset, shipped_weights

_SCALES = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0,
           np.dtype(np.float32): 1.0, np.dtype(np.float64): 1.0}


@dataclass
class StereoOutput:
    """Result of one pair at the input's resolution, disparities in input pixels.

    disparity, confidence: H x W float32 (disparity NaN where invalid, confidence in [0, 1]);
    stages: H x W float32 per stage, coarse to fine (the network's own, before any SGBM fusion,
    census propagation or plane fitting); timings_ms: per section and "total".
    """

    disparity: np.ndarray
    confidence: np.ndarray
    stages: list[np.ndarray]
    timings_ms: dict[str, float] = field(default_factory=dict)


def resolve_device(device: str | torch.device) -> torch.device:
    """'auto' picks CUDA when available; asking for CUDA without one is an error."""
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"unknown device {device!r}; use auto, cpu or cuda") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} requested but CUDA is not available")
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"unsupported device {device!r}; use auto, cpu or cuda")
    return dev


def bf16_is_native(device: torch.device) -> bool:
    """Whether bf16 runs in hardware on ``device``: CUDA, or a CPU with AMX or AVX-512 BF16.
    Elsewhere oneDNN emulates it, far slower than fp32 (a light_cas training step on a
    2-core AVX2 CPU: about 75 s against 4 s)."""
    if device.type == "cuda":
        return True
    return torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported()


def bf16_warning(device: torch.device) -> str | None:
    """A one-line warning when bf16 would be emulated on ``device``, else None."""
    if bf16_is_native(device):
        return None
    return ("warning: this CPU has neither AMX nor AVX-512 BF16, so bf16 is emulated and many "
            "times slower than fp32: use fp32 here")


def check_pair(left: np.ndarray, right: np.ndarray, min_size: int) -> None:
    """Raise ValueError naming the problem unless left/right are a usable image pair."""
    for name, image in (("left", left), ("right", right)):
        if not isinstance(image, np.ndarray):
            raise ValueError(f"{name} image must be a numpy array, got {type(image).__name__}")
    if left.shape != right.shape:
        raise ValueError(f"left and right differ in shape: {left.shape} vs {right.shape}")
    if left.dtype != right.dtype:
        raise ValueError(f"left and right differ in dtype: {left.dtype} vs {right.dtype}")
    if left.dtype not in _SCALES:
        raise ValueError(f"unsupported dtype {left.dtype}; use uint8, uint16 or float in [0, 1]")
    if left.ndim not in (2, 3) or (left.ndim == 3 and left.shape[2] not in (1, 3)):
        raise ValueError(f"unsupported image shape {left.shape}; expected H x W (mono) or H x W x 3 (RGB)")
    if left.size == 0:
        raise ValueError(f"empty image {left.shape}")
    h, w = left.shape[:2]
    if h < min_size or w < min_size:
        raise ValueError(f"image {w}x{h} is smaller than the network's minimum {min_size}x{min_size}")
    if left.dtype.kind == "f":
        for name, image in (("left", left), ("right", right)):
            if not np.isfinite(image).all():
                raise ValueError(f"{name} image has non-finite values")


def to_tensor(image: np.ndarray, device: torch.device) -> torch.Tensor:
    """H x W [x C] image -> 1 x 3 x H x W float32 in [0, 1] on device."""
    scale = _SCALES[image.dtype]
    t = torch.from_numpy(np.ascontiguousarray(image)).to(device)
    t = t.to(torch.float32) / scale
    if t.dim() == 2:
        t = t.unsqueeze(-1)
    t = t.permute(2, 0, 1).unsqueeze(0)
    return t.expand(1, 3, *t.shape[-2:]) if t.shape[1] == 1 else t


def pad_to_multiple(images: torch.Tensor, multiple: int) -> torch.Tensor:
    """Replicate-pad B x C x H x W at the bottom and right up to multiples of ``multiple``."""
    h, w = images.shape[-2:]
    return F.pad(images, (0, -w % multiple, 0, -h % multiple), mode="replicate")


def crop_to(maps: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Undo pad_to_multiple: the top-left H x W of B x C x H' x W'."""
    return maps[..., :size[0], :size[1]]


class StereoEstimator:
    """A cascade network ready for inference on numpy image pairs."""

    def __init__(self, model: CascadeStereo, device: str | torch.device = "cpu", trained: bool = False,
                 precision: str = "fp32", metadata: dict[str, str] | None = None,
                 source: str | None = None, backend: str = "torch", compile: bool = False) -> None:
        # the ONNX backends run on the CPU, so "auto" means the CPU for them
        self.device = resolve_device("cpu" if backend != "torch" and str(device) == "auto" else device)
        if precision not in PRECISIONS:
            raise ValueError(f"unknown precision {precision!r}; use {', '.join(PRECISIONS)}")
        if precision == "fp16" and self.device.type != "cuda":
            raise ValueError("precision fp16 needs a CUDA device; use fp32 or bf16 on the CPU")
        self.precision = precision
        if precision == "bf16" and backend == "torch" and (text := bf16_warning(self.device)):
            warnings.warn(text, stacklevel=2)
        if self.device.type == "cpu":
            keep_freed_memory()
        self.model = model.to(self.device).eval()
        self.backend = make_backend(backend, self.model, self.device, precision, compile,
                                    Path(source) if trained and source else None)
        self.trained = trained
        self.metadata = metadata or {}
        self.source = source
        self._sgbm_fusion: SGBMFusion | None = None

    @property
    def preset(self) -> Preset:
        return self.model.preset

    @property
    def min_size(self) -> int:
        """Smallest accepted image side (after scaling), in pixels."""
        return self.preset.input_multiple

    @classmethod
    def from_preset(cls, preset: str | Preset, device: str = "cpu", precision: str = "fp32",
                    seed: int = 0, backend: str = "torch", compile: bool = False) -> StereoEstimator:
        """An untrained network (random weights from ``seed``), for tests and benchmarks."""
        spec = load_preset(preset) if isinstance(preset, str) else preset
        torch.manual_seed(seed)
        return cls(build_model(spec), device, trained=False, precision=precision, source=f"preset {spec.name}",
                   backend=backend, compile=compile)

    @classmethod
    def from_pretrained(cls, weights: str | Path | None = None, preset: str | None = None,
                        device: str = "cpu", precision: str = "fp32", backend: str = "torch",
                        compile: bool = False) -> StereoEstimator:
        """Trained weights: a file, or the package's shipped weights for ``preset``
        (the default preset when both are None), run by ``backend`` (torch, onnxruntime,
        openvino), optionally torch.compile'd."""
        if weights is None:
            path = shipped_weights(preset or DEFAULT_PRESET)
            if not path.is_file():
                raise WeightsError(
                    f"no shipped weights for preset {preset or DEFAULT_PRESET!r}: {path} is missing; "
                    f"train them with `casstereo train --preset {preset or DEFAULT_PRESET}` or pass weights=PATH")
        else:
            path = Path(weights)
        tensors, spec, metadata = read_weights(path)
        if preset is not None and spec.name != preset:
            raise WeightsError(f"{path} holds preset {spec.name!r}, not the requested {preset!r}")
        model = build_model(runnable_preset(spec, path))
        load_into(model, tensors, str(path))
        return cls(model, device, trained=True, precision=precision, metadata=metadata, source=str(path),
                   backend=backend, compile=compile)

    def predict(self, left: np.ndarray, right: np.ndarray, max_disparity: float | None = None,
                scale: float | str = 1.0, propagation: bool = False, plane_fit: bool = False,
                sgbm_fusion: bool = False) -> StereoOutput:
        """Disparity of a rectified pair (see StereoOutput). ``scale`` < 1 runs the network at
        a lower resolution, > 1 at a higher one; "auto" picks ``range_fill_scale`` of
        ``max_disparity`` (input pixels), which otherwise only overrides the preset's range;
        ``sgbm_fusion`` takes SGBM's disparity where the learned selector prefers it
        (``fusion.py``; SGBM searching ``max_disparity``, else the preset's range, and on a CUDA
        device matching on the CPU while the network runs), then
        ``propagation`` applies the census propagation at depth edges (``propagation.py``),
        then ``plane_fit`` the plane fitting in textureless segments (``plane_fit.py``), to the
        final disparity, at the input's resolution."""
        start = time.perf_counter()
        if max_disparity is not None and not max_disparity > 0:
            raise ValueError(f"max_disparity must be positive, got {max_disparity}")
        if scale == "auto":
            scale = range_fill_scale(max_disparity, float(self.preset.max_disparity))
        if isinstance(scale, str) or not 0.0 < scale <= 2.0:
            raise ValueError(f"scale must be 'auto' or in (0, 2], got {scale!r}")
        check_pair(left, right, 1)
        h, w = left.shape[:2]
        net_h, net_w = round(h * scale), round(w * scale)
        if min(net_h, net_w) < self.min_size:
            raise ValueError(f"image {w}x{h} at scale {scale} is {net_w}x{net_h}, smaller than the "
                             f"network's minimum {self.min_size}x{self.min_size}")
        timer = SectionTimer(self.device)
        sgbm_range = max_disparity or float(self.preset.max_disparity)
        if sgbm_fusion and self._sgbm_fusion is None:
            self._sgbm_fusion = SGBMFusion()
        # on a GPU SGBM matches on the CPU meanwhile; on the CPU it would contend for the network's cores
        sgbm = self._sgbm_fusion.match(left, right, sgbm_range) if sgbm_fusion and self.device.type == "cuda" else None
        with torch.inference_mode():
            with timer("preprocess"):
                pair = torch.cat([to_tensor(left, self.device), to_tensor(right, self.device)], dim=0)
                if (net_h, net_w) != (h, w):
                    pair = F.interpolate(pair, size=(net_h, net_w), mode="bilinear", align_corners=False,
                                         antialias=scale < 1.0)
                pair = pad_to_multiple(pair, self.preset.input_multiple)
            net_max = None if max_disparity is None else self.model.check_max_disparity(max_disparity * scale)
            conf, fulls = self.backend(pair[:1], pair[1:], net_max, timer)
            with timer("postprocess"):
                maps = torch.cat([conf, *fulls], dim=1).float()
                maps = crop_to(maps, (net_h, net_w))
                if (net_h, net_w) != (h, w):
                    maps = F.interpolate(maps, size=(h, w), mode="bilinear", align_corners=False)
                    maps[:, 1:] /= scale
                maps = maps[0].cpu().numpy()
        stages = [np.where(np.isfinite(s), s, np.nan).astype(np.float32) for s in maps[1:]]
        disparity = stages[-1]
        confidence = np.clip(np.nan_to_num(maps[0]), 0.0, 1.0)
        if sgbm_fusion:
            with timer("sgbm_fusion"):
                finite = np.isfinite(disparity)
                matched = (sgbm if sgbm is not None else self._sgbm_fusion.match(left, right, sgbm_range)).result()
                fused = self._sgbm_fusion(matched, np.where(finite, disparity, 0.0), confidence, left, right)[0]
                disparity = np.where(finite, fused, np.nan).astype(np.float32)
        if propagation:
            with timer("propagation"):
                finite = np.isfinite(disparity)
                propagated = propagate(np.where(finite, disparity, 0.0), left, right)[0]
                disparity = np.where(finite, propagated, np.nan).astype(np.float32)
        if plane_fit:
            with timer("plane_fit"):
                disparity = fit_planes(disparity, left)[0]
        timings = dict(timer.ms)
        timings["total"] = 1000.0 * (time.perf_counter() - start)
        return StereoOutput(disparity=disparity, confidence=confidence,
                            stages=stages, timings_ms=timings)


class Configured:
    """An estimator whose ``predict`` uses fixed options (the network's ``scale``, census
    ``propagation``, ``plane_fit``, ``sgbm_fusion``): one method in ``casstereo bench`` and
    ``casstereo eval``."""

    def __init__(self, estimator: StereoEstimator, scale: float | str, propagation: bool,
                 plane_fit: bool = False, sgbm_fusion: bool = False) -> None:
        self.estimator, self.scale, self.propagation, self.plane_fit = estimator, scale, propagation, plane_fit
        self.sgbm_fusion = sgbm_fusion
        self.trained = estimator.trained

    def predict(self, left: np.ndarray, right: np.ndarray, max_disparity: float | None = None) -> StereoOutput:
        return self.estimator.predict(left, right, max_disparity, scale=self.scale, propagation=self.propagation,
                                      plane_fit=self.plane_fit, sgbm_fusion=self.sgbm_fusion)

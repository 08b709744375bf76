"""Post-training int8 quantisation of the exported network for OpenVINO (``casstereo quantize``).

Only the convolutions of the cost-volume regularisations and of the upsamplers' masks are
quantised (NNCF: per-channel int8 weights, per-tensor activations calibrated on procedural
pairs). The features stay in floating point (bf16 where the CPU has it, else fp32: see
``backends.openvino_config``), because the correlations compare them (quantised, they cost
0.6 point of bad-2 on the tuning pairs), and so do the cost volumes, the warping, the
regressions and the upsampling arithmetic, where 8 bits would move disparities by pixels. The
result is an OpenVINO IR (``NAME.int8.xml`` and ``.bin`` beside the weights) that carries
the SHA-256 of the weights it was made from, so a stale graph is refused, not run.
"""
from __future__ import annotations

import hashlib
import logging
import os
import re
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from .cascade import CascadeStereo
from .export import export_onnx
from .progress import progress

if TYPE_CHECKING:
    import openvino

# Calibration wants pairs like the training ones (augmented), not the tuning or held-out sets.
CALIBRATION_SEED_BASE = 1_000_000_000
CALIBRATION_SIZE = (480, 640)  # H x W: the speed bar's frame
QUANTISED_TYPE = "Convolution"
QUANTISED_BLOCKS = re.compile(r"/(regularization|upsampler)/")  # in the exported graph's node names
_DIGEST_KEY = ["casstereo", "weights_sha256"]


def int8_graph_path(weights: Path) -> Path:
    """Where the int8 graph of ``weights`` (``NAME.safetensors``) lives: ``NAME.int8.xml``."""
    return weights.with_suffix(".int8.xml")


def weights_digest(weights: Path) -> str:
    """SHA-256 (hex) of the weights file's bytes."""
    return hashlib.sha256(weights.read_bytes()).hexdigest()


def calibration_feeds(model: CascadeStereo, count: int, size: tuple[int, int] = CALIBRATION_SIZE
                      ) -> list[dict[str, np.ndarray]]:
    """``count`` graph inputs from augmented procedural pairs of ``size`` (H x W, padded to the
    preset's multiple): left, right 1 x 3 x H x W float32 in [0, 1]; max_disparity the
    preset's range."""
    from .data import render_pair
    from .estimator import pad_to_multiple, to_tensor

    preset = model.preset
    feeds = []
    seeds = range(CALIBRATION_SEED_BASE, CALIBRATION_SEED_BASE + count)
    for seed in progress(seeds, desc="calibration pairs", unit="pair"):
        sample = render_pair(seed, *size, float(preset.max_disparity))
        pair = pad_to_multiple(torch.cat([to_tensor(sample.left, torch.device("cpu")),
                                          to_tensor(sample.right, torch.device("cpu"))]), preset.input_multiple)
        feeds.append({"left": pair[:1].numpy(), "right": pair[1:].numpy(),
                      "max_disparity": np.array(preset.max_disparity, dtype=np.float32)})
    return feeds


def quantize(model: CascadeStereo, weights: Path, out: Path, pairs: int = 24) -> Path:
    """Quantise ``model`` (loaded from ``weights``) on ``pairs`` calibration pairs and write its
    OpenVINO IR to ``out`` (``.xml``, with its ``.bin``; complete or not there)."""
    import nncf
    import openvino

    if out.suffix != ".xml":
        raise ValueError(f"int8 graph path must end in .xml, got {out}")
    if pairs < 1:
        raise ValueError(f"calibration needs at least one pair, got {pairs}")
    nncf.set_log_level(logging.WARNING)  # not a line per operation it leaves alone
    feeds = calibration_feeds(model, pairs)
    with tempfile.TemporaryDirectory(prefix="casstereo-") as folder:
        graph = openvino.Core().read_model(str(export_onnx(model, Path(folder) / "model.onnx")))
    ops = graph.get_ordered_ops()
    types = sorted({op.get_type_name() for op in ops} - {QUANTISED_TYPE})
    names = [op.get_friendly_name() for op in ops
             if op.get_type_name() == QUANTISED_TYPE and not QUANTISED_BLOCKS.search(op.get_friendly_name())]
    quantised = nncf.quantize(graph, nncf.Dataset(feeds), subset_size=pairs,
                              ignored_scope=nncf.IgnoredScope(names=names, types=types, validate=False))
    quantised.set_rt_info(weights_digest(weights), _DIGEST_KEY)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.{os.getpid()}.tmp.xml")
    try:
        openvino.save_model(quantised, str(tmp), compress_to_fp16=False)
        out.unlink(missing_ok=True)  # never an old .xml beside a new .bin: the .xml goes in last
        os.replace(tmp.with_suffix(".bin"), out.with_suffix(".bin"))
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
        tmp.with_suffix(".bin").unlink(missing_ok=True)
    return out


def read_int8_graph(weights: Path) -> openvino.Model:
    """The int8 graph of ``weights``; ValueError naming the file when it is missing or was
    made from other weights."""
    import openvino

    path = int8_graph_path(weights)
    fix = f"make it with `casstereo quantize --weights {weights}`"
    if not path.is_file() or not path.with_suffix(".bin").is_file():
        raise ValueError(f"no int8 graph for {weights}: {path} (and its .bin) missing; {fix}")
    graph = openvino.Core().read_model(str(path))
    stored = graph.get_rt_info(_DIGEST_KEY).astype(str) if graph.has_rt_info(_DIGEST_KEY) else None
    if stored != weights_digest(weights):
        raise ValueError(f"{path} was quantised from other weights than {weights}; {fix}")
    return graph

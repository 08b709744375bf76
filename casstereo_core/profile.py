"""`casstereo profile`: where a preset's network spends its FLOPs and time, block by block.

Blocks: the feature pyramid, then per stage the cost volume (warping and correlation, with
hypotheses and regression), the regularisation and the convex upsampler; "other" is the
rest (confidence, glue, and OpenVINO nodes whose names lost their module path). GFLOP come
from PyTorch's FLOP counter: 2 per multiply-add of convolutions and matrix products, so
warping, correlation and soft-argmin count as none. Torch times come from forward hooks,
OpenVINO's from its per-node performance counters on the exported graph; both are medians
over the repeats. The network has the preset's shipped weights where there are some
(speed does not depend on them).
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .cascade import CascadeStereo, build_model
from .imageio import write_bytes_atomic
from .presets import load_preset
from .weights import load_into, read_weights, shipped_weights

BACKENDS = ("torch", "openvino", "openvino-bf16", "openvino-int8")


def _count_mkldnn_convolutions() -> None:
    """Teach the FLOP counter the oneDNN convolution that regularization.Conv3d calls."""
    from torch.utils.flop_counter import conv_flop_count, flop_registry, register_flop_formula

    op = torch.ops.aten.mkldnn_convolution
    if op in flop_registry or op.default in flop_registry:
        return

    @register_flop_formula(op)
    def _flops(x_shape: Any, w_shape: Any, *_args: Any, out_shape: Any = None, **_kwargs: Any) -> int:
        return conv_flop_count(x_shape, w_shape, out_shape)


def blocks(stages: int) -> list[str]:
    """Block names in network order."""
    names = ["features"]
    for k in range(1, stages + 1):
        names += [f"stage{k} volume", f"stage{k} regularization", f"stage{k} upsampler"]
    return names + ["other"]


def _split(stage_total: float, regularization: float, upsampler: float, k: int) -> dict[str, float]:
    """A stage's figure split into its blocks; the volume is what the other two leave."""
    return {f"stage{k} volume": stage_total - regularization - upsampler,
            f"stage{k} regularization": regularization, f"stage{k} upsampler": upsampler}


def flops(model: CascadeStereo, left: torch.Tensor, right: torch.Tensor) -> dict[str, float]:
    """GFLOP per block of one forward pass; left, right: 1 x 3 x H x W in [0, 1]."""
    from torch.utils.flop_counter import FlopCounterMode

    _count_mkldnn_convolutions()
    with torch.inference_mode(), FlopCounterMode(display=False, depth=4) as counter:
        model(left, right)
    counts = counter.get_flop_counts()

    def giga(path: str) -> float:
        return sum(counts.get(f"{type(model).__name__}.{path}", {}).values()) / 1e9

    out = {"features": giga("features")}
    for k in range(1, len(model.stages) + 1):
        out.update(_split(giga(f"stages.{k - 1}"), giga(f"stages.{k - 1}.regularization"),
                          giga(f"stages.{k - 1}.upsampler"), k))
    out["other"] = counter.get_total_flops() / 1e9 - sum(out.values())
    return out


def openvino_block(node_name: str) -> str:
    """The block of an OpenVINO node, from the module path in its name
    (``.../model/stages.0/regularization/...`` -> stage1 regularization)."""
    at = node_name.find("/model/")
    if at < 0:
        return "other"
    parts = node_name[at + len("/model/"):].split("/")
    if parts[0] == "features":
        return "features"
    if parts[0].startswith("stages.") and len(parts) > 1:
        k = int(parts[0].split(".")[1]) + 1
        return f"stage{k} {parts[1]}" if parts[1] in ("regularization", "upsampler") else f"stage{k} volume"
    return "other"


def torch_times(model: CascadeStereo, left: torch.Tensor, right: torch.Tensor, repeats: int) -> dict[str, float]:
    """Median milliseconds per block over ``repeats`` forward passes (after one warm-up);
    left, right: 1 x 3 x H x W in [0, 1]."""
    spent: dict[str, float] = defaultdict(float)
    starts: dict[int, float] = {}
    hooks = []
    watched = {"features": model.features}
    for k, stage in enumerate(model.stages, start=1):
        watched.update({f"stage{k}": stage, f"stage{k} regularization": stage.regularization,
                        f"stage{k} upsampler": stage.upsampler})
    for name, module in watched.items():
        def before(mod: Any, _inputs: Any, key: int = id(module)) -> None:
            starts[key] = time.perf_counter()

        def after(mod: Any, _inputs: Any, _output: Any, key: int = id(module), name: str = name) -> None:
            spent[name] += 1e3 * (time.perf_counter() - starts[key])
        hooks += [module.register_forward_pre_hook(before), module.register_forward_hook(after)]
    runs: list[dict[str, float]] = []
    try:
        with torch.inference_mode():
            for i in range(repeats + 1):
                spent.clear()
                start = time.perf_counter()
                model(left, right)
                spent["total"] = 1e3 * (time.perf_counter() - start)
                if i:
                    runs.append(dict(spent))
    finally:
        for hook in hooks:
            hook.remove()
    med = {key: statistics.median(r[key] for r in runs) for key in runs[0]}
    out = {"features": med["features"]}
    for k in range(1, len(model.stages) + 1):
        out.update(_split(med[f"stage{k}"], med[f"stage{k} regularization"], med[f"stage{k} upsampler"], k))
    out["other"] = med["total"] - sum(out.values())
    return out


def openvino_times(model: CascadeStereo, left: torch.Tensor, right: torch.Tensor, repeats: int,
                   threads: int, precision: str = "fp32", weights: Path | None = None) -> dict[str, float]:
    """Milliseconds per block from OpenVINO's performance counters (median over repeats),
    inference in ``precision`` (fp32, bf16, or int8: the int8 graph of ``weights``), the graph
    the openvino backend runs."""
    from .backends import OpenVinoBackend, compile_openvino

    backend = OpenVinoBackend(model, threads, precision, weights)
    compiled = compile_openvino(backend.model, tuple(left.shape[-2:]), {**backend.config, "PERF_COUNT": True})
    request = compiled.create_infer_request()
    feeds = {"left": left.numpy(), "right": right.numpy(),
             "max_disparity": np.array(model.preset.max_disparity, dtype=np.float32)}
    runs: list[dict[str, float]] = []
    for i in range(repeats + 1):
        request.infer(feeds)
        if not i:
            continue
        spent: dict[str, float] = defaultdict(float)
        for node in request.profiling_info:
            spent[openvino_block(node.node_name)] += node.real_time.total_seconds() * 1e3
        runs.append(dict(spent))
    return {key: statistics.median(r.get(key, 0.0) for r in runs) for key in blocks(len(model.stages))}


def to_markdown(preset: str, size: tuple[int, int], stages: int, gflop: dict[str, float],
                times: dict[str, dict[str, float]]) -> str:
    """The profile table; a final row with totals and the achieved GFLOP/s per backend."""
    names = list(times)
    lines = [f"Network of `{preset}` at {size[0]}x{size[1]} (one forward pass, batch 1)", "",
             "| block | GFLOP | " + " | ".join(f"{n} ms" for n in names) + " |",
             "|---|---:|" + "---:|" * len(names)]
    for block in blocks(stages):
        lines.append(f"| {block} | {max(0.0, gflop.get(block, 0.0)):.2f} | "
                     + " | ".join(f"{times[n].get(block, 0.0):.1f}" for n in names) + " |")
    total = sum(gflop.values())
    totals = [sum(times[n].values()) for n in names]
    lines.append(f"| **total** | **{total:.2f}** | " + " | ".join(f"**{t:.1f}**" for t in totals) + " |")
    lines.append("| GFLOP/s | | " + " | ".join(f"{total / t * 1e3:.0f}" for t in totals) + " |")
    return "\n".join(lines) + "\n"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="light_cas")
    parser.add_argument("--size", default="640x480", help="WxH, rounded up to the preset's input multiple")
    parser.add_argument("--backends", default=",".join(BACKENDS), help="comma-separated: " + ", ".join(BACKENDS))
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=0, help="threads (0: torch's default)")
    parser.add_argument("--out", type=Path, default=Path("out/profile"))


def run(args: argparse.Namespace) -> int:
    """Profile the preset at the size on each backend; print and write the table."""
    from .allocator import keep_freed_memory
    from .bench import parse_size, sample_pair
    from .estimator import to_tensor

    width, height = parse_size(args.size)
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    unknown = [b for b in backends if b not in BACKENDS]
    if unknown or not backends:
        raise ValueError(f"unknown backend {(unknown or [''])[0]!r}; use {', '.join(BACKENDS)}")
    if args.threads:
        torch.set_num_threads(args.threads)
    keep_freed_memory()
    preset = load_preset(args.preset)
    model = build_model(preset).eval()
    path = shipped_weights(preset.name)
    if path.is_file():
        load_into(model, read_weights(path)[0], str(path))
    m = preset.input_multiple
    h, w = -(-height // m) * m, -(-width // m) * m
    pair = sample_pair(w, h)
    left, right = (to_tensor(view, torch.device("cpu")) for view in pair)
    gflop = flops(model, left, right)
    times: dict[str, dict[str, float]] = {}
    for backend in backends:
        if backend == "torch":
            times[backend] = torch_times(model, left, right, args.repeats)
        else:
            times[backend] = openvino_times(model, left, right, args.repeats, torch.get_num_threads(),
                                            backend.partition("-")[2] or "fp32", path if path.is_file() else None)
    table = to_markdown(preset.name, (w, h), len(preset.stages), gflop, times)
    args.out.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(args.out / "profile.md", table.encode())
    report = {"preset": preset.name, "size": [w, h], "threads": torch.get_num_threads(), "gflop": gflop,
              "ms": times}
    write_bytes_atomic(args.out / "profile.json", (json.dumps(report, indent=2) + "\n").encode())
    print(table)
    print(f"wrote {args.out / 'profile.md'} and profile.json")
    return 0

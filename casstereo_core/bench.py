"""`casstereo bench`: peak memory and latency of the presets and SGBM against resolution.

Each (method, size) runs in a fresh subprocess, so CPU peak RSS is that configuration's
own; CUDA reports max allocated memory. Latency: warm-up runs, then the median and p95 of
repeated runs of ``predict`` (pre-processing, network, post-processing), per section. Latency
ratios come from frame-by-frame alternation in one process, which cancels the machine's drift
out of them: the default preset's variants at 640x480 alternate with SGBM, and a cascade with
its single volume (once the cascade's memory is measured), when both are benchmarked.
A method is ``sgbm`` or ``PRESET[:VARIANT][@SCALE]``, VARIANT a backend (torch, onnxruntime,
openvino), ``compile`` (torch.compile), ``openvino-bf16`` (OpenVINO in bf16) or ``openvino-int8``
(the int8 graph of ``casstereo quantize``), SCALE the
network's input scale (``predict``'s ``scale``, outputs stay full size); trained presets (shipped weights) also get their
EPE on held-out synthetic pairs. Writes bench.md, bench.json and bench.png (memory and time
against resolution) and prints the table with the cascade / single-volume and
default / SGBM ratios.
"""
from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .backends import BACKENDS
from .imageio import write_bytes_atomic, write_png
from .memory import baseline_mb, peak_resident_mb
from .plots import line_chart
from .progress import progress
from .stop_signals import signals_deferred

DEFAULT_SIZES = "640x480,960x512,1280x720,1920x1080"
DEFAULT_METHODS = "gwcnet_cas,gwcnet,psmnet_cas,psmnet,light_cas,light_cas:onnxruntime,light_cas:openvino,sgbm"
PAIRS = {"gwcnet_cas": "gwcnet", "psmnet_cas": "psmnet"}
DEFAULT_PRESET = "light_cas"
SGBM_DISPARITIES = 128
VARIANT_BACKENDS = {**{name: name for name in BACKENDS}, "compile": "torch",
                    "openvino-bf16": "openvino", "openvino-int8": "openvino"}  # variant -> backend
VARIANTS = tuple(VARIANT_BACKENDS)
POST_PROCESSING = ("sgbm_fusion", "propagation", "plane_fit")  # the +options of a method
ACCURACY_SIZE = (256, 512)
MIN_RISE_MB = 16.0  # a smaller memory rise (SGBM's) makes no meaningful denominator
SGBM_BAR_SIZE = (640, 480)  # where the default preset is compared with SGBM


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"size must look like 640x480, got {text!r}") from None
    return w, h


def sample_pair(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    from .data import render_pair
    sample = render_pair(7, height, width, min(192.0, 0.3 * width), augment=False)
    return sample.left, sample.right


def make_runner(method: str, device: str, precision: str) -> Any:
    """SGBM, or the preset's estimator (shipped weights when there are any, else random ones)
    with the method's backend variant, scale, SGBM fusion, census propagation and plane fitting
    (``preset[:variant][@scale][+sgbm_fusion][+propagation][+plane_fit]``). ValueError names a bad method."""
    if method == "sgbm":
        from .sgbm import SGBM
        return SGBM(num_disparities=SGBM_DISPARITIES)
    from .estimator import Configured, StereoEstimator
    from .weights import shipped_weights
    configured, *extras = method.split("+")
    for extra in extras:
        if extra not in POST_PROCESSING:
            raise ValueError(f"unknown option +{extra} in {method!r}; use +{' or +'.join(POST_PROCESSING)}")
    name, _, scale_text = configured.partition("@")
    try:
        scale = float(scale_text or 1.0)
    except ValueError:
        raise ValueError(f"bad scale {scale_text!r} in {method!r}; use e.g. light_cas@0.5") from None
    preset, _, variant = name.partition(":")
    variant = variant or "torch"
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r} in {method!r}; use one of {', '.join(VARIANTS)}")
    options = {"device": device, "compile": variant == "compile",
               "precision": variant.partition("-")[2] if variant.startswith("openvino-") else precision,
               "backend": VARIANT_BACKENDS[variant]}
    if shipped_weights(preset).is_file():
        estimator = StereoEstimator.from_pretrained(preset=preset, **options)
    else:
        estimator = StereoEstimator.from_preset(preset, **options)
    if scale == 1.0 and not extras:
        return estimator
    return Configured(estimator, scale, "propagation" in extras, "plane_fit" in extras, "sgbm_fusion" in extras)


def measure(method: str, width: int, height: int, device: str, precision: str, warmup: int,
            repeats: int, beside: str | None = None) -> dict[str, Any]:
    """One configuration in this process: timings (median, p95 per section) and memory
    (peak RSS, and its rise above the RSS once model and images are loaded; CUDA: max allocated).
    ``beside``: a method timed on the same frame after each run of this one, whose median
    total and this method's in the same alternation go into ``beside`` (a ratio that the
    machine's drift cancels out of). SGBM runs beside the measured runs (its buffers count
    as loaded); a network runs in extra alternating runs after the memory is read."""
    import torch
    left, right = sample_pair(width, height)
    runner = make_runner(method, device, precision)
    sgbm = make_runner("sgbm", device, precision) if beside == "sgbm" else None
    if sgbm is not None:
        sgbm.predict(left, right)
    cuda = device.startswith("cuda")
    peak_loading = peak_resident_mb()
    # The runs' own peak above the RSS in use once loaded. Loading can leave a larger transient
    # peak and freed heap pages that stay resident (the exported backends' ONNX export); the
    # first would hide the runs' peak, the second part of their rise.
    rss_loaded = baseline_mb()
    for _ in range(warmup):
        runner.predict(left, right)
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    samples: dict[str, list[float]] = {}
    sgbm_totals: list[float] = []
    for _ in range(repeats):
        for key, value in runner.predict(left, right).timings_ms.items():
            samples.setdefault(key, []).append(value)
        if sgbm is not None:
            sgbm_totals.append(sgbm.predict(left, right).timings_ms["total"])
    result = {"method": method, "width": width, "height": height, "device": device,
              "timings_ms": {k: {"median": float(np.median(v)), "p95": float(np.percentile(v, 95))}
                             for k, v in samples.items()}}
    if cuda:
        result["peak_mb"] = result["inference_mb"] = torch.cuda.max_memory_allocated() / 2 ** 20
    else:
        peak_runs = peak_resident_mb()
        result["peak_mb"] = max(peak_loading, peak_runs)
        result["inference_mb"] = peak_runs - rss_loaded
    if sgbm is not None:
        result["beside"] = {"method": "sgbm", "ms": float(np.median(sgbm_totals)),
                            "own_ms": result["timings_ms"]["total"]["median"]}
    elif beside is not None:
        result["beside"] = alternate(runner, make_runner(beside, device, precision), beside, left, right,
                                     max(repeats, 1))
    return result


def alternate(runner: Any, other: Any, name: str, left: np.ndarray, right: np.ndarray,
              repeats: int) -> dict[str, Any]:
    """Median totals of ``other`` (after one warm-up run) and ``runner`` over ``repeats`` frames
    on which they run in turn."""
    other.predict(left, right)
    own, theirs = [], []
    for _ in range(repeats):
        own.append(runner.predict(left, right).timings_ms["total"])
        theirs.append(other.predict(left, right).timings_ms["total"])
    return {"method": name, "ms": float(np.median(theirs)), "own_ms": float(np.median(own))}


def accuracy(method: str, device: str, precision: str, pairs: int) -> dict[str, Any] | None:
    """EPE and bad-2 (%) on ``pairs`` held-out synthetic pairs, or None for an untrained preset."""
    from .data import heldout_set
    runner = make_runner(method, device, precision)
    if not getattr(runner, "trained", True):
        return None
    err_sum, bad, count = 0.0, 0, 0
    for sample in heldout_set(pairs, *ACCURACY_SIZE):
        pred = runner.predict(sample.left, sample.right).disparity
        mask = np.isfinite(sample.disparity) & (sample.disparity > 0)
        err = np.abs(np.nan_to_num(pred, nan=0.0) - sample.disparity)[mask]
        err_sum, bad, count = err_sum + float(err.sum()), bad + int((err > 2).sum()), count + int(mask.sum())
    return {"epe": err_sum / max(count, 1), "bad2": 100.0 * bad / max(count, 1), "pairs": pairs}


def beside(method: str, size: tuple[int, int], methods: list[str]) -> str | None:
    """The method whose latency this one is taken against in its own process, when both are
    benchmarked: SGBM for the default preset's variants at SGBM_BAR_SIZE, the single volume
    for a cascade (PAIRS)."""
    if "sgbm" in methods and method_preset(method) == DEFAULT_PRESET and size == SGBM_BAR_SIZE:
        return "sgbm"
    return PAIRS.get(method) if PAIRS.get(method) in methods else None


def method_preset(method: str) -> str:
    """The preset of a benchmark method (``preset[:variant][@scale][+sgbm_fusion][+propagation][+plane_fit]``)."""
    return re.split(r"[:@+]", method, maxsplit=1)[0]


def _run_one(kind: str, method: str, size: tuple[int, int], args: argparse.Namespace,
             beside_method: str | None = None) -> dict[str, Any]:
    """``kind`` (measure | accuracy) of one method in a fresh subprocess (``beside_method``
    alternates with it, see ``measure``); errors become an "error" entry."""
    command = [sys.executable, "-m", "casstereo_core.bench", f"--{kind}", method, f"{size[0]}x{size[1]}",
               "--device", args.device, "--precision", args.precision, "--warmup", str(args.warmup),
               "--repeats", str(args.repeats), "--accuracy-pairs", str(args.accuracy_pairs)]
    if args.threads:
        command += ["--threads", str(args.threads)]
    if beside_method:
        command += ["--beside", beside_method]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        reason = (done.stderr.strip().splitlines() or ["no output"])[-1]
        return {"method": method, "width": size[0], "height": size[1], "error": reason}
    return json.loads(done.stdout.strip().splitlines()[-1])


def _ratio_rows(results: list[dict[str, Any]]) -> list[str]:
    """Cascade / single volume at each size, and each default-preset variant / SGBM at 640x480."""
    index = {(r["method"], r["width"], r["height"]): r for r in results if "error" not in r}
    pairs = [(cascade, single, w, h) for cascade, single in PAIRS.items()
             for (m, w, h) in sorted(index) if m == cascade and (single, w, h) in index]
    pairs += [(m, "sgbm", w, h) for (m, w, h) in sorted(index)
              if method_preset(m) == DEFAULT_PRESET and (w, h) == SGBM_BAR_SIZE
              and ("sgbm", w, h) in index]
    rows = []
    for a, b, w, h in pairs:
        r, s = index[(a, w, h)], index[(b, w, h)]
        rise = (f"{r['inference_mb'] / s['inference_mb']:.2f}" if s["inference_mb"] >= MIN_RISE_MB else "-")
        paired = r.get("beside", {})
        latency = (paired["own_ms"] / paired["ms"] if paired.get("method") == b
                   else r["timings_ms"]["total"]["median"] / s["timings_ms"]["total"]["median"])
        rows.append(f"| {a} / {b} | {w}x{h} | {rise} | {r['peak_mb'] / s['peak_mb']:.2f} | {latency:.2f} |")
    return rows


def to_markdown(results: list[dict[str, Any]], accuracies: dict[str, dict[str, Any] | None],
                hardware: str) -> str:
    """The timing table, the ratio table and the held-out accuracy of trained methods."""
    lines = [f"Hardware: {hardware}", "",
             "| method | size | peak RSS (MB) | inference (MB) | median (ms) | p95 (ms) | per section, median (ms) |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in results:
        size = f"{r['width']}x{r['height']}"
        if "error" in r:
            lines.append(f"| {r['method']} | {size} | - | - | - | - | failed: {r['error']} |")
            continue
        t = r["timings_ms"]
        sections = ", ".join(f"{k} {v['median']:.0f}" for k, v in t.items() if k != "total")
        lines.append(f"| {r['method']} | {size} | {r['peak_mb']:.0f} | {r['inference_mb']:.0f} | "
                     f"{t['total']['median']:.0f} | {t['total']['p95']:.0f} | {sections} |")
    ratios = _ratio_rows(results)
    if ratios:
        lines += ["", "| ratio | size | inference memory | peak RSS | latency |", "| --- | --- | --- | --- | --- |",
                  *ratios]
        paired = [r["beside"] for r in results if "beside" in r]
        with_sgbm = [p for p in paired if p["method"] == "sgbm"]
        with_single = [p for p in paired if p["method"] != "sgbm"]
        if with_sgbm:
            lines += ["", "Latency / SGBM: SGBM timed on the same frame after each run, in the method's process "
                          "(median " + ", ".join(f"{p['ms']:.0f}" for p in with_sgbm) + " ms beside each method)."]
        if with_single:
            lines += ["", "Latency of a cascade / its single volume: the two alternate frame by frame in the "
                          "cascade's process once its memory is read (medians "
                      + ", ".join(f"{p['own_ms']:.0f} / {p['ms']:.0f}" for p in with_single) + " ms)."]
    scored = {m: a for m, a in accuracies.items() if a}
    if scored:
        pairs = next(iter(scored.values())).get("pairs", "?")
        lines += ["", f"Held-out synthetic accuracy ({pairs} pairs, {ACCURACY_SIZE[1]}x{ACCURACY_SIZE[0]}; "
                      "untrained presets are not scored):", "",
                  "| method | EPE (px) | bad-2 (%) |", "| --- | --- | --- |"]
        lines += [f"| {m} | {a['epe']:.2f} | {a['bad2']:.1f} |" for m, a in scored.items()]
    return "\n".join(lines) + "\n"


def plot(results: list[dict[str, Any]], path: Path) -> None:
    """Two panels (peak memory, median latency) against megapixels, one line per method."""
    ok = [r for r in results if "error" not in r]
    methods = sorted({r["method"] for r in ok})
    panels = []
    for label, value in (("peak memory (MB)", lambda r: r["peak_mb"]),
                         ("median latency (ms)", lambda r: r["timings_ms"]["total"]["median"])):
        series = {m: [(r["width"] * r["height"] / 1e6, value(r)) for r in ok if r["method"] == m] for m in methods}
        panels.append(line_chart(label, series, "MP"))
    write_png(path, np.hstack(panels))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sizes", default=DEFAULT_SIZES, help="comma-separated WxH")
    parser.add_argument("--methods", default=DEFAULT_METHODS,
                        help="comma-separated: sgbm and/or "
                             "PRESET[:VARIANT][@SCALE][+sgbm_fusion][+propagation][+plane_fit], "
                             "VARIANT one of " + ", ".join(VARIANTS) + ", SCALE the network's input scale, "
                             "+sgbm_fusion with the learned SGBM fusion, "
                             "+propagation with the census propagation at depth edges, +plane_fit with the "
                             "plane fitting in textureless segments")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--precision", default="fp32", choices=["fp32", "fp16", "bf16"])
    parser.add_argument("--threads", type=int, default=0, help="torch and OpenCV threads (0: their defaults)")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--accuracy-pairs", type=int, default=8,
                        help="held-out synthetic pairs scored per trained method (0: none)")
    parser.add_argument("--out", type=Path, default=Path("out/bench"))


def run(args: argparse.Namespace) -> int:
    import torch

    from .train import hardware
    sizes = [parse_size(s) for s in args.sizes.split(",")]
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    scored = methods if args.accuracy_pairs > 0 else []
    results: list[dict[str, Any]] = []
    accuracies: dict[str, dict[str, Any] | None] = {}
    bar = progress(total=len(sizes) * len(methods) + len(scored), desc="bench", unit="config")
    for size in sizes:
        for method in methods:
            bar.set_postfix_str(f"{method} {size[0]}x{size[1]}")
            results.append(_run_one("measure", method, size, args, beside(method, size, methods)))
            bar.update(1)
    for method in scored:
        bar.set_postfix_str(f"{method} accuracy")
        accuracies[method] = _run_one("accuracy", method, ACCURACY_SIZE[::-1], args).get("accuracy")
        bar.update(1)
    bar.close()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.threads:
        torch.set_num_threads(args.threads)
    table = to_markdown(results, accuracies, hardware(torch.device(args.device)))
    report = {"hardware": hardware(torch.device(args.device)), "results": results, "accuracy": accuracies}
    with signals_deferred():  # a Ctrl-C here waits, so all three files or none are new
        write_bytes_atomic(args.out / "bench.md", table.encode())
        write_bytes_atomic(args.out / "bench.json", (json.dumps(report, indent=2) + "\n").encode())
        plot(results, args.out / "bench.png")
    print(table)
    print(f"wrote {args.out / 'bench.md'}, bench.json, bench.png")
    return 0


def _one(argv: list[str]) -> int:
    """The subprocess side: one measurement or accuracy run, printed as one JSON line."""
    parser = argparse.ArgumentParser()
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--measure", nargs=2, metavar=("METHOD", "WxH"))
    group.add_argument("--accuracy", nargs=2, metavar=("METHOD", "WxH"))
    parser.add_argument("--beside")
    add_arguments(parser)
    args = parser.parse_args(argv)
    if args.threads:
        import torch
        torch.set_num_threads(args.threads)
        cv2.setNumThreads(args.threads)
    start = time.perf_counter()
    if args.measure:
        width, height = parse_size(args.measure[1])
        result = measure(args.measure[0], width, height, args.device, args.precision, args.warmup, args.repeats,
                         args.beside)
    else:
        result = {"method": args.accuracy[0],
                  "accuracy": accuracy(args.accuracy[0], args.device, args.precision, args.accuracy_pairs)}
    result["wall_s"] = time.perf_counter() - start
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(_one(sys.argv[1:]))

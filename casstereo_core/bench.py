"""`casstereo bench`: peak memory and latency of the presets and SGBM against resolution.

Each (method, size) runs in a fresh subprocess, so CPU peak RSS is that configuration's
own; CUDA reports max allocated memory. Latency: warm-up runs, then the median and p95 of
repeated runs, per stage. Writes bench.md, bench.json and bench.png (memory and time
against resolution) and prints the table with the cascade / single-volume ratios.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .imageio import write_bytes_atomic, write_png
from .progress import progress

DEFAULT_SIZES = "640x480,960x512,1280x720,1920x1080"
DEFAULT_METHODS = "gwcnet_cas,gwcnet,psmnet_cas,psmnet,light_cas,sgbm"
PAIRS = {"gwcnet_cas": "gwcnet", "psmnet_cas": "psmnet"}
SGBM_DISPARITIES = 128


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"size must look like 640x480, got {text!r}") from None
    return w, h


def _pair(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    from .data import render_pair
    sample = render_pair(7, height, width, min(192.0, 0.3 * width), augment=False)
    return sample.left, sample.right


def measure(method: str, width: int, height: int, device: str, precision: str, warmup: int,
            repeats: int) -> dict[str, Any]:
    """One configuration in this process: timings (median, p95 per section) and peak memory."""
    import torch
    left, right = _pair(width, height)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    if method == "sgbm":
        from .sgbm import SGBM
        runner: Any = SGBM(num_disparities=SGBM_DISPARITIES)
        run = lambda: runner.predict(left, right).timings_ms  # noqa: E731
    else:
        from .estimator import StereoEstimator
        runner = StereoEstimator.from_preset(method, device=device, precision=precision)
        run = lambda: runner.predict(left, right).timings_ms  # noqa: E731
    cuda = device.startswith("cuda")
    for _ in range(warmup):
        run()
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    samples: dict[str, list[float]] = {}
    for _ in range(repeats):
        for key, value in run().items():
            samples.setdefault(key, []).append(value)
    result = {"method": method, "width": width, "height": height, "device": device,
              "timings_ms": {k: {"median": float(np.median(v)), "p95": float(np.percentile(v, 95))}
                             for k, v in samples.items()}}
    if cuda:
        result["peak_mb"] = torch.cuda.max_memory_allocated() / 2 ** 20
    else:
        result["peak_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        result["baseline_mb"] = rss_before
    return result


def _subprocess(method: str, size: tuple[int, int], args: argparse.Namespace) -> dict[str, Any]:
    command = [sys.executable, "-m", "casstereo_core.bench", "--one", method, f"{size[0]}x{size[1]}",
               "--device", args.device, "--precision", args.precision, "--warmup", str(args.warmup),
               "--repeats", str(args.repeats)]
    done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        reason = (done.stderr.strip().splitlines() or ["no output"])[-1]
        return {"method": method, "width": size[0], "height": size[1], "error": reason}
    return json.loads(done.stdout.strip().splitlines()[-1])


def _ratio_rows(results: list[dict[str, Any]]) -> list[str]:
    index = {(r["method"], r["width"], r["height"]): r for r in results if "error" not in r}
    rows = []
    for cascade, single in PAIRS.items():
        for (m, w, h), r in sorted(index.items()):
            s = index.get((single, w, h))
            if m != cascade or s is None:
                continue
            rows.append(f"| {cascade} / {single} | {w}x{h} | {r['peak_mb'] / s['peak_mb']:.2f} | "
                        f"{r['timings_ms']['total']['median'] / s['timings_ms']['total']['median']:.2f} |")
    default, sgbm = index.get(("light_cas", 640, 480)), index.get(("sgbm", 640, 480))
    if default and sgbm:
        rows.append(f"| light_cas / SGBM | 640x480 | {default['peak_mb'] / sgbm['peak_mb']:.2f} | "
                    f"{default['timings_ms']['total']['median'] / sgbm['timings_ms']['total']['median']:.2f} |")
    return rows


def to_markdown(results: list[dict[str, Any]], hardware: str) -> str:
    lines = [f"Hardware: {hardware}", "",
             "| method | size | peak memory (MB) | median (ms) | p95 (ms) | per stage, median (ms) |",
             "| --- | --- | --- | --- | --- | --- |"]
    for r in results:
        size = f"{r['width']}x{r['height']}"
        if "error" in r:
            lines.append(f"| {r['method']} | {size} | - | - | - | failed: {r['error']} |")
            continue
        t = r["timings_ms"]
        stages = ", ".join(f"{k} {v['median']:.0f}" for k, v in t.items() if k != "total")
        lines.append(f"| {r['method']} | {size} | {r['peak_mb']:.0f} | {t['total']['median']:.0f} | "
                     f"{t['total']['p95']:.0f} | {stages} |")
    ratios = _ratio_rows(results)
    if ratios:
        lines += ["", "| ratio | size | memory | latency |", "| --- | --- | --- | --- |", *ratios]
    return "\n".join(lines) + "\n"


def plot(results: list[dict[str, Any]], path: Path) -> None:
    """Two panels (peak memory, median latency) against megapixels, one line per method."""
    ok = [r for r in results if "error" not in r]
    methods = sorted({r["method"] for r in ok})
    colours = [tuple(int(c) for c in cv2.applyColorMap(np.uint8([[int(255 * i / max(1, len(methods) - 1))]]),
                                                       cv2.COLORMAP_TURBO)[0, 0][::-1]) for i in range(len(methods))]
    panels = []
    for key, label in (("peak_mb", "peak memory (MB)"), ("time", "median latency (ms)")):
        canvas = np.full((360, 520, 3), 255, np.uint8)
        value = (lambda r: r["peak_mb"]) if key == "peak_mb" else (lambda r: r["timings_ms"]["total"]["median"])
        xs = [r["width"] * r["height"] / 1e6 for r in ok] or [1.0]
        ys = [value(r) for r in ok] or [1.0]
        x0, y0, x1, y1 = 60, 320, 500, 30
        sx = lambda x: int(x0 + (x1 - x0) * x / max(xs))  # noqa: E731
        sy = lambda y: int(y0 - (y0 - y1) * y / max(ys))  # noqa: E731
        cv2.line(canvas, (x0, y0), (x1, y0), (0, 0, 0), 1)
        cv2.line(canvas, (x0, y0), (x0, y1), (0, 0, 0), 1)
        cv2.putText(canvas, label, (x0, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(canvas, f"{max(ys):.0f}", (5, y1 + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        cv2.putText(canvas, f"{max(xs):.2f} MP", (x1 - 60, y0 + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        for i, (method, colour) in enumerate(zip(methods, colours)):
            points = sorted((r["width"] * r["height"] / 1e6, value(r)) for r in ok if r["method"] == method)
            for a, b in zip(points, points[1:]):
                cv2.line(canvas, (sx(a[0]), sy(a[1])), (sx(b[0]), sy(b[1])), colour, 2, cv2.LINE_AA)
            for p in points:
                cv2.circle(canvas, (sx(p[0]), sy(p[1])), 3, colour, -1)
            cv2.putText(canvas, method, (x0 + 10, y1 + 15 + 15 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1)
        panels.append(canvas)
    write_png(path, np.hstack(panels))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sizes", default=DEFAULT_SIZES, help="comma-separated WxH")
    parser.add_argument("--methods", default=DEFAULT_METHODS, help="presets and/or sgbm, comma-separated")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--precision", default="fp32", choices=["fp32", "fp16", "bf16"])
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=Path("out/bench"))


def run(args: argparse.Namespace) -> int:
    from .train import hardware
    import torch
    sizes = [_size(s) for s in args.sizes.split(",")]
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    results = []
    bar = progress(total=len(sizes) * len(methods), desc="bench", unit="config")
    for size in sizes:
        for method in methods:
            bar.set_postfix_str(f"{method} {size[0]}x{size[1]}")
            results.append(_subprocess(method, size, args))
            bar.update(1)
    bar.close()
    args.out.mkdir(parents=True, exist_ok=True)
    table = to_markdown(results, hardware(torch.device(args.device)))
    write_bytes_atomic(args.out / "bench.md", table.encode())
    write_bytes_atomic(args.out / "bench.json", (json.dumps(results, indent=2) + "\n").encode())
    plot(results, args.out / "bench.png")
    print(table)
    print(f"wrote {args.out / 'bench.md'}, bench.json, bench.png")
    return 0


def _one(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--one", nargs=2, metavar=("METHOD", "WxH"))
    add_arguments(parser)
    args = parser.parse_args(argv)
    width, height = _size(args.one[1])
    start = time.perf_counter()
    result = measure(args.one[0], width, height, args.device, args.precision, args.warmup, args.repeats)
    result["wall_s"] = time.perf_counter() - start
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(_one(sys.argv[1:]))

"""Evaluate a training run's weights and ship them as the package's default weights.

    python scripts/ship_weights.py runs/light_cas [--synthetic 40] [--data out/real] [--out out/ship]

Scores the run's model.safetensors and tuned SGBM on the held-out synthetic set (and any
real-pair folders), then writes casstereo_core/weights/<preset>.safetensors with the run's
provenance plus the evaluation table in its metadata, and the report under --out.
"""
from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

from casstereo_core import StereoEstimator
from casstereo_core.evaluate import (NETWORK_NAME, SGBM_NAME, default_sources, evaluate_sources,
                                     sources_markdown, sources_summary)
from casstereo_core.imageio import write_bytes_atomic
from casstereo_core.sgbm import SGBM
from casstereo_core.weights import read_weights, runnable_preset, save_weights, shipped_weights

METRICS = ("epe", "bad1", "bad2", "bad3", "d1", "density", "time_ms")


def _rounded(metrics: dict[str, float]) -> dict[str, float]:
    return {k: round(float(metrics[k]), 3) for k in METRICS if k in metrics}


def evaluate(weights: Path, synthetic: int, data: list[Path], out: Path) -> dict[str, dict]:
    """Source title -> {method -> metrics} for the synthetic set and each data folder."""
    methods = {NETWORK_NAME: StereoEstimator.from_pretrained(weights=weights), SGBM_NAME: SGBM()}
    reports = evaluate_sources(methods, default_sources(synthetic, data), out / "panels")
    write_bytes_atomic(out / "eval.md", sources_markdown(reports).encode())
    print(sources_summary(reports))
    return {title: {m: _rounded(report.overall[m]) for m in report.methods}
            for title, report in reports.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path)
    parser.add_argument("--synthetic", type=int, default=40)
    parser.add_argument("--data", type=Path, nargs="*", default=[])
    parser.add_argument("--out", type=Path, default=Path("out/ship"))
    args = parser.parse_args(argv)
    weights = args.run / "model.safetensors"
    try:
        tensors, preset, metadata = read_weights(weights)
        preset = runnable_preset(preset, weights)  # the package's inference settings, as shipped
        args.out.mkdir(parents=True, exist_ok=True)
        results = evaluate(weights, args.synthetic, args.data, args.out)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    provenance = {k: v for k, v in metadata.items() if k not in ("format", "preset")}
    provenance["evaluation"] = {"dense": True, "command": "python scripts/ship_weights.py " + " ".join(
        itertools.chain([str(args.run), "--synthetic", str(args.synthetic)],
                        *(["--data", str(d)] for d in args.data))), "results": results}
    target = shipped_weights(preset.name)
    save_weights(target, tensors, preset, provenance)
    print(f"shipped {target}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

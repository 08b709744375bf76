"""Choose among trained weights on the tuning pairs and ship the best as its preset's weights.

    python scripts/ship_weights.py RUN_OR_WEIGHTS... [--tuning 40] [--jpeg-quality Q] [--synthetic 40]
                                   [--data out/real] [--out out/ship]

Scores every candidate (a weights file, or a run folder's snapshots and model.safetensors) and
the preset's shipped weights on the tuning pairs, and ships the best candidate only if it beats
the shipped weights there (lower bad-2). With --jpeg-quality the tuning pairs count twice, as
rendered and with both views JPEG-compressed at that quality (the held-out set is then reported
both ways too). The choice never looks at the held-out set or at real
pairs: those are scored afterwards (as `casstereo eval` does, the network at each pair's input
scale), for the chosen weights and tuned SGBM, and only reported
(in the report under --out and in the shipped file's metadata).
"""
from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

from casstereo_core import StereoEstimator
from casstereo_core.estimator import Configured
from casstereo_core.evaluate import (NETWORK_NAME, SGBM_NAME, default_sources, evaluate_sources,
                                     network_settings, sources_markdown, sources_summary)
from casstereo_core.imageio import write_bytes_atomic
from casstereo_core.quantization import int8_graph_path, quantize
from casstereo_core.selection import TuningScore, candidate_weights, score_weights, tuning_pairs
from casstereo_core.sgbm import SGBM
from casstereo_core.weights import read_weights, runnable_preset, save_weights, shipped_weights

METRICS = ("epe", "bad1", "bad2", "bad3", "d1", "density", "time_ms")


def _rounded(metrics: dict[str, float]) -> dict[str, float]:
    return {k: round(float(metrics[k]), 3) for k in METRICS if k in metrics}


def evaluate(weights: Path, synthetic: int, data: list[Path], out: Path,
             jpeg_quality: int | None) -> dict[str, dict]:
    """Source title -> {method -> metrics} for the held-out synthetic set (also JPEG-compressed,
    with ``jpeg_quality``) and each data folder."""
    network = Configured(StereoEstimator.from_pretrained(weights=weights), "auto", False)  # as casstereo eval
    methods = {NETWORK_NAME: network, SGBM_NAME: SGBM()}
    sources = default_sources(synthetic, data, synthetic_jpeg=jpeg_quality if synthetic else None)
    reports = evaluate_sources(methods, sources, out / "panels")
    write_bytes_atomic(out / "eval.md", sources_markdown(reports, network_settings(network)).encode())
    print(sources_summary(reports))
    return {title: {m: _rounded(report.overall[m]) for m in report.methods}
            for title, report in reports.items()}


def one_preset(candidates: list[Path]) -> str:
    """The preset all candidates hold."""
    names = {read_weights(path)[1].name for path in candidates}
    if len(names) != 1:
        raise ValueError(f"the candidates hold several presets ({', '.join(sorted(names))}); "
                         f"choose among weights of one preset")
    return names.pop()


def choose(candidates: list[Path], current: Path, tuning: int, jpeg_quality: int | None
           ) -> tuple[TuningScore, TuningScore | None]:
    """The best candidate on the tuning pairs (and their JPEG-compressed copies, with
    ``jpeg_quality``), and the score of ``current`` (the weights it would replace; None if that
    file does not exist); prints the table."""
    candidates = [path for path in candidates if path.resolve() != current.resolve()]
    if not candidates:
        raise ValueError(f"the only candidate is {current}, the file it would replace")
    pairs = tuning_pairs(tuning, jpeg_quality=jpeg_quality)
    scores = score_weights(candidates + ([current] if current.is_file() else []), pairs)
    compressed = f", and the same {tuning} at JPEG quality {jpeg_quality}" if jpeg_quality is not None else ""
    print(f"\ntuning pairs: {tuning}{compressed}\n\n| weights | EPE | bad-2 (%) |\n| --- | ---: | ---: |")
    for score in scores:
        mark = " (current)" if score.weights == current else ""
        print(f"| {score.weights}{mark} | {score.epe:.3f} | {score.bad2:.2f} |")
    best = next(s for s in scores if s.weights != current)
    shipped = next((s for s in scores if s.weights == current), None)
    return best, shipped


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("candidates", type=Path, nargs="+", help="weights files or training run folders")
    parser.add_argument("--tuning", type=int, default=40, help="tuning pairs the choice is made on")
    parser.add_argument("--jpeg-quality", type=int, default=None, metavar="Q",
                        help="choose on the tuning pairs as rendered and JPEG-compressed at quality Q")
    parser.add_argument("--synthetic", type=int, default=40, help="held-out pairs reported")
    parser.add_argument("--data", type=Path, nargs="*", default=[], help="real-pair folders reported")
    parser.add_argument("--into", type=Path, default=None,
                        help="the weights file to beat and replace (default: the package's file for the preset)")
    parser.add_argument("--out", type=Path, default=Path("out/ship"))
    args = parser.parse_args(argv)
    try:
        if args.jpeg_quality is not None and not 1 <= args.jpeg_quality <= 100:
            raise ValueError(f"--jpeg-quality {args.jpeg_quality}: between 1 and 100")
        candidates = candidate_weights(args.candidates)
        preset_name = one_preset(candidates)
        target = args.into or shipped_weights(preset_name)
        held = read_weights(target)[1].name if target.is_file() else preset_name
        if held != preset_name:
            raise ValueError(f"{target} holds preset {held!r}, the candidates {preset_name!r}")
        best, current = choose(candidates, target, args.tuning, args.jpeg_quality)
        if current is not None and best.bad2 >= current.bad2:
            print(f"nothing shipped: the best candidate, {best.weights} ({best.bad2:.2f} %), "
                  f"does not beat {target} ({current.bad2:.2f} %) on the tuning pairs")
            return 0
        tensors, preset, metadata = read_weights(best.weights)
        preset = runnable_preset(preset, best.weights)  # the package's inference settings, as shipped
        args.out.mkdir(parents=True, exist_ok=True)
        results = evaluate(best.weights, args.synthetic, args.data, args.out, args.jpeg_quality)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    provenance = {k: v for k, v in metadata.items() if k not in ("format", "preset", "evaluation", "selection")}
    provenance["selection"] = {"tuning_pairs": args.tuning, "epe": round(best.epe, 3), "bad2": round(best.bad2, 2),
                               "chosen_from": len(candidates), "file": str(best.weights)}
    if args.jpeg_quality is not None:
        provenance["selection"]["jpeg_quality"] = args.jpeg_quality
    provenance["evaluation"] = {"dense": True, "command": "python scripts/ship_weights.py " + " ".join(
        itertools.chain(map(str, args.candidates), ["--tuning", str(args.tuning), "--synthetic", str(args.synthetic)],
                        ["--jpeg-quality", str(args.jpeg_quality)] if args.jpeg_quality is not None else [],
                        *(["--data", str(d)] for d in args.data), ["--into", str(args.into)] if args.into else [])),
        "results": results}
    save_weights(target, tensors, preset, provenance)
    print(f"shipped {best.weights} as {target}")
    graph = int8_graph_path(target)
    if graph.is_file():  # an int8 graph follows the weights it was quantised from
        quantize(StereoEstimator.from_pretrained(weights=target).model, target, graph)
        print(f"quantised it again into {graph}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

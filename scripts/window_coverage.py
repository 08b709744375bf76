"""Per cascade stage: how often its hypothesis window holds the ground truth, beside its bad-2.

    python scripts/window_coverage.py [WEIGHTS] [--pairs 40] [--regions] [--data DIR ...]
                                      [--oracle K [--candidates R]] [--choice K]

On the held-out synthetic set (512x256) and each Middlebury-2014 / KITTI-2015 folder given.
Where a stage's coverage is well below 100 %, the
errors of that stage (and all after it) come from the window the stage before it placed,
not from matching inside the window. ``--oracle K`` centres stage K's window on the ground
truth (where it is known) instead of on stage K-1's output: the bad-2 each stage from K on
would leave after a perfect stage K-1; with ``--candidates R`` it centres the window instead
on the one of stage K-1's disparity and the lowest and highest of it within R pixels (at
stage K's resolution) that lies nearest the truth: what a stage with those candidate windows
(``StageSpec.candidates``) would leave if it always chose right. ``--choice K``, for weights
whose stage K has candidate windows, also tables how often that stage, and the matching prior
alone, choose a window that holds the truth (``coverage.CandidateChoice``).

The last column bounds each stage's upsampling: its bad-2 had every full-resolution pixel
taken the one of the 3x3 neighbours that the convex upsampling mixes nearest the truth
(``coverage.upsampling_oracle``).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from casstereo_core import StereoEstimator
from casstereo_core.coverage import CandidateChoice, StageCoverage, candidate_oracle, network_output
from casstereo_core.error_regions import REGIONS, AnalysedPair, analysis_sources, region_masks
from casstereo_core.progress import progress


def padded(pair: AnalysedPair, multiple: int) -> AnalysedPair:
    """The pair padded at the bottom and right to multiples of ``multiple``: views by edge
    replication, ground truth unknown (NaN) and occlusion False there."""
    h, w = pair.disparity.shape
    pad = ((0, -h % multiple), (0, -w % multiple))
    return AnalysedPair(np.pad(pair.left, (*pad, (0, 0)), mode="edge"),
                        np.pad(pair.right, (*pad, (0, 0)), mode="edge"),
                        np.pad(pair.disparity, pad, constant_values=np.nan),
                        np.pad(pair.occlusion, pad, constant_values=False), pair.max_disparity)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("weights", nargs="?", help="weights file (default: the shipped default)")
    parser.add_argument("--pairs", type=int, default=40, help="held-out synthetic pairs (0: none)")
    parser.add_argument("--regions", action="store_true",
                        help="one table per region of casstereo_core.error_regions as well")
    parser.add_argument("--data", type=Path, nargs="*", default=[],
                        help="Middlebury-2014 or KITTI-2015 folders, tables of their own")
    parser.add_argument("--oracle", type=int, metavar="K",
                        help="centre refining stage K's window on the ground truth")
    parser.add_argument("--candidates", type=int, metavar="R",
                        help="with --oracle: on the nearest of the previous disparity and its extremes within R")
    parser.add_argument("--choice", type=int, metavar="K",
                        help="how stage K (one with candidate windows) chooses among its windows")
    args = parser.parse_args()
    model = StereoEstimator.from_pretrained(weights=args.weights).model.eval()
    if args.choice is not None and not (1 <= args.choice <= len(model.stages)
                                        and model.stages[args.choice - 1].spec.candidates):
        parser.error(f"--choice must name a stage with candidate windows; {model.preset.name} has none at "
                     f"stage {args.choice}")
    if args.oracle is not None and not 2 <= args.oracle <= len(model.stages):
        parser.error(f"--oracle must be a refining stage, 2 to {len(model.stages)}, got {args.oracle}")
    if args.candidates is not None and (args.oracle is None or args.candidates < 1):
        parser.error("--candidates needs --oracle K and a radius of at least 1")
    for title, pairs in analysis_sources(args.pairs, args.data):
        counts = {"all valid pixels": StageCoverage()}
        if args.regions:
            counts.update((name, StageCoverage()) for name in REGIONS)
        for p in progress(pairs, desc="coverage", unit="pair"):
            p = padded(p, model.preset.input_multiple)
            oracle = None if args.oracle is None else (args.oracle, p.disparity)
            if args.candidates:
                oracle = (args.oracle, candidate_oracle(model, p.left, p.right, p.disparity, p.max_disparity,
                                                        args.oracle, args.candidates))
            out = network_output(model, p.left, p.right, p.max_disparity, oracle)
            masks = region_masks(p.left, p.disparity, p.occlusion) if args.regions else {}
            for name, tally in counts.items():
                tally.add_output(out, p.disparity, p.max_disparity, mask=masks.get(name))
        choice = CandidateChoice()
        for p in progress(pairs if args.choice else [], desc="choice", unit="pair"):
            p = padded(p, model.preset.input_multiple)
            choice.add(model, p.left, p.right, p.disparity, p.max_disparity, args.choice)
        guided = "" if args.oracle is None else f", stage {args.oracle}'s window centred on the ground truth"
        if args.candidates:
            guided = (f", stage {args.oracle}'s window centred on the candidate (radius {args.candidates}) "
                      f"nearest the ground truth")
        print(f"{title}, {args.weights or 'shipped weights'}{guided}")
        for name, tally in counts.items():
            print(f"\n{name}\n")
            print("| stage | GT inside the window (+-2 px), % | bad-2 of the stage's output, % "
                  "| bad-2, upsampling choosing the best of 3x3, % |")
            print("| ---: | ---: | ---: | ---: |")
            for stage, inside, bad2, upsampled in tally.rows():
                print(f"| {stage} | {inside:.1f} | {bad2:.1f} | {upsampled:.1f} |")
        if args.choice:
            print(f"\nstage {args.choice}'s choice among its windows (% of valid pixels)\n")
            print("| pixels | share | the stage | the matching prior alone |")
            print("| --- | ---: | ---: | ---: |")
            for name, share, network, prior in choice.rows():
                print(f"| {name} | {share:.2f} | {network:.2f} | {prior:.2f} |")
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main())

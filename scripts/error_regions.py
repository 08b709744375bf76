"""Bad-2 by region (out of view, occluded, near a depth edge, flat, textured), network and SGBM.

    python scripts/error_regions.py [WEIGHTS] [--pairs 40] [--data DIR ...] [--scale S|auto]
                                    [--propagation] [--plane-fit] [--stages]

On the held-out synthetic set (512x256) and on each Middlebury-2014 / KITTI-2015 folder
given (occlusions from the left ground truth there), dense: SGBM's holes are filled from the
background side, as `casstereo eval` scores it. Tells which kind of pixel the remaining
errors are on (see casstereo_core/error_regions.py for the regions). ``--stages`` adds a
table of the network's bad-2 after each stage by region, and of the pixels the first stage
puts more than 4 px off that are still bad-2 after the last.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from casstereo_core import StereoEstimator
from casstereo_core.scaling import input_scale
from casstereo_core.error_regions import COARSE_PX, Carryover, RegionErrors, analysis_sources, region_masks
from casstereo_core.metrics import fill_holes_background
from casstereo_core.progress import progress
from casstereo_core.sgbm import SGBM


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("weights", nargs="?", help="weights file (default: the shipped default)")
    parser.add_argument("--pairs", type=int, default=40, help="held-out synthetic pairs (0: none)")
    parser.add_argument("--data", type=Path, nargs="*", default=[],
                        help="Middlebury-2014 or KITTI-2015 folders, one table each")
    parser.add_argument("--scale", type=input_scale, default=1.0,
                        help="the network's input scale; auto: as casstereo eval runs it (each pair's range)")
    parser.add_argument("--propagation", action="store_true", help="the network with the census propagation")
    parser.add_argument("--plane-fit", action="store_true", help="the network with the plane fitting")
    parser.add_argument("--stages", action="store_true",
                        help="also bad-2 after each stage, and the first stage's gross errors the last keeps")
    args = parser.parse_args()
    estimator = StereoEstimator.from_pretrained(weights=args.weights)
    sgbm = SGBM()
    for title, pairs in analysis_sources(args.pairs, args.data):
        ours, theirs = RegionErrors(), RegionErrors()
        stages = [RegionErrors() for _ in estimator.preset.stages]
        carryover = Carryover()
        for p in progress(pairs, desc="regions", unit="pair"):
            masks = region_masks(p.left, p.disparity, p.occlusion)
            out = estimator.predict(p.left, p.right, max_disparity=p.max_disparity, scale=args.scale,
                                    propagation=args.propagation, plane_fit=args.plane_fit)
            ours.add(out.disparity, p.disparity, masks)
            if args.stages:
                for counts, stage in zip(stages, out.stages):
                    counts.add(stage, p.disparity, masks)
                carryover.add(out.stages[0], out.stages[-1], p.disparity, masks)
            filled = fill_holes_background(sgbm.predict(p.left, p.right, p.max_disparity).disparity)
            theirs.add(filled, p.disparity, masks)
        options = (f", scale {args.scale}" + ", census propagation" * args.propagation
                   + ", plane fitting" * args.plane_fit)
        print(f"{title}, {args.weights or 'shipped weights'}{options}; dense\n")
        print("| region | % of pixels | bad-2 % | % of all bad | SGBM bad-2 % | SGBM % of all bad |")
        print("| --- | ---: | ---: | ---: | ---: | ---: |")
        for (name, share, bad, part), (_, _, sgbm_bad, sgbm_part) in zip(ours.rows(), theirs.rows()):
            print(f"| {name} | {share:.1f} | {bad:.1f} | {part:.1f} | {sgbm_bad:.1f} | {sgbm_part:.1f} |")
        print()
        if args.stages:
            print_stages(stages, carryover)
    return 0


def print_stages(stages: list[RegionErrors], carryover: Carryover) -> None:
    """The network's bad-2 by region after each stage (its own disparities, before any census
    propagation) and the first stage's gross errors that the last stage keeps."""
    heads = " | ".join(f"stage {k + 1} bad-2 %" for k in range(len(stages)))
    print(f"| region | {heads} | stage 1 > {COARSE_PX:g} px % | of them still bad-2 after stage {len(stages)} % |")
    print("| --- |" + " ---: |" * (len(stages) + 2))
    per_stage = [[bad for _, _, bad, _ in counts.rows()] for counts in stages]
    for k, (name, coarse, kept) in enumerate(carryover.rows()):
        bads = " | ".join(f"{column[k]:.1f}" for column in per_stage)
        print(f"| {name} | {bads} | {coarse:.1f} | {kept:.1f} |")
    print()


if __name__ == "__main__":
    sys.exit(main())

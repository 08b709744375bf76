"""Per cascade stage: how often its hypothesis window holds the ground truth, beside its bad-2.

    python scripts/window_coverage.py [WEIGHTS] [--pairs 40] [--regions]

On the held-out synthetic set (512x256). Where a stage's coverage is well below 100 %, the
errors of that stage (and all after it) come from the window the stage before it placed,
not from matching inside the window.
"""
from __future__ import annotations

import argparse
import sys

from casstereo_core import StereoEstimator
from casstereo_core.coverage import StageCoverage, network_output
from casstereo_core.error_regions import REGIONS, region_masks
from casstereo_core.data import heldout_set
from casstereo_core.evaluate import SYNTHETIC_HEIGHT, SYNTHETIC_MAX_DISPARITY, SYNTHETIC_WIDTH
from casstereo_core.progress import progress


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("weights", nargs="?", help="weights file (default: the shipped default)")
    parser.add_argument("--pairs", type=int, default=40)
    parser.add_argument("--regions", action="store_true",
                        help="one table per region of casstereo_core.error_regions as well")
    args = parser.parse_args()
    model = StereoEstimator.from_pretrained(weights=args.weights).model.eval()
    counts = {"all valid pixels": StageCoverage()}
    if args.regions:
        counts.update((name, StageCoverage()) for name in REGIONS)
    pairs = heldout_set(args.pairs, SYNTHETIC_HEIGHT, SYNTHETIC_WIDTH, SYNTHETIC_MAX_DISPARITY)
    for s in progress(pairs, desc="coverage", unit="pair"):
        out = network_output(model, s.left, s.right, SYNTHETIC_MAX_DISPARITY)
        masks = region_masks(s.left, s.disparity, s.occlusion) if args.regions else {}
        for name, tally in counts.items():
            tally.add_output(out, s.disparity, SYNTHETIC_MAX_DISPARITY, mask=masks.get(name))
    print(f"held-out synthetic, {args.pairs} pairs {SYNTHETIC_WIDTH}x{SYNTHETIC_HEIGHT}, "
          f"{args.weights or 'shipped weights'}")
    for name, tally in counts.items():
        print(f"\n{name}\n")
        print("| stage | GT inside the window (+-2 px), % | bad-2 of the stage's output, % |")
        print("| ---: | ---: | ---: |")
        for stage, inside, bad2 in tally.rows():
            print(f"| {stage} | {inside:.1f} | {bad2:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Per cascade stage: how often its hypothesis window holds the ground truth, beside its bad-2.

    python scripts/window_coverage.py [WEIGHTS] [--pairs 40]

On the held-out synthetic set (512x256). Where a stage's coverage is well below 100 %, the
errors of that stage (and all after it) come from the window the stage before it placed,
not from matching inside the window.
"""
from __future__ import annotations

import argparse
import sys

from casstereo_core import StereoEstimator
from casstereo_core.coverage import StageCoverage
from casstereo_core.data import heldout_set
from casstereo_core.evaluate import SYNTHETIC_HEIGHT, SYNTHETIC_MAX_DISPARITY, SYNTHETIC_WIDTH
from casstereo_core.progress import progress


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("weights", nargs="?", help="weights file (default: the shipped default)")
    parser.add_argument("--pairs", type=int, default=40)
    args = parser.parse_args()
    model = StereoEstimator.from_pretrained(weights=args.weights).model.eval()
    counts = StageCoverage()
    pairs = heldout_set(args.pairs, SYNTHETIC_HEIGHT, SYNTHETIC_WIDTH, SYNTHETIC_MAX_DISPARITY)
    for sample in progress(pairs, desc="coverage", unit="pair"):
        counts.add(model, sample.left, sample.right, sample.disparity, SYNTHETIC_MAX_DISPARITY)
    print(f"held-out synthetic, {args.pairs} pairs {SYNTHETIC_WIDTH}x{SYNTHETIC_HEIGHT}, "
          f"{args.weights or 'shipped weights'}\n")
    print("| stage | GT inside the window (+-2 px), % | bad-2 of the stage's output, % |")
    print("| ---: | ---: | ---: |")
    for stage, inside, bad2 in counts.rows():
        print(f"| {stage} | {inside:.1f} | {bad2:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

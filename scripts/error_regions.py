"""Bad-2 by region (out of view, occluded, near a depth edge, flat, textured), network and SGBM.

    python scripts/error_regions.py [WEIGHTS] [--pairs 40]

On the held-out synthetic set (512x256), dense: SGBM's holes are filled from the background
side, as `casstereo eval` scores it. Tells which kind of pixel the remaining errors are on
(see casstereo_core/error_regions.py for the regions).
"""
from __future__ import annotations

import argparse
import sys

from casstereo_core import StereoEstimator
from casstereo_core.data import heldout_set
from casstereo_core.error_regions import RegionErrors
from casstereo_core.evaluate import SYNTHETIC_HEIGHT, SYNTHETIC_MAX_DISPARITY, SYNTHETIC_WIDTH
from casstereo_core.metrics import fill_holes_background
from casstereo_core.progress import progress
from casstereo_core.sgbm import SGBM


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("weights", nargs="?", help="weights file (default: the shipped default)")
    parser.add_argument("--pairs", type=int, default=40)
    args = parser.parse_args()
    estimator = StereoEstimator.from_pretrained(weights=args.weights)
    sgbm = SGBM()
    ours, theirs = RegionErrors(), RegionErrors()
    pairs = heldout_set(args.pairs, SYNTHETIC_HEIGHT, SYNTHETIC_WIDTH, SYNTHETIC_MAX_DISPARITY)
    for s in progress(pairs, desc="regions", unit="pair"):
        ours.add(estimator.predict(s.left, s.right).disparity, s.left, s.disparity, s.occlusion)
        filled = fill_holes_background(sgbm.predict(s.left, s.right, SYNTHETIC_MAX_DISPARITY).disparity)
        theirs.add(filled, s.left, s.disparity, s.occlusion)
    print(f"held-out synthetic, {args.pairs} pairs {SYNTHETIC_WIDTH}x{SYNTHETIC_HEIGHT}, "
          f"{args.weights or 'shipped weights'}; dense\n")
    print("| region | % of pixels | bad-2 % | % of all bad | SGBM bad-2 % | SGBM % of all bad |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for (name, share, bad, part), (_, _, sgbm_bad, sgbm_part) in zip(ours.rows(), theirs.rows()):
        print(f"| {name} | {share:.1f} | {bad:.1f} | {part:.1f} | {sgbm_bad:.1f} | {sgbm_part:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

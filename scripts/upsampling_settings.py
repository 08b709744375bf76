"""Score the upsampling's edge threshold (``EDGE_SPREAD``) with shipped weights, on tuning pairs.

    python scripts/upsampling_settings.py [WEIGHTS] [--pairs 40] [--spreads 1 2 3 4 6]

The pairs are of the held-out kind (512x256, camera effects) but from their own seeds
(``TUNING_SEED_BASE``), so that choosing ``casstereo_core.upsampling.EDGE_SPREAD`` never looks at
the held-out set or at real pairs. Each spread is applied at every stage (the network runs
once per pair and setting: a stage's pick moves the next stage's window); the first row
blends everywhere, and the module's own setting is marked. ``MODE_RADIUS`` stays at 1 px.
Pairs are scored as the weight selection scores them (``selection.score``: their 192 px range,
the input scale at which it fills the network's).
"""
from __future__ import annotations

import argparse
import sys

from casstereo_core import StereoEstimator, upsampling
from casstereo_core.data import TUNING_SEED_BASE
from casstereo_core.evaluate import SYNTHETIC_HEIGHT, SYNTHETIC_WIDTH
from casstereo_core.progress import progress
from casstereo_core.selection import score, tuning_pairs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("weights", nargs="?", help="weights file (default: the shipped default)")
    parser.add_argument("--pairs", type=int, default=40)
    parser.add_argument("--spreads", type=float, nargs="+", default=[0.5, 1.0, 2.0, 3.0, 4.0, 6.0],
                        help="edge thresholds, px")
    args = parser.parse_args()
    estimator = StereoEstimator.from_pretrained(weights=args.weights)
    pairs = tuning_pairs(args.pairs)
    scores = {}
    for spread in progress([None, *args.spreads], desc="settings", unit="setting"):
        estimator.model.set_edge_spread(spread)
        scores[spread] = score(estimator, pairs)
    print(f"tuning pairs: {args.pairs} from seed {TUNING_SEED_BASE}, {SYNTHETIC_WIDTH}x{SYNTHETIC_HEIGHT}, "
          f"{args.weights or 'shipped weights'}\n")
    print("| edge spread (px) | EPE | bad-2 (%) |")
    print("| --- | ---: | ---: |")
    for spread, (epe, bad2) in scores.items():
        name = "blend everywhere" if spread is None else f"{spread:g}"
        mark = " (module)" if spread == upsampling.EDGE_SPREAD else ""
        print(f"| {name}{mark} | {epe:.3f} | {bad2:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

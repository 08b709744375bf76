"""Score the census propagation's settings with the shipped weights, on tuning pairs.

    python scripts/propagation_settings.py [--pairs 40] [--settings 3,8,4 4,8,4 ...]

The pairs are of the held-out kind (512x256, camera effects) but from their own seeds
(``TUNING_SEED_BASE``), so that choosing ``casstereo_core.propagation``'s settings never looks
at the held-out set or at real pairs. Each entry is margin,gate,matched (bits, px, bits; see
that module); the network runs once per pair, each setting is applied to its output; the
first row is the network alone and the module's own setting is marked.
"""
from __future__ import annotations

import argparse
import sys

from casstereo_core import StereoEstimator, propagation
from casstereo_core.data import TUNING_SEED_BASE
from casstereo_core.evaluate import SYNTHETIC_HEIGHT, SYNTHETIC_WIDTH
from casstereo_core.metrics import MetricAccumulator
from casstereo_core.progress import progress
from casstereo_core.selection import tuning_pairs

DEFAULT_SETTINGS = [f"{m:g},{g:g},{a:g}" for m in (2, 3, 4) for g in (4, 8) for a in (3, 4, 6)] + [
    "4,8,24", "6,8,24", "8,8,24", "8,32,24"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=40)
    parser.add_argument("--settings", nargs="+", default=DEFAULT_SETTINGS, help="margin,gate,matched each")
    args = parser.parse_args()
    try:
        settings = [tuple(float(v) for v in text.split(",")) for text in args.settings]
    except ValueError:
        print(f"error: --settings takes margin,gate,matched numbers, got {args.settings}", file=sys.stderr)
        return 2
    if any(len(s) != 3 for s in settings):
        print("error: each --settings entry needs three numbers: margin,gate,matched", file=sys.stderr)
        return 2
    estimator = StereoEstimator.from_pretrained()
    pairs = tuning_pairs(args.pairs)
    scores = {s: MetricAccumulator() for s in [None, *settings]}
    for i, p in enumerate(progress(pairs, desc="tuning pairs", unit="pair")):
        network = estimator.predict(p.left, p.right).disparity
        for setting, tally in scores.items():
            out = network if setting is None else propagation.propagate(network, p.left, p.right, *setting)[0]
            tally.add(f"pair {i}", out, p.disparity)
    own = (propagation.MARGIN, propagation.GATE, propagation.MATCHED)
    print(f"tuning pairs: {args.pairs} from seed {TUNING_SEED_BASE}, {SYNTHETIC_WIDTH}x{SYNTHETIC_HEIGHT}\n")
    print("| margin, gate, matched | EPE | bad-2 (%) |")
    print("| --- | ---: | ---: |")
    for setting, tally in scores.items():
        summary = tally.summary()
        name = "network alone" if setting is None else ",".join(f"{v:g}" for v in setting)
        mark = " (module)" if setting == own else ""
        print(f"| {name}{mark} | {summary['epe']:.3f} | {summary['bad2']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

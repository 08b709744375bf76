"""Score the plane fitting's settings with shipped weights, on tuning pairs.

    python scripts/plane_fit_settings.py [--pairs 80] [--presets light_cas ...] [--settings 5,7,0.3 ...]

The pairs are of the held-out kind (512x256, camera effects) but from their own seeds
(``TUNING_SEED_BASE``), so that choosing ``casstereo_core.plane_fit``'s settings never looks at
the held-out set or at real pairs. Each entry is flat_std,window,min_inliers (grey levels,
pixels, share; see that module). Each preset's network runs once per pair at the input scale
``casstereo eval`` uses, and each setting is applied to its output; the table gives each
setting's bad-2 and EPE and how many pairs it made better or worse by more than 0.3 points of
bad-2. The module's own setting is marked.
"""
from __future__ import annotations

import argparse
import sys

from casstereo_core import StereoEstimator, plane_fit
from casstereo_core.data import TUNING_SEED_BASE
from casstereo_core.evaluate import SYNTHETIC_HEIGHT, SYNTHETIC_MAX_DISPARITY, SYNTHETIC_WIDTH
from casstereo_core.metrics import MetricAccumulator
from casstereo_core.progress import progress
from casstereo_core.selection import tuning_pairs

DEFAULT_SETTINGS = [f"{s:g},{w},{m:g}" for w in (5, 7, 9) for s in (3, 4, 5, 6) for m in (0.3, 0.5)]
CHANGED = 0.3  # points of a pair's bad-2


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=80)
    parser.add_argument("--presets", nargs="+", default=["light_cas", "light_cas_288_candidates"])
    parser.add_argument("--settings", nargs="+", default=DEFAULT_SETTINGS, help="flat_std,window,min_inliers each")
    args = parser.parse_args()
    try:
        settings = [(float(a), int(b), float(c)) for a, b, c in (text.split(",") for text in args.settings)]
    except ValueError:
        print(f"error: each --settings entry is flat_std,window,min_inliers (window an integer), got {args.settings}",
              file=sys.stderr)
        return 2
    own = (plane_fit.FLAT_STD, plane_fit.WINDOW, plane_fit.MIN_INLIERS)
    pairs = tuning_pairs(args.pairs)
    print(f"tuning pairs: {args.pairs} from seed {TUNING_SEED_BASE}, {SYNTHETIC_WIDTH}x{SYNTHETIC_HEIGHT}\n")
    for preset in args.presets:
        estimator = StereoEstimator.from_pretrained(preset=preset)
        scores = {s: MetricAccumulator() for s in [None, *settings]}
        changed = {s: [0, 0] for s in settings}
        for i, p in enumerate(progress(pairs, desc=preset, unit="pair")):
            network = estimator.predict(p.left, p.right, max_disparity=SYNTHETIC_MAX_DISPARITY, scale="auto").disparity
            before = scores[None].add(f"pair {i}", network, p.disparity)["bad2"]
            for setting in settings:
                out = plane_fit.fit_planes(network, p.left, *setting)[0]
                delta = scores[setting].add(f"pair {i}", out, p.disparity)["bad2"] - before
                changed[setting][0] += int(delta < -CHANGED)
                changed[setting][1] += int(delta > CHANGED)
        print(f"{preset}\n")
        print("| flat_std, window, min_inliers | EPE | bad-2 (%) | pairs better | pairs worse |")
        print("| --- | ---: | ---: | ---: | ---: |")
        for setting, tally in scores.items():
            summary = tally.summary()
            if setting is None:
                print(f"| network alone | {summary['epe']:.3f} | {summary['bad2']:.2f} | | |")
                continue
            mark = " (module)" if setting == own else ""
            better, worse = changed[setting]
            print(f"| {setting[0]:g},{setting[1]},{setting[2]:g}{mark} | {summary['epe']:.3f} | "
                  f"{summary['bad2']:.2f} | {better} | {worse} |")
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Score network input scales on tuning pairs rendered with smaller disparity ranges.

    python scripts/input_scale.py [WEIGHTS] [--pairs 40] [--ranges 64 96 128 160] [--scales 1 1.5 1.75 2]
                                  [--size 512x256] [--scenes full]

The pairs are of the held-out kind (512x256 unless ``--size``, camera effects) but from their own
seeds (``TUNING_SEED_BASE``), rendered with disparities up to each range, so that choosing
``casstereo_core.scaling.MAX_FILL_SCALE`` never looks at the held-out set or at real pairs.
The network gets the range as ``max_disparity``; a scale at which the range would exceed the
network's is skipped, and the fill scale (the network's range / the pair's) is added. The
rows that ``scale="auto"`` picks are marked. ``--scenes`` renders the same seeds from another
scene set of ``casstereo train --scenes`` (a diagnostic: which scenes gain from a finer input).
"""
from __future__ import annotations

import argparse
import sys

from casstereo_core import StereoEstimator
from casstereo_core.bench import parse_size
from casstereo_core.data import SCENE_SETS, TUNING_SEED_BASE
from casstereo_core.evaluate import SYNTHETIC_HEIGHT, SYNTHETIC_WIDTH
from casstereo_core.metrics import MetricAccumulator
from casstereo_core.progress import progress
from casstereo_core.scaling import range_fill_scale
from casstereo_core.selection import tuning_pairs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("weights", nargs="?", help="weights file (default: the shipped default)")
    parser.add_argument("--pairs", type=int, default=40)
    parser.add_argument("--ranges", type=float, nargs="+", default=[64.0, 96.0, 128.0, 160.0],
                        help="the pairs' max disparities, px")
    parser.add_argument("--scales", type=float, nargs="+", default=[1.0, 1.5, 1.75, 2.0])
    parser.add_argument("--size", default=f"{SYNTHETIC_WIDTH}x{SYNTHETIC_HEIGHT}", metavar="WxH",
                        help="render the pairs at this size (the same scenes; object sizes are fractions "
                             "of the image)")
    parser.add_argument("--scenes", default="full", choices=sorted(SCENE_SETS),
                        help="scene set the pairs are rendered from (default: the held-out kind)")
    args = parser.parse_args()
    try:
        size = parse_size(args.size)
    except ValueError as error:
        print(f"error: --size: {error}", file=sys.stderr)
        return 2
    estimator = StereoEstimator.from_pretrained(weights=args.weights)
    network_range = float(estimator.preset.max_disparity)
    settings = []
    for top in args.ranges:
        fill = network_range / top
        scales = sorted({s for s in args.scales if s <= fill} | ({fill} if fill <= 2.0 else set()))
        settings += [(top, s) for s in scales]
    pairs = {top: tuning_pairs(args.pairs, top, size=size, config=SCENE_SETS[args.scenes]) for top in args.ranges}
    print(f"tuning pairs: {args.pairs} from seed {TUNING_SEED_BASE}, {size[0]}x{size[1]}, {args.scenes} scenes, "
          f"{args.weights or 'shipped weights'}\n")
    rows = []
    for top, scale in progress(settings, desc="settings", unit="setting"):
        tally = MetricAccumulator()
        for i, p in enumerate(pairs[top]):
            tally.add(f"pair {i}", estimator.predict(p.left, p.right, max_disparity=top, scale=scale).disparity,
                      p.disparity)
        summary = tally.summary()
        mark = " (auto)" if abs(scale - range_fill_scale(top, network_range)) < 1e-9 else ""
        rows.append(f"| {top:g} | {scale:.3g}{mark} | {summary['epe']:.3f} | {summary['bad2']:.2f} |")
    print("| max disparity (px) | scale | EPE | bad-2 (%) |")
    print("| ---: | --- | ---: | ---: |")
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())

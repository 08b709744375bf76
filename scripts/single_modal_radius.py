"""Score the shipped weights with other single-modal radii per stage, on tuning pairs.

    python scripts/single_modal_radius.py [--pairs 24] [--radii 0,0,0 4,4,0 ...]

The pairs are of the held-out kind (512x256, camera effects) but from their own seeds
(``TUNING_SEED_BASE``), so that choosing the preset's ``single_modal_radius`` never looks at
the held-out set or at real pairs. Each radii entry gives one radius per stage (0: the
soft-argmin over all planes); the preset's own setting is marked.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys

from casstereo_core import StereoEstimator
from casstereo_core.cascade import build_model
from casstereo_core.data import TUNING_SEED_BASE
from casstereo_core.evaluate import SYNTHETIC_HEIGHT, SYNTHETIC_WIDTH
from casstereo_core.metrics import MetricAccumulator
from casstereo_core.progress import progress
from casstereo_core.selection import tuning_pairs

DEFAULT_RADII = ["0,0,0", "1,1,0", "2,2,0", "4,4,0", "6,6,0", "8,8,0", "12,12,0", "4,0,0", "0,4,0",
                 "4,4,1", "4,4,2", "4,4,3"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=24)
    parser.add_argument("--radii", nargs="+", default=DEFAULT_RADII, help="comma-separated, one per stage")
    args = parser.parse_args()
    shipped = StereoEstimator.from_pretrained()
    preset, state = shipped.preset, shipped.model.state_dict()
    try:
        variants = [tuple(int(v) for v in text.split(",")) for text in args.radii]
    except ValueError:
        print(f"error: --radii takes comma-separated integers, got {args.radii}", file=sys.stderr)
        return 2
    if any(len(v) != len(preset.stages) or min(v) < 0 for v in variants):
        print(f"error: each --radii entry needs {len(preset.stages)} radii >= 0", file=sys.stderr)
        return 2
    pairs = tuning_pairs(args.pairs)
    own = tuple(s.single_modal_radius for s in preset.stages)
    print(f"tuning pairs: {args.pairs} from seed {TUNING_SEED_BASE}, {SYNTHETIC_WIDTH}x{SYNTHETIC_HEIGHT}\n")
    print("| radii per stage | EPE | bad-2 (%) |")
    print("| --- | ---: | ---: |")
    for radii in progress(variants, desc="radii", unit="variant"):
        stages = tuple(dataclasses.replace(s, single_modal_radius=r) for s, r in zip(preset.stages, radii))
        model = build_model(dataclasses.replace(preset, stages=stages))
        model.load_state_dict(state)
        estimator = StereoEstimator(model, "cpu", trained=True)
        scores = MetricAccumulator()
        for i, p in enumerate(pairs):
            scores.add(f"pair {i}", estimator.predict(p.left, p.right).disparity, p.disparity)
        summary = scores.summary()
        mark = " (preset)" if radii == own else ""
        print(f"| {','.join(map(str, radii))}{mark} | {summary['epe']:.3f} | {summary['bad2']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

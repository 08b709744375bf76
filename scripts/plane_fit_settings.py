"""Score the plane fitting's settings with shipped weights, on tuning pairs.

    python scripts/plane_fit_settings.py [--pairs 80] [--noisy] [--presets light_cas ...]
                                         [--settings 5,7,0.3[,2[,0.2]] ...]

The pairs are of the held-out kind (512x256, camera effects) but from their own seeds
(``TUNING_SEED_BASE``), so that choosing ``casstereo_core.plane_fit``'s settings never looks at
the held-out set or at real pairs. Each entry is
flat_std,window,min_inliers[,noise_factor[,curved_margin]] (grey levels, pixels, share, times the
image's noise, share; see that module; a field left out is the module's; a curved margin of inf
fits curved segments too). ``--noisy`` also scores a copy of every pair with Gaussian noise added
to both views, its standard deviation drawn per pair from NOISY_SIGMA grey levels (a robot camera at
high gain), in columns of its own. Each preset's network runs once per pair at the input scale
``casstereo eval`` uses, and each setting is applied to its output; the table gives each
setting's bad-2 and EPE and how many pairs it made better or worse by more than 0.3 points of
bad-2. The module's own setting is marked.
"""
from __future__ import annotations

import argparse
import sys

import cv2
import numpy as np

from casstereo_core import StereoEstimator, plane_fit
from casstereo_core.data import TUNING_SEED_BASE, StereoSample
from casstereo_core.data.camera import gaussian_noise
from casstereo_core.evaluate import SYNTHETIC_HEIGHT, SYNTHETIC_MAX_DISPARITY, SYNTHETIC_WIDTH
from casstereo_core.metrics import MetricAccumulator
from casstereo_core.progress import progress
from casstereo_core.selection import tuning_pairs

DEFAULT_SETTINGS = [f"{s:g},{w},{m:g}" for w in (5, 7, 9) for s in (3, 4, 5, 6) for m in (0.3, 0.5)]
CHANGED = 0.3  # points of a pair's bad-2
NOISY_SIGMA = (1.0, 6.0)
_NOISE_STREAM = 7

Setting = tuple[float, int, float, float, float]


def with_noise(pair: StereoSample) -> tuple[np.ndarray, np.ndarray]:
    """Both views of ``pair`` with Gaussian noise of one standard deviation drawn from NOISY_SIGMA
    (grey levels; seeded by the pair's seed). HxWx3 uint8 each."""
    rng = np.random.default_rng([pair.seed, _NOISE_STREAM])
    sigma = np.float32(rng.uniform(*NOISY_SIGMA))
    return tuple(cv2.add(view, gaussian_noise(rng, view.shape) * sigma, dtype=cv2.CV_8U)
                 for view in (pair.left, pair.right))


def parse_settings(texts: list[str]) -> list[Setting]:
    """flat_std,window,min_inliers[,noise_factor[,curved_margin]] entries; ValueError on a
    malformed one."""
    settings = []
    for text in texts:
        parts = text.split(",")
        if len(parts) not in (3, 4, 5):
            raise ValueError(text)
        noise = float(parts[3]) if len(parts) > 3 else plane_fit.NOISE_FACTOR
        curved = float(parts[4]) if len(parts) > 4 else plane_fit.CURVED_MARGIN
        settings.append((float(parts[0]), int(parts[1]), float(parts[2]), noise, curved))
    return settings


def _cell(tally: MetricAccumulator) -> str:
    summary = tally.summary()
    return f"{summary['epe']:.3f} | {summary['bad2']:.2f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=80)
    parser.add_argument("--noisy", action="store_true", help="also score the pairs with added sensor noise")
    parser.add_argument("--presets", nargs="+", default=["light_cas", "light_cas_288_candidates"])
    parser.add_argument("--settings", nargs="+", default=DEFAULT_SETTINGS,
                        help="flat_std,window,min_inliers[,noise_factor[,curved_margin]] each")
    args = parser.parse_args()
    try:
        settings = parse_settings(args.settings)
    except ValueError:
        print(f"error: each --settings entry is flat_std,window,min_inliers[,noise_factor[,curved_margin]] "
              f"(window an integer), got {args.settings}", file=sys.stderr)
        return 2
    own = (plane_fit.FLAT_STD, plane_fit.WINDOW, plane_fit.MIN_INLIERS, plane_fit.NOISE_FACTOR,
           plane_fit.CURVED_MARGIN)
    kinds = ["as rendered", "noisy"] if args.noisy else ["as rendered"]
    pairs = tuning_pairs(args.pairs)
    noise = f"; noisy: both views plus noise of {NOISY_SIGMA[0]:g}-{NOISY_SIGMA[1]:g} grey levels" if args.noisy else ""
    print(f"tuning pairs: {args.pairs} from seed {TUNING_SEED_BASE}, {SYNTHETIC_WIDTH}x{SYNTHETIC_HEIGHT}{noise}\n")
    for preset in args.presets:
        estimator = StereoEstimator.from_pretrained(preset=preset)
        scores = {(kind, s): MetricAccumulator() for kind in kinds for s in [None, *settings]}
        changed = {s: [0, 0] for s in settings}
        for i, p in enumerate(progress(pairs, desc=preset, unit="pair")):
            views = {"as rendered": (p.left, p.right)}
            if args.noisy:
                views["noisy"] = with_noise(p)
            for kind, (left, right) in views.items():
                network = estimator.predict(left, right, max_disparity=SYNTHETIC_MAX_DISPARITY,
                                            scale="auto").disparity
                before = scores[(kind, None)].add(f"pair {i}", network, p.disparity)["bad2"]
                for setting in settings:
                    out = plane_fit.fit_planes(network, left, *setting)[0]
                    delta = scores[(kind, setting)].add(f"pair {i}", out, p.disparity)["bad2"] - before
                    changed[setting][0] += int(delta < -CHANGED)
                    changed[setting][1] += int(delta > CHANGED)
        print(f"{preset}\n")
        head = " | ".join(f"{kind}: EPE | bad-2 (%)" for kind in kinds)
        print(f"| flat_std, window, min_inliers, noise_factor, curved_margin | {head} | pairs better | pairs worse |")
        print("| --- |" + " ---: | ---: |" * len(kinds) + " ---: | ---: |")
        print(f"| network alone | {' | '.join(_cell(scores[(k, None)]) for k in kinds)} | | |")
        for setting in settings:
            mark = " (module)" if setting == own else ""
            better, worse = changed[setting]
            print(f"| {setting[0]:g},{setting[1]},{setting[2]:g},{setting[3]:g},{setting[4]:g}{mark} | "
                  f"{' | '.join(_cell(scores[(k, setting)]) for k in kinds)} | {better} | {worse} |")
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main())

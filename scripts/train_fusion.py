"""Train the SGBM fusion selector on procedural pairs and score its threshold on tuning pairs.

    python scripts/train_fusion.py [--presets light_cas_288_candidates,light_cas] [--pairs 64]
                                   [--steps 6000] [--out casstereo_core/weights/sgbm_fusion.safetensors]
                                   [--tuning-pairs 24] [--thresholds 0.2 0.3 0.4 0.5 0.6]

Each preset's shipped network and SGBM run on ``--pairs`` pairs of each of three kinds (640x480
up to 110 px, 512x256 up to 192 px, and 640x480 foliage scenes up to 110 px; the network at
``scale="auto"``), rendered from seeds that no network phase trained on
(``fusion_training.FUSION_SEED_BASE``); the selector trains on all of them (the whole
script takes about 13 minutes on 2 CPU cores, short enough not to be resumable). Then every threshold is scored on the tuning
pairs of the same three kinds (``TUNING_SEED_BASE``), never on the held-out set or a real
pair, with the module's ``THRESHOLD`` marked.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from casstereo_core import StereoEstimator
from casstereo_core.data import SCENE_SETS, StereoSample, heldout_set
from casstereo_core.fusion import THRESHOLD, fuse, save_selector, shipped_selector_path
from casstereo_core.fusion_training import FUSION_SEED_BASE, fusion_example, train_selector
from casstereo_core.metrics import MetricAccumulator
from casstereo_core.progress import progress
from casstereo_core.selection import tuning_pairs
from casstereo_core.sgbm import SGBM
from casstereo_core.weights import WeightsError

# (name, width, height, max disparity, scene set)
KINDS = (("640x480", 640, 480, 110.0, "full"), ("512x256", 512, 256, 192.0, "full"),
         ("640x480 foliage", 640, 480, 110.0, "foliage"))


Kind = tuple[str, int, int, float, str]


def with_sgbm(kinds: list[tuple[Kind, list[StereoSample]]], desc: str) -> list[tuple[Kind, StereoSample, np.ndarray]]:
    """Each pair of each kind with SGBM's disparity on it, once for every preset."""
    return [(kind, pair, SGBM.for_max_disparity(kind[3]).predict(pair.left, pair.right).disparity)
            for kind, pairs in progress(kinds, desc=desc, unit="kind") for pair in pairs]


def network_output(estimator: StereoEstimator, pair: StereoSample, top: float) -> tuple[np.ndarray, np.ndarray]:
    """The network's disparity and confidence on one pair (H x W each)."""
    out = estimator.predict(pair.left, pair.right, max_disparity=top, scale="auto")
    return out.disparity, out.confidence


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", default="light_cas_288_candidates,light_cas",
                        help="comma-separated presets whose shipped networks give the examples")
    parser.add_argument("--pairs", type=int, default=64, help="training pairs of each kind and preset")
    parser.add_argument("--steps", type=int, default=6000)
    parser.add_argument("--out", type=Path, default=shipped_selector_path())
    parser.add_argument("--tuning-pairs", type=int, default=24, help="tuning pairs of each kind")
    parser.add_argument("--thresholds", type=float, nargs="+", default=[0.2, 0.3, 0.4, 0.5, 0.6])
    args = parser.parse_args()
    if args.pairs < 1 or args.steps < 1 or args.tuning_pairs < 1:
        print("error: --pairs, --steps and --tuning-pairs must be at least 1", file=sys.stderr)
        return 2
    if any(not 0.0 < t < 1.0 for t in args.thresholds):
        print(f"error: --thresholds must lie in (0, 1), got {args.thresholds}", file=sys.stderr)
        return 2
    try:
        estimators = {name: StereoEstimator.from_pretrained(preset=name) for name in args.presets.split(",")}
    except (WeightsError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2

    examples = []
    training = with_sgbm([(kind, heldout_set(args.pairs, kind[2], kind[1], kind[3], base=FUSION_SEED_BASE + 100_000 * i,
                                             config=SCENE_SETS[kind[4]])) for i, kind in enumerate(KINDS)],
                         "rendering training pairs")
    jobs = [(name, *item) for name in estimators for item in training]
    for name, kind, pair, sgbm in progress(jobs, desc="training pairs", unit="pair"):
        disparity, confidence = network_output(estimators[name], pair, kind[3])
        examples.append(fusion_example(disparity, sgbm, confidence, pair.left, pair.right, pair.disparity))
    with progress(total=args.steps, desc="train selector", unit="step") as bar:
        def on_step(step: int, loss: float) -> None:
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.4f}", refresh=False)
        selector = train_selector(examples, args.steps, on_step=on_step)
    save_selector(args.out, selector, {"presets": args.presets, "pairs_per_kind": str(args.pairs),
                                       "steps": str(args.steps), "seed_base": str(FUSION_SEED_BASE),
                                       "recipe": "python scripts/train_fusion.py " + " ".join(sys.argv[1:])})
    print(f"wrote {args.out}")

    thresholds = [None, *args.thresholds]
    scores = {(name, kind[0], t): MetricAccumulator() for name in estimators for kind in KINDS for t in thresholds}
    tuning = with_sgbm([(kind, tuning_pairs(args.tuning_pairs, kind[3], size=(kind[1], kind[2]),
                                            config=SCENE_SETS[kind[4]])) for kind in KINDS], "rendering tuning pairs")
    jobs = [(name, *item) for name in estimators for item in tuning]
    for i, (name, kind, pair, sgbm) in enumerate(progress(jobs, desc="tuning pairs", unit="pair")):
        disparity, confidence = network_output(estimators[name], pair, kind[3])
        for t in thresholds:
            out = disparity if t is None else fuse(disparity, sgbm, confidence, pair.left, pair.right, selector, t)[0]
            scores[(name, kind[0], t)].add(f"pair {i}", out, pair.disparity)
    print(f"\ntuning pairs: {args.tuning_pairs} of each kind; bad-2 (%) / EPE (px)\n")
    print("| preset | threshold | " + " | ".join(kind[0] for kind in KINDS) + " |")
    print("| --- | --- |" + " ---: |" * len(KINDS))
    for name in estimators:
        for t in thresholds:
            cells = [scores[(name, kind[0], t)].summary() for kind in KINDS]
            label = "network alone" if t is None else f"{t:g}" + (" (module)" if t == THRESHOLD else "")
            print(f"| {name} | {label} | " + " | ".join(f"{c['bad2']:.2f} / {c['epe']:.3f}" for c in cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Choosing among trained weights on the tuning pairs, never on the held-out or real ones.

The tuning pairs are of the held-out kind (512x256, camera effects) but from their own seeds
(``TUNING_SEED_BASE``). Checkpoints, inference settings and the weights that ship are chosen
on them, so the held-out set and real pairs stay test data that only report.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .data import TUNING_SEED_BASE, SceneConfig, StereoSample, heldout_set
from .data.heldout import jpeg_compressed
from .data.scenes import SceneMix
from .estimator import StereoEstimator
from .evaluate import SYNTHETIC_HEIGHT, SYNTHETIC_MAX_DISPARITY, SYNTHETIC_WIDTH
from .metrics import MetricAccumulator
from .progress import progress


@dataclass(frozen=True)
class TuningScore:
    """One weights file's EPE (px) and bad-2 (%) over all tuning pairs' valid pixels."""

    weights: Path
    epe: float
    bad2: float


def tuning_pairs(count: int, max_disparity: float = SYNTHETIC_MAX_DISPARITY,
                 jpeg_quality: int | None = None,
                 size: tuple[int, int] = (SYNTHETIC_WIDTH, SYNTHETIC_HEIGHT),
                 config: SceneConfig | SceneMix | None = None) -> list[StereoSample]:
    """The first ``count`` tuning pairs, ``size`` W x H (SYNTHETIC_WIDTH x SYNTHETIC_HEIGHT; the same
    scenes at another size; ``config``: the same seeds from another scene set); with
    ``jpeg_quality``, followed by the same pairs with both views JPEG-compressed at that quality
    (2 x ``count``)."""
    pairs = heldout_set(count, size[1], size[0], max_disparity, base=TUNING_SEED_BASE, config=config)
    if jpeg_quality is None:
        return pairs
    return pairs + [jpeg_compressed(pair, jpeg_quality) for pair in pairs]


def score(estimator: StereoEstimator, pairs: list[StereoSample]) -> tuple[float, float]:
    """EPE (px) and bad-2 (%) of ``estimator`` over all tuning pairs' valid pixels (dense), with
    their range (SYNTHETIC_MAX_DISPARITY) as ``max_disparity`` and the input scale at which it
    fills the network's (as ``casstereo eval`` runs it: 1 for a network of that range)."""
    tally = MetricAccumulator()
    for i, pair in enumerate(pairs):
        out = estimator.predict(pair.left, pair.right, max_disparity=SYNTHETIC_MAX_DISPARITY, scale="auto")
        tally.add(f"pair {i}", out.disparity, pair.disparity)
    summary = tally.summary()
    return float(summary["epe"]), float(summary["bad2"])


def candidate_weights(paths: list[Path]) -> list[Path]:
    """Weights files named by ``paths``: a file as it is; a training run's folder gives its
    ``snapshots/*.safetensors`` (``train --keep-snapshots``) and its ``model.safetensors``."""
    found: list[Path] = []
    for path in paths:
        if path.is_dir():
            inside = sorted((path / "snapshots").glob("*.safetensors")) + [path / "model.safetensors"]
            inside = [p for p in inside if p.is_file()]
            if not inside:
                raise FileNotFoundError(f"{path} holds no model.safetensors and no snapshots/*.safetensors")
            found.extend(inside)
        elif path.is_file():
            found.append(path)
        else:
            raise FileNotFoundError(f"no such weights file or run folder: {path}")
    return list(dict.fromkeys(found))


def score_weights(weights: list[Path], pairs: list[StereoSample]) -> list[TuningScore]:
    """Each file's scores on ``pairs``, best first (lowest bad-2, then lowest EPE)."""
    scores = [TuningScore(path, *score(StereoEstimator.from_pretrained(weights=path), pairs))
              for path in progress(weights, desc="weights", unit="file")]
    return sorted(scores, key=lambda s: (s.bad2, s.epe))

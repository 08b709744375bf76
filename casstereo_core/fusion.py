"""SGBM fusion: a learned per-pixel choice between the network's disparity and OpenCV SGBM's.

The network's 1/8 first stage misses parts a few of its cells wide (leaves, spokes, cables)
and carries surfaces over depth edges; SGBM matches 5x5 blocks at full resolution and finds
many of those pixels, but it fails on flat and repetitive regions, where the network is
right. Wherever SGBM returns a disparity (it passed its uniqueness and left-right checks)
that differs from the network's by more than ``CANDIDATE_GAP`` px, a small convolutional
``FusionSelector`` scores how likely SGBM's disparity is the nearer to the truth, and the
pixel takes it above ``THRESHOLD``. The selector sees evidence that compares the two on the
images, not the images themselves: the census matching cost of each disparity (the 5x5 census
of ``propagation.py``, its Hamming distance averaged over 3x3, 5x5 and 9x9 boxes), the
network's confidence, the spread of each disparity map near the pixel, how far SGBM's
disparity lies outside the network's range over a ``RANGE_WINDOW`` square, their difference,
and the left image's texture (``fusion_features``). It was trained on procedural pairs whose
seeds no network phase trained on (``scripts/train_fusion.py``, ``fusion_training.py``), and
``THRESHOLD`` was chosen on the tuning pairs, never on a real pair.
"""
from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from functools import lru_cache
from importlib import resources
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn

from .propagation import CENSUS_BITS, census, grey, local_spread, matching_cost
from .sgbm import SGBM, levels_for
from .weights import WeightsError, load_into, read_safetensors, write_safetensors

FORMAT = "casstereo-fusion-1"
CANDIDATE_GAP = 1.0  # px
COST_BOXES = (3, 5, 9)
RANGE_WINDOW = 31
SPREAD_WINDOW = 5  # of SGBM's disparity (the network's uses propagation's 9x9)
TEXTURE_BOX = 5
MAX_OUTSIDE = 64.0  # px, where "outside the network's range" saturates
FEATURES = 2 * len(COST_BOXES) + 7
WIDTH = 16
THRESHOLD = 0.5


def shipped_selector_path() -> Path:
    """Where the package keeps the trained selector."""
    return Path(str(resources.files("casstereo_core") / "weights" / "sgbm_fusion.safetensors"))


class FusionSelector(nn.Module):
    """Three 3x3 convolutions (dilations 1, 2, 4: a 15x15 view) and a 1x1 score.

    features: N x FEATURES x H x W (``fusion_features``) -> N x 1 x H x W logits that SGBM's
    disparity is the nearer to the truth."""

    def __init__(self, width: int = WIDTH) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        channels = FEATURES
        for dilation in (1, 2, 4):
            layers += [nn.Conv2d(channels, width, 3, padding=dilation, dilation=dilation), nn.ReLU(inplace=True)]
            channels = width
        layers.append(nn.Conv2d(width, 1, 1))
        self.body = nn.Sequential(*layers)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.body(features)


def fusion_features(disparity: np.ndarray, sgbm: np.ndarray, confidence: np.ndarray, left: np.ndarray,
                    right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The selector's evidence at every pixel and where SGBM offers a candidate.

    disparity: H x W float32 network disparity (finite); sgbm: H x W float32, NaN where SGBM
    gives none; confidence: H x W in [0, 1]; left, right: the views, H x W [x C]. Returns
    (FEATURES x H x W float32, zero away from candidates; candidates H x W bool)."""
    disparity = np.ascontiguousarray(disparity, dtype=np.float32)
    offered = np.isfinite(sgbm)
    candidate_disparity = np.where(offered, sgbm, disparity).astype(np.float32)
    candidates = offered & (np.abs(candidate_disparity - disparity) > CANDIDATE_GAP)
    image = grey(left)
    left_code, right_code = census(image), census(grey(right))
    costs = [matching_cost(left_code, right_code, d, box) / CENSUS_BITS
             for box in COST_BOXES for d in (disparity, candidate_disparity)]
    window = np.ones((RANGE_WINDOW, RANGE_WINDOW), dtype=np.uint8)
    outside = np.maximum(cv2.erode(disparity, window) - candidate_disparity,
                         candidate_disparity - cv2.dilate(disparity, window))
    gradient = np.abs(cv2.Sobel(image, cv2.CV_32F, 1, 0)) + np.abs(cv2.Sobel(image, cv2.CV_32F, 0, 1))
    features = np.stack([
        *costs,
        np.asarray(confidence, dtype=np.float32),
        np.log1p(local_spread(disparity)),
        np.log1p(np.abs(candidate_disparity - disparity)),
        np.log1p(np.clip(outside, 0.0, MAX_OUTSIDE)),
        np.log1p(cv2.boxFilter(gradient, -1, (TEXTURE_BOX, TEXTURE_BOX))),
        np.log1p(local_spread(candidate_disparity, SPREAD_WINDOW)),
        candidates.astype(np.float32),
    ])
    return features * candidates, candidates


def fuse(disparity: np.ndarray, sgbm: np.ndarray, confidence: np.ndarray, left: np.ndarray, right: np.ndarray,
         selector: FusionSelector, threshold: float = THRESHOLD) -> tuple[np.ndarray, np.ndarray]:
    """The network's disparity with the pixels switched to SGBM's where the selector scores
    SGBM's above ``threshold`` (shapes as ``fusion_features``). Returns (disparity H x W float32,
    switched H x W bool)."""
    if disparity.shape != sgbm.shape or disparity.shape != left.shape[:2] or left.shape != right.shape:
        raise ValueError(f"fuse: disparity {disparity.shape}, SGBM {sgbm.shape} and views {left.shape}, "
                         f"{right.shape} differ in size")
    features, candidates = fusion_features(disparity, sgbm, confidence, left, right)
    if not candidates.any():
        return disparity.astype(np.float32), candidates
    with torch.inference_mode():
        batch = torch.from_numpy(features)[None].contiguous(memory_format=torch.channels_last)
        logits = selector(batch)[0, 0].numpy()
    switched = candidates & (logits > _logit(threshold))
    return np.where(switched, sgbm, disparity).astype(np.float32), switched


class SGBMFusion:
    """SGBM at each scene range it has seen, run on a thread of its own so that it can match
    while a GPU runs the network (OpenCV releases the GIL), and the selector."""

    def __init__(self, selector: FusionSelector | None = None, threshold: float = THRESHOLD) -> None:
        self.selector = selector if selector is not None else load_selector()
        self.threshold = threshold
        self._matchers: dict[int, SGBM] = {}
        self._thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sgbm")

    def match(self, left: np.ndarray, right: np.ndarray, max_disparity: float) -> Future[np.ndarray]:
        """SGBM's disparity (H x W float32, NaN where none) searching 0..``max_disparity`` (input
        pixels), computed in the background; the views may be any of the estimator's image types."""
        levels = levels_for(max_disparity)
        matcher = self._matchers.setdefault(levels, SGBM(num_disparities=levels))
        return self._thread.submit(lambda: matcher.predict(as_uint8(left), as_uint8(right)).disparity)

    def __call__(self, sgbm: np.ndarray, disparity: np.ndarray, confidence: np.ndarray, left: np.ndarray,
                 right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``fuse`` with this selector and threshold, on the views as uint8 (``as_uint8``)."""
        return fuse(disparity, sgbm, confidence, as_uint8(left), as_uint8(right), self.selector, self.threshold)


def as_uint8(image: np.ndarray) -> np.ndarray:
    """An H x W [x 1|3] uint8, uint16 or float image in [0, 1] as H x W or H x W x 3 uint8."""
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    elif image.dtype.kind == "f":
        image = np.rint(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)
    return image[..., 0] if image.ndim == 3 and image.shape[2] == 1 else image


def _logit(probability: float) -> float:
    return float(np.log(probability / (1.0 - probability)))


def save_selector(path: str | Path, selector: FusionSelector, provenance: dict[str, str]) -> None:
    """Write the selector's weights and provenance (complete or absent)."""
    write_safetensors(path, selector.state_dict(), {"format": FORMAT, "width": str(selector.body[0].out_channels),
                                                    **provenance})


def load_selector(path: str | Path | None = None) -> FusionSelector:
    """A selector from ``path`` (default: the shipped one), ready for inference.
    WeightsError names a missing, unreadable or mismatched file."""
    path = Path(path) if path is not None else shipped_selector_path()
    if path == shipped_selector_path():
        return _shipped_selector()
    return _read_selector(path)


@lru_cache(maxsize=1)
def _shipped_selector() -> FusionSelector:
    return _read_selector(shipped_selector_path())


def _read_selector(path: Path) -> FusionSelector:
    tensors, metadata = read_safetensors(path, FORMAT)
    try:
        width = int(metadata.get("width", ""))
    except ValueError:
        raise WeightsError(f"{path}: metadata 'width' is {metadata.get('width')!r}, not a channel count") from None
    selector = FusionSelector(width)
    load_into(selector, tensors, str(path))
    return selector.eval()

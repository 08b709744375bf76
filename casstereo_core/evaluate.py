"""Evaluation of stereo methods on pairs with ground truth, and `casstereo eval`.

A method is anything with `predict(left, right)` returning an object with an
HxW `.disparity` (NaN where invalid).  When a pair's dataset gives a disparity
bound, methods whose `predict` takes a `max_disparity` keyword (the network
estimator and SGBM) receive it, so each searches the range the data needs.
Scores are dense: holes are filled from the nearest valid background
neighbour before scoring (see metrics.py).
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import re
import statistics
import sys
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .backends import BACKENDS, PRECISIONS
from .imageio import colorize_disparity, colorize_error, write_bytes_atomic, write_png
from .metrics import MetricAccumulator, fill_holes_background
from .progress import progress
from .realdata import PairRecord, SkippedPair, count_pairs, iter_pairs
from .scaling import MAX_FILL_SCALE, input_scale
from .sgbm import SGBM
from .stop_signals import signals_deferred

COLUMNS = (("epe", "EPE"), ("bad1", "bad-1 (%)"), ("bad2", "bad-2 (%)"), ("bad3", "bad-3 (%)"),
           ("d1", "D1 (%)"), ("density", "density (%)"), ("time_ms", "time (ms)"))
NUMBER_FORMATS = {"epe": ".3f", "time_ms": ".1f"}
PANEL_MAX_TILE_WIDTH = 800
PANEL_ERROR_MAX = 3.0
SYNTHETIC_HEIGHT, SYNTHETIC_WIDTH, SYNTHETIC_MAX_DISPARITY = 256, 512, 192.0  # heldout_set defaults
MIN_SYNTHETIC_SIDE = 64  # the smallest held-out pair the scene generator is meant for
NETWORK_NAME, SGBM_NAME = "casstereo", "SGBM"
DENSE_NOTE = ("Scores are dense: holes in each method's output are filled from the nearest "
              "valid background neighbour along the row before scoring; density is the share "
              "of ground-truth pixels the raw output covered.")


@dataclass
class EvalReport:
    """Results of evaluate_pairs.

    overall: method -> pixel-weighted metrics plus time_ms (median per pair).
    per_pair: method -> [(pair name, metrics plus time_ms)] in pair order.
    """

    methods: list[str]
    overall: dict[str, dict[str, float]]
    per_pair: dict[str, list[tuple[str, dict[str, float]]]]
    pairs: list[str]
    skipped: list[SkippedPair]
    panels: list[Path] = field(default_factory=list)

    def note(self) -> str:
        """The sentence under the table: dense scoring, pair counts, skipped pairs."""
        skipped = "; ".join(f"{s.name} ({s.reason})" for s in self.skipped)
        tail = f": {skipped}." if skipped else "."
        return (f"{DENSE_NOTE} Pixel-weighted over {_pairs(len(self.pairs))}; time is the "
                f"median wall-clock time per pair. {_pairs(len(self.skipped))} skipped{tail}")

    def summary_markdown(self) -> str:
        """The overall table (rows = methods) and the note under it."""
        rows = [(name, self.overall[name]) for name in self.methods]
        return _table("method", rows) + "\n\n" + self.note() + "\n"

    def to_markdown(self, title: str = "Evaluation", level: int = 1) -> str:
        """Heading `title` at `level`, overall table, note, then one per-pair table per method."""
        heading = "#" * level
        parts = [f"{heading} {title}", "", self.summary_markdown()]
        for name in self.methods:
            parts += [f"{heading}# Per pair: {_cell(name)}", "", _table("pair", self.per_pair[name]),
                      ""]
        return "\n".join(parts)

    def to_json(self) -> str:
        """Everything in the report as JSON (NaN written as null)."""
        return json.dumps(_finite_or_none(self.document()), indent=2) + "\n"

    def document(self) -> dict[str, Any]:
        """Everything in the report as a JSON-like dict (NaN kept)."""
        return {
            "dense": True,
            "pairs": self.pairs,
            "skipped": [{"name": s.name, "reason": s.reason} for s in self.skipped],
            "methods": {
                name: {
                    "overall": self.overall[name],
                    "pairs": [{"name": pair, **metrics} for pair, metrics in self.per_pair[name]],
                }
                for name in self.methods
            },
            "panels": [str(path) for path in self.panels],
        }


def _pairs(count: int) -> str:
    """The count with "pair" or "pairs"."""
    return f"{count} pair" if count == 1 else f"{count} pairs"


def _finite_or_none(value: Any) -> Any:
    """Copy of a JSON-like structure with NaN/inf floats replaced by None."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: _finite_or_none(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_finite_or_none(item) for item in value]
    return value


def _cell(text: str) -> str:
    """Text safe inside a markdown table cell."""
    return text.replace("|", "\\|")


def _number(key: str, value: float) -> str:
    """A metric formatted for the tables; n/a for NaN."""
    if not math.isfinite(value):
        return "n/a"
    return format(value, NUMBER_FORMATS.get(key, ".2f"))


def _table(first: str, rows: list[tuple[str, dict[str, float]]]) -> str:
    """A markdown table with one row per (label, metrics)."""
    lines = ["| " + " | ".join([first, *(title for _, title in COLUMNS)]) + " |",
             "|---" + "|---:" * len(COLUMNS) + "|"]
    for label, metrics in rows:
        cells = [_number(key, metrics.get(key, math.nan)) for key, _ in COLUMNS]
        lines.append("| " + " | ".join([_cell(label), *cells]) + " |")
    return "\n".join(lines)


def _takes_max_disparity(method: Any) -> bool:
    """Whether `method.predict` accepts a max_disparity keyword."""
    try:
        return "max_disparity" in inspect.signature(method.predict).parameters
    except (TypeError, ValueError):
        return False


def _predict(method: Any, pair: PairRecord) -> tuple[np.ndarray, float]:
    """HxW float32 disparity of `method` on `pair`, and its wall-clock time in ms."""
    options = {}
    if pair.max_disparity is not None and _takes_max_disparity(method):
        options["max_disparity"] = pair.max_disparity
    start = time.perf_counter()
    result = method.predict(pair.left, pair.right, **options)
    elapsed_ms = (time.perf_counter() - start) * 1e3
    disparity = np.asarray(result.disparity, dtype=np.float32)
    if disparity.shape != pair.disparity.shape:
        raise ValueError(f"{pair.name}: method output {disparity.shape} differs from "
                         f"ground truth {pair.disparity.shape}")
    return disparity, elapsed_ms


def evaluate_pairs(methods: dict[str, Any], pairs: Iterable[PairRecord | SkippedPair],
                   panel_dir: Path | None = None, show_progress: bool = True,
                   total: int | None = None) -> EvalReport:
    """Run every method on every pair, score densely, optionally write one panel per pair.

    SkippedPair items are passed through to the report.  Panels are PNGs named
    after the pair, written atomically into `panel_dir` (created if needed).
    `total` (the number of items, if `pairs` has no len) lets the progress bar
    show an ETA.
    """
    if panel_dir is not None:
        Path(panel_dir).mkdir(parents=True, exist_ok=True)
    accumulators = {name: MetricAccumulator(dense=True) for name in methods}
    times: dict[str, list[float]] = {name: [] for name in methods}
    per_pair: dict[str, list[tuple[str, dict[str, float]]]] = {name: [] for name in methods}
    report = EvalReport(list(methods), {}, per_pair, [], [])
    for item in progress(pairs, total=total, desc="eval", unit="pair", disable=not show_progress):
        if isinstance(item, SkippedPair):
            report.skipped.append(item)
            continue
        outputs: dict[str, np.ndarray] = {}
        for name, method in methods.items():
            outputs[name], elapsed_ms = _predict(method, item)
            metrics = accumulators[name].add(item.name, outputs[name], item.disparity)
            per_pair[name].append((item.name, {**metrics, "time_ms": elapsed_ms}))
            times[name].append(elapsed_ms)
        report.pairs.append(item.name)
        if panel_dir is not None:
            path = Path(panel_dir) / f"{_file_stem(item.name)}.png"
            write_png(path, render_panel(item, outputs, {n: per_pair[n][-1][1] for n in methods}))
            report.panels.append(path)
    for name in methods:
        median = statistics.median(times[name]) if times[name] else math.nan
        report.overall[name] = {**accumulators[name].summary(), "time_ms": median}
    return report


@dataclass
class PairSource:
    """One set of pairs scored as a whole: its title, its items and how many it yields."""

    title: str
    items: Iterable[PairRecord | SkippedPair]
    total: int


def evaluate_sources(methods: dict[str, Any], sources: list[PairSource],
                     panel_dir: Path | None = None, show_progress: bool = True,
                     scale: float = 1.0) -> dict[str, EvalReport]:
    """evaluate_pairs on each source in turn (pairs resized by `scale`): title -> report.

    Each source gets its own table: pixel-weighting synthetic and real pairs
    together would let the larger set hide the other.
    """
    return {source.title: evaluate_pairs(methods, (rescale_pair(item, scale)
                                                  for item in source.items),
                                         panel_dir, show_progress, source.total)
            for source in sources}


def sources_markdown(reports: dict[str, EvalReport], settings: str) -> str:
    """All sources' reports under one "# Evaluation" heading and the ``settings`` line
    (``network_settings``), a section each."""
    return "\n".join(["# Evaluation", "", settings, ""]
                     + [report.to_markdown(title, level=2) for title, report in reports.items()])


def network_settings(network: Any) -> str:
    """One line naming a ``Configured`` network's weights, input scale, SGBM fusion, census
    propagation, plane fitting, backend and precision."""
    scale = ("auto (the factor at which each pair's range fills the network's, at most "
             f"{MAX_FILL_SCALE:g})" if network.scale == "auto" else f"{network.scale:g}")
    estimator = network.estimator
    return (f"{NETWORK_NAME}: {estimator.source} (preset {estimator.preset.name}), input scale {scale}, "
            f"SGBM fusion {'on' if network.sgbm_fusion else 'off'}, "
            f"census propagation {'on' if network.propagation else 'off'}, "
            f"plane fitting {'on' if network.plane_fit else 'off'}. Backend {estimator.backend.name}, "
            f"precision {estimator.precision}.")


def sources_summary(reports: dict[str, EvalReport]) -> str:
    """Each source's overall table and note under a "## title" heading (what the CLIs print)."""
    return "\n".join(f"## {title}\n\n{report.summary_markdown()}"
                     for title, report in reports.items())


def sources_json(reports: dict[str, EvalReport]) -> str:
    """All sources' reports as JSON: {"dense": true, "sources": {title: report}} (NaN as null)."""
    document = {"dense": True,
                "sources": {title: report.document() for title, report in reports.items()}}
    return json.dumps(_finite_or_none(document), indent=2) + "\n"


def default_sources(synthetic: int, data: Iterable[Path],
                    synthetic_size: tuple[int, int] = (SYNTHETIC_WIDTH, SYNTHETIC_HEIGHT),
                    synthetic_jpeg: int | None = None) -> list[PairSource]:
    """The held-out synthetic set (if `synthetic` > 0; `synthetic_size` W x H, the same scenes
    rendered at that size), the same pairs JPEG-compressed at quality `synthetic_jpeg` (if
    given), and each real-pair folder (validated now; its pair names prefixed by the folder's
    name so sources never clash)."""
    if synthetic < 0:
        raise ValueError(f"--synthetic must be >= 0, got {synthetic}")
    if synthetic_jpeg is not None:
        if not 1 <= synthetic_jpeg <= 100:
            raise ValueError(f"--synthetic-jpeg {synthetic_jpeg}: a JPEG quality, between 1 and 100")
        if not synthetic:
            raise ValueError("--synthetic-jpeg compresses the held-out pairs: give --synthetic N as well")
    width, height = synthetic_size
    if min(width, height) < MIN_SYNTHETIC_SIDE:
        raise ValueError(f"--synthetic-size {width}x{height}: both sides must be at least "
                         f"{MIN_SYNTHETIC_SIDE}")
    sources = []
    if synthetic:
        sources.append(PairSource(
            f"heldout synthetic ({_pairs(synthetic)}, {width}x{height})",
            synthetic_pairs(synthetic, height, width, SYNTHETIC_MAX_DISPARITY), synthetic))
    if synthetic_jpeg is not None:
        sources.append(PairSource(
            f"heldout synthetic ({_pairs(synthetic)}, {width}x{height}, JPEG quality {synthetic_jpeg})",
            _prefixed(f"jpeg{synthetic_jpeg}", synthetic_pairs(synthetic, height, width, SYNTHETIC_MAX_DISPARITY,
                                                               synthetic_jpeg)), synthetic))
    for root in data:
        name = Path(root).resolve().name
        sources.append(PairSource(f"real: {name}", _prefixed(name, iter_pairs(root)),
                                  count_pairs(root)))
    return sources


def _file_stem(name: str) -> str:
    """A pair name made safe as a file name."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "pair"


def _colour_scale(scored_gt: np.ndarray, max_disparity: float | None) -> float | None:
    """Top of the colour scale shared by every disparity map of a pair: the
    largest ground-truth disparity, else the dataset bound, else None (robust)."""
    if np.isfinite(scored_gt).any():
        return float(np.nanmax(scored_gt))
    return max_disparity


def _label(tile: np.ndarray, text: str) -> np.ndarray:
    """Write `text` in white on a black strip at the top left of an RGB tile (in place)."""
    scale = max(0.4, tile.shape[1] / 1000)
    thickness = max(1, round(scale * 1.5))
    (width, height), baseline = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    margin = max(3, height // 3)
    cv2.rectangle(tile, (0, 0), (width + 2 * margin, height + baseline + 2 * margin), (0, 0, 0),
                  cv2.FILLED)
    cv2.putText(tile, text, (margin, margin + height), cv2.FONT_HERSHEY_SIMPLEX, scale,
                (255, 255, 255), thickness, cv2.LINE_AA)
    return tile


def _fit(tile: np.ndarray) -> np.ndarray:
    """Shrink an RGB tile to at most PANEL_MAX_TILE_WIDTH wide."""
    height, width = tile.shape[:2]
    if width <= PANEL_MAX_TILE_WIDTH:
        return np.ascontiguousarray(tile)
    size = (PANEL_MAX_TILE_WIDTH, max(1, round(height * PANEL_MAX_TILE_WIDTH / width)))
    return cv2.resize(tile, size, interpolation=cv2.INTER_AREA)


def render_panel(pair: PairRecord, outputs: dict[str, np.ndarray],
                 metrics: dict[str, dict[str, float]]) -> np.ndarray:
    """An RGB panel: [left | ground truth], then [disparity | |error|] per method.

    All disparity maps share one colour scale; error maps show the dense
    (hole-filled) prediction's |error| up to PANEL_ERROR_MAX px; pixels without
    valid ground truth (non-finite or <= 0) are black in both.  Returns a
    uint8 RGB image of 1 + len(outputs) rows of two tiles.
    """
    scored_gt = np.where(pair.disparity > 0, pair.disparity, np.nan).astype(np.float32)
    top = _colour_scale(scored_gt, pair.max_disparity)
    tiles = [(pair.left, "left"), (colorize_disparity(scored_gt, top), "ground truth")]
    for name, disparity in outputs.items():
        scores = metrics[name]
        error = fill_holes_background(disparity) - scored_gt
        tiles.append((colorize_disparity(disparity, top),
                      f"{name}  EPE {scores['epe']:.2f}  bad-3 {scores['bad3']:.1f}%"))
        tiles.append((colorize_error(error, PANEL_ERROR_MAX),
                      f"{name} |error| 0-{PANEL_ERROR_MAX:g} px (dense)"))
    labelled = [_label(_fit(image).copy(), text) for image, text in tiles]
    rows = [np.hstack(labelled[i:i + 2]) for i in range(0, len(labelled), 2)]
    return np.vstack(rows)


def synthetic_pairs(count: int, height: int, width: int, max_disparity: float,
                    jpeg_quality: int | None = None) -> Iterator[PairRecord]:
    """Held-out synthetic pairs from casstereo_core.data.heldout_set as PairRecords (both views
    JPEG-compressed at ``jpeg_quality`` if given)."""
    from .data import heldout_set

    for index, sample in enumerate(heldout_set(count, height, width, max_disparity, jpeg_quality=jpeg_quality)):
        yield PairRecord(f"synthetic-{index:03d}-seed{sample.seed}", sample.left, sample.right,
                         np.asarray(sample.disparity, dtype=np.float32), float(max_disparity))


def rescale_pair(item: PairRecord | SkippedPair, scale: float) -> PairRecord | SkippedPair:
    """Resize a pair by `scale`: images by area/linear, ground truth by nearest, disparities scaled."""
    if isinstance(item, SkippedPair) or scale == 1.0:
        return item
    height, width = item.disparity.shape
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    ratio = size[0] / width
    interpolation = cv2.INTER_AREA if scale < 1.0 else cv2.INTER_LINEAR
    left = cv2.resize(item.left, size, interpolation=interpolation)
    right = cv2.resize(item.right, size, interpolation=interpolation)
    gt = cv2.resize(item.disparity, size, interpolation=cv2.INTER_NEAREST) * ratio
    bound = None if item.max_disparity is None else item.max_disparity * ratio
    return replace(item, left=left, right=right, disparity=gt.astype(np.float32),
                   max_disparity=bound)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `casstereo eval`."""
    parser.add_argument("--weights", type=Path, help="network weights (.safetensors)")
    parser.add_argument("--preset", help="network preset name")
    parser.add_argument("--synthetic", type=int, default=0, metavar="N",
                        help=f"evaluate N held-out synthetic pairs (max disparity "
                             f"{SYNTHETIC_MAX_DISPARITY:g})")
    parser.add_argument("--synthetic-size", default=f"{SYNTHETIC_WIDTH}x{SYNTHETIC_HEIGHT}",
                        metavar="WxH", help="size the held-out synthetic pairs are rendered at (the "
                                            "same seeds; object sizes are fractions of the image, "
                                            "the disparity range stays)")
    parser.add_argument("--synthetic-jpeg", type=int, default=None, metavar="QUALITY",
                        help="also score the held-out pairs with both views JPEG-compressed at this "
                             "quality, as a compressed image stream delivers them (a table of its own)")
    parser.add_argument("--data", type=Path, nargs="+", action="extend", metavar="DIR",
                        help="Middlebury 2014 or KITTI 2015 directory (repeatable)")
    parser.add_argument("--out", type=Path, default=Path("out/eval"),
                        help="output directory for eval.md, eval.json and panels/")
    parser.add_argument("--no-sgbm", action="store_true", help="skip the SGBM baseline")
    parser.add_argument("--scale", type=float, default=1.0,
                        help="resize every pair by this factor before evaluating")
    parser.add_argument("--network-scale", type=input_scale, default="auto", metavar="SCALE",
                        help="run the network at this factor of each pair's size (outputs stay at its "
                             "size); auto (the default): the factor at which the pair's max disparity "
                             "(Middlebury's ndisp, SGBM's range too; 192 for KITTI and the synthetic "
                             "set) fills the network's range, at most 1.5")
    parser.add_argument("--device", default="cpu", help="torch device for the network")
    parser.add_argument("--backend", default="torch", choices=list(BACKENDS), help="inference engine of the network")
    parser.add_argument("--precision", default="fp32", choices=list(PRECISIONS),
                        help="the network's precision (int8: backend openvino)")
    parser.add_argument("--sgbm-fusion", action="store_true",
                        help="score the network with the SGBM fusion (SGBM's disparity where the learned "
                             "selector prefers it)")
    parser.add_argument("--propagation", action="store_true",
                        help="score the network with the census propagation at depth edges")
    parser.add_argument("--plane-fit", action="store_true",
                        help="score the network with the plane fitting in textureless segments")


def _prefixed(prefix: str, items: Iterable[PairRecord | SkippedPair]
              ) -> Iterator[PairRecord | SkippedPair]:
    """Items with their names prefixed by their source, so sources never clash."""
    for item in items:
        yield replace(item, name=f"{prefix}/{item.name}")


def _build_methods(args: argparse.Namespace) -> dict[str, Any]:
    """The network estimator and, unless --no-sgbm, the SGBM baseline."""
    from . import StereoEstimator
    from .estimator import Configured

    if args.weights is not None and not Path(args.weights).is_file():
        raise FileNotFoundError(f"weights file not found: {args.weights}")
    estimator = StereoEstimator.from_pretrained(weights=args.weights, preset=args.preset, device=args.device,
                                                backend=args.backend, precision=args.precision)
    methods: dict[str, Any] = {NETWORK_NAME: Configured(estimator, args.network_scale, args.propagation,
                                                          args.plane_fit, args.sgbm_fusion)}
    if not args.no_sgbm:
        methods[SGBM_NAME] = SGBM()
    return methods


def run(args: argparse.Namespace) -> int:
    """`casstereo eval`: write OUT/eval.md, OUT/eval.json, OUT/panels/; print a table per source.

    Returns 0, or 2 after a one-line `error: ...` on stderr for expected failures.
    """
    try:
        if args.scale <= 0:
            raise ValueError(f"--scale must be positive, got {args.scale}")
        from .bench import parse_size

        sources = default_sources(args.synthetic, args.data or [], parse_size(args.synthetic_size),
                                  args.synthetic_jpeg)
        if not sources:
            raise ValueError("nothing to evaluate: give --synthetic N and/or --data DIR")
        methods = _build_methods(args)
        panel_dir = Path(args.out) / "panels"
        panel_dir.mkdir(parents=True, exist_ok=True)
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    reports = evaluate_sources(methods, sources, panel_dir, scale=args.scale)
    with signals_deferred():  # a Ctrl-C here waits, so both files or neither are new
        write_bytes_atomic(Path(args.out) / "eval.md",
                           sources_markdown(reports, network_settings(methods[NETWORK_NAME])).encode())
        write_bytes_atomic(Path(args.out) / "eval.json", sources_json(reports).encode())
    print(sources_summary(reports))
    if not any(report.pairs for report in reports.values()):
        skipped = sum(len(report.skipped) for report in reports.values())
        print(f"error: no pair could be evaluated ({skipped} skipped)", file=sys.stderr)
        return 2
    return 0

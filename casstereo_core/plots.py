"""Line charts drawn with OpenCV (no plotting library): benchmark growth curves, training curves."""
from __future__ import annotations

import cv2
import numpy as np

Series = dict[str, list[tuple[float, float]]]

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_LEFT, _BOTTOM_MARGIN, _RIGHT_MARGIN, _TOP = 60, 40, 20, 30


def series_colours(count: int) -> list[tuple[int, int, int]]:
    """``count`` RGB colours spread over the turbo colour map."""
    levels = np.uint8([[int(255 * i / max(1, count - 1)) for i in range(count)]])
    return [tuple(int(c) for c in bgr[::-1]) for bgr in cv2.applyColorMap(levels, cv2.COLORMAP_TURBO)[0]]


def _span(values: list[float], from_zero: bool) -> tuple[float, float]:
    low, high = (0.0 if from_zero else min(values)), max(values)
    return (low, high) if high > low else (low, low + 1.0)


def _label(value: float) -> str:
    return f"{value:.0f}" if abs(value) >= 100 else f"{value:.3g}"


def line_chart(title: str, series: Series, x_label: str, from_zero: bool = True,
               height: int = 360, width: int = 520) -> np.ndarray:
    """HxWx3 uint8 RGB panel: a line with dots per named series (in the legend's colour), the
    axes spanning the points (from 0 with ``from_zero``), labelled at their ends."""
    canvas = np.full((height, width, 3), 255, np.uint8)
    x0, y0, x1, y1 = _LEFT, height - _BOTTOM_MARGIN, width - _RIGHT_MARGIN, _TOP
    cv2.line(canvas, (x0, y0), (x1, y0), (0, 0, 0), 1)
    cv2.line(canvas, (x0, y0), (x0, y1), (0, 0, 0), 1)
    cv2.putText(canvas, title, (x0, 20), _FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    points = [p for pts in series.values() for p in pts]
    if not points:
        return canvas
    (xa, xb), (ya, yb) = _span([p[0] for p in points], from_zero), _span([p[1] for p in points], from_zero)

    def at(p: tuple[float, float]) -> tuple[int, int]:
        x = x0 + (x1 - x0) * (p[0] - xa) / (xb - xa)
        return int(round(x)), int(round(y0 - (y0 - y1) * (p[1] - ya) / (yb - ya)))

    for text, origin in ((_label(yb), (5, y1 + 5)), (_label(ya), (5, y0)), (_label(xa), (x0, y0 + 15)),
                         (f"{_label(xb)} {x_label}", (x1 - 90, y0 + 30))):
        cv2.putText(canvas, text, origin, _FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for i, ((name, pts), colour) in enumerate(zip(series.items(), series_colours(len(series)))):
        pts = sorted(pts)
        for a, b in zip(pts, pts[1:]):
            cv2.line(canvas, at(a), at(b), colour, 2, cv2.LINE_AA)
        if len(pts) < 60:
            for p in pts:
                cv2.circle(canvas, at(p), 3, colour, -1)
        cv2.putText(canvas, name, (x0 + 10, y1 + 15 + 15 * i), _FONT, 0.4, colour, 1, cv2.LINE_AA)
    return canvas

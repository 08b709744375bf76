"""Training logs side by side, step for step: a PNG of their curves and a table at common steps.

    python scripts/compare_logs.py NAME=LOG.csv NAME=LOG.csv ... [--out out/compare_logs.png]
                                   [--every 1000]

Each LOG is a `casstereo train` log.csv. Its training columns (EPE, bad-2) are the run's moving
average over recent batches, so runs on the same recipe and seeds compare at the same step;
its validation columns are comparable only where both runs validated on the same pairs with
the same renderer. The table gives each run's row nearest to every multiple of ``--every``
(its step in brackets), and the PNG plots training EPE and bad-2 of all runs against the step.
"""
from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

from casstereo_core.imageio import write_png
from casstereo_core.plots import line_chart

REQUIRED = ("step", "epe", "bad2")


def read_log(path: Path) -> list[dict[str, float]]:
    """The log's rows with a step, as floats (columns left empty are absent)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    missing = [column for column in REQUIRED if not rows or column not in rows[0]]
    if missing:
        raise ValueError(f"{path}: not a training log with rows (no {', '.join(missing)} column)")
    try:
        return [{key: float(value) for key, value in row.items() if key and value} for row in rows]
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None


def nearest(rows: list[dict[str, float]], step: float) -> dict[str, float]:
    """The row whose step is closest to ``step``."""
    return min(rows, key=lambda row: abs(row["step"] - step))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("logs", nargs="+", metavar="NAME=LOG.csv")
    parser.add_argument("--out", type=Path, default=Path("out/compare_logs.png"))
    parser.add_argument("--every", type=int, default=1000, help="table rows at multiples of this step")
    args = parser.parse_args()
    runs: dict[str, list[dict[str, float]]] = {}
    try:
        for spec in args.logs:
            name, sep, path = spec.partition("=")
            if not sep or not name or not path:
                raise ValueError(f"{spec}: give each log as NAME=PATH")
            runs[name] = read_log(Path(path))
    except (OSError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    last = min(max(row["step"] for row in rows) for rows in runs.values())
    print("| step | " + " | ".join(f"{name} {column}" for name in runs for column in ("epe", "bad2")) + " |")
    print("| ---: |" + " ---: |" * (2 * len(runs)))
    for target in range(args.every, int(last) + 1, args.every):
        cells = []
        for rows in runs.values():
            row = nearest(rows, target)
            cells += [f"{row['epe']:.2f} ({row['step']:.0f})", f"{row['bad2']:.1f}"]
        print(f"| {target} | " + " | ".join(cells) + " |")
    panels = [line_chart(title, {name: [(row["step"], row[column]) for row in rows if column in row]
                                 for name, rows in runs.items()}, "steps", from_zero=False)
              for title, column in (("training EPE (px)", "epe"), ("training bad-2 (%)", "bad2"))]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_png(args.out, np.hstack(panels))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

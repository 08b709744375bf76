"""Peak resident memory after each block of one forward pass of a preset, in this process.

    python scripts/peak_memory_by_block.py gwcnet_cas [--size 1280x720] [--threads 2]

Prints the process's peak RSS above its RSS once the model and images are loaded, after the
features of each view (inference runs them one at a time) and after each stage's cost
volume, regularisation and whole stage: where a network's activation peak comes from
(`casstereo bench` reports only the total). Run each preset in a
fresh process; the figures vary by some tens of MB from run to run.
"""
from __future__ import annotations

import argparse
import sys

import torch

from casstereo_core.bench import make_runner, parse_size, sample_pair
from casstereo_core.memory import baseline_mb, peak_resident_mb


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("preset")
    parser.add_argument("--size", default="1280x720", help="WxH")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    width, height = parse_size(args.size)
    left, right = sample_pair(width, height)
    estimator = make_runner(args.preset, "cpu", "fp32")
    model = estimator.model
    loaded = baseline_mb()
    rows: list[tuple[str, float]] = []

    def record(name: str):
        return lambda *_: rows.append((name, peak_resident_mb() - loaded))

    views = iter(("left", "right"))
    model.features.register_forward_hook(lambda *_: rows.append((f"{next(views)} view's features",
                                                                 peak_resident_mb() - loaded)))
    for k, stage in enumerate(model.stages, start=1):
        stage.regularization.register_forward_pre_hook(record(f"stage{k} volume"))
        stage.regularization.register_forward_hook(record(f"stage{k} regularization"))
        stage.register_forward_hook(record(f"stage{k}"))
    estimator.predict(left, right)
    print(f"| {args.preset} {width}x{height}, after | peak above loaded (MB) |\n|---|---:|")
    print("\n".join(f"| {name} | {mb:.0f} |" for name, mb in rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The `casstereo` command line: the ROS-free subcommands (infer, info, export, quantize, eval, train,
bench, profile)."""
from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path

from .backends import BACKENDS, PRECISIONS
from .presets import PresetError
from .scaling import input_scale


class CliError(Exception):
    """An expected failure: reported as one line, exit status 2."""


def _add_model_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--weights", help="weights file (default: the shipped weights of --preset)")
    parser.add_argument("--preset", help="preset name (default: the shipped default)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or auto (default: cpu)")
    parser.add_argument("--precision", default="fp32", choices=list(PRECISIONS),
                        help="fp16: CUDA; int8: backend openvino, after casstereo quantize")
    parser.add_argument("--backend", default="torch", choices=list(BACKENDS),
                        help="inference engine (onnxruntime, openvino: CPU)")


def load_estimator(args: argparse.Namespace):
    """The estimator the model arguments name (trained weights only)."""
    from .estimator import StereoEstimator
    return StereoEstimator.from_pretrained(weights=args.weights, preset=args.preset,
                                           device=args.device, precision=args.precision,
                                           backend=args.backend)


def cmd_infer(args: argparse.Namespace) -> int:
    """Disparity of one pair: PFM or KITTI 16-bit PNG, plus a colourised PNG beside it."""
    from .imageio import colorize_disparity, read_image, write_kitti_png, write_pfm, write_png
    out = Path(args.output)
    if out.suffix.lower() not in (".pfm", ".png"):
        raise CliError(f"output {out} must end in .pfm or .png")
    if not out.parent.is_dir():
        raise CliError(f"output folder {out.parent} does not exist")
    left, right = read_image(args.left), read_image(args.right)
    estimator = load_estimator(args)
    result = estimator.predict(left, right, max_disparity=args.max_disparity, scale=args.scale,
                               propagation=args.propagation, plane_fit=args.plane_fit, sgbm_fusion=args.sgbm_fusion)
    if out.suffix.lower() == ".pfm":
        write_pfm(out, result.disparity)
    else:
        write_kitti_png(out, result.disparity)
    color = out.with_name(out.stem + ".color.png")
    write_png(color, colorize_disparity(result.disparity, args.max_disparity))
    timings = ", ".join(f"{k} {v:.0f} ms" for k, v in result.timings_ms.items())
    print(f"wrote {out} and {color} ({timings})")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    """Print a weights file's preset and provenance."""
    from .weights import read_weights
    tensors, preset, metadata = read_weights(args.weights)
    count = sum(t.numel() for t in tensors.values())
    print(f"file: {args.weights}")
    print(f"preset: {preset.name} ({preset.description})")
    print(f"parameters: {count:,} in {len(tensors)} tensors")
    for key in sorted(metadata):
        if key in ("format", "preset"):
            continue
        value = metadata[key]
        try:
            value = json.dumps(json.loads(value), indent=2, sort_keys=True)
        except (json.JSONDecodeError, TypeError):
            pass
        print(f"{key}: {value}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """Write the network as ONNX (dynamic height and width, max_disparity an input)."""
    from .estimator import StereoEstimator
    from .export import export_onnx
    out = Path(args.output)
    if not out.parent.is_dir():
        raise CliError(f"output folder {out.parent} does not exist")
    estimator = StereoEstimator.from_pretrained(weights=args.weights, preset=args.preset)
    metadata = {**estimator.metadata, "weights": str(estimator.source)}
    metadata.pop("preset", None)
    export_onnx(estimator.model, out, metadata)
    print(f"wrote {out} (preset {estimator.preset.name}; inputs left, right: 1x3xHxW float in [0, 1], "
          f"H and W multiples of {estimator.preset.input_multiple}; max_disparity: scalar px)")
    return 0


def cmd_quantize(args: argparse.Namespace) -> int:
    """Write the int8 OpenVINO graph of a weights file beside it (NAME.int8.xml and .bin)."""
    from .estimator import StereoEstimator
    from .quantization import int8_graph_path, quantize
    if importlib.util.find_spec("nncf") is None:  # only this command needs it
        raise CliError("casstereo quantize needs the nncf package: pip install nncf==3.4.0")
    estimator = StereoEstimator.from_pretrained(weights=args.weights, preset=args.preset)
    weights = Path(estimator.source)
    out = quantize(estimator.model, weights, int8_graph_path(weights), args.pairs)
    print(f"wrote {out} and {out.with_suffix('.bin').name} (int8 convolutions, {args.pairs} calibration "
          f"pairs): run it with backend openvino, precision int8")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="casstereo", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    infer = sub.add_parser("infer", help="disparity of one rectified pair")
    infer.add_argument("left")
    infer.add_argument("right")
    infer.add_argument("-o", "--output", required=True, help="OUT.pfm or OUT.png (KITTI uint16, x256)")
    infer.add_argument("--max-disparity", type=float, default=None)
    infer.add_argument("--scale", type=input_scale, default=1.0,
                       help="run the network at this resolution factor; auto: the factor at which "
                            "--max-disparity fills the network's range (at most 1.5)")
    infer.add_argument("--sgbm-fusion", action="store_true",
                       help="take SGBM's disparity where the learned selector prefers it")
    infer.add_argument("--propagation", action="store_true", help="census propagation at depth edges")
    infer.add_argument("--plane-fit", action="store_true", help="plane fitting in textureless segments")
    _add_model_arguments(infer)
    infer.set_defaults(func=cmd_infer)

    info = sub.add_parser("info", help="print a weights file's preset and provenance")
    info.add_argument("weights")
    info.set_defaults(func=cmd_info)

    export = sub.add_parser("export", help="write the network as ONNX")
    export.add_argument("-o", "--output", required=True, help="OUT.onnx")
    export.add_argument("--weights", help="weights file (default: the shipped weights of --preset)")
    export.add_argument("--preset", help="preset name (default: the shipped default)")
    export.set_defaults(func=cmd_export)

    quant = sub.add_parser("quantize", help="write the int8 OpenVINO graph of a weights file beside it")
    quant.add_argument("--weights", help="weights file (default: the shipped weights of --preset)")
    quant.add_argument("--preset", help="preset name (default: the shipped default)")
    quant.add_argument("--pairs", type=int, default=24, help="calibration pairs (default: 24)")
    quant.set_defaults(func=cmd_quantize)

    from . import bench, evaluate, profile, train
    ev = sub.add_parser("eval", help="accuracy against ground truth, beside tuned SGBM")
    evaluate.add_arguments(ev)
    ev.set_defaults(func=evaluate.run)
    tr = sub.add_parser("train", help="train a preset on procedural stereo scenes")
    train.add_arguments(tr)
    tr.set_defaults(func=train.run)
    be = sub.add_parser("bench", help="peak memory and latency of presets and SGBM against resolution")
    bench.add_arguments(be)
    be.set_defaults(func=bench.run)
    pr = sub.add_parser("profile", help="GFLOP and time per network block (features, volumes, regularisation)")
    profile.add_arguments(pr)
    pr.set_defaults(func=profile.run)
    return parser


def dispatch(parser: argparse.ArgumentParser, argv: list[str] | None) -> int:
    """Parse and run a subcommand; expected failures are one `error:` line and status 2."""
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (CliError, PresetError, ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def main(argv: list[str] | None = None) -> int:
    return dispatch(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())

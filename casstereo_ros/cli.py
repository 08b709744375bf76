"""The `casstereo` command: casstereo_core's subcommands plus the ROS-side `replay`, `demo`
and `bench-node`.

casstereo_core's own command line (`python -m casstereo_core.cli`) never imports rclpy;
this wrapper adds the subcommands that need ROS messages.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from casstereo_core import cli as core_cli

from . import bench_node, replay

DEMO_BAG = "synthetic_rgb"


def _bag_path(name: str) -> Path:
    """A sample bag: from the source tree, or from the installed share directory."""
    local = Path(__file__).resolve().parents[1] / "bags" / name
    if local.is_dir():
        return local
    from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
    try:
        return Path(get_package_share_directory("casstereo_ros")) / "bags" / name
    except PackageNotFoundError:
        return local


def cmd_demo(args: argparse.Namespace) -> int:
    """Replay the sample bag through the shipped model: OUT (bag), OUT_panel.png, summary."""
    out = Path(args.out)
    replay_args = argparse.Namespace(
        input=_bag_path(DEMO_BAG), output=out, params=args.params, namespace="", gt_topic="gt/disparity",
        overwrite=True, copy_inputs=False, compress=False, panel=out.with_name(out.name + "_panel.png"),
        live=False, rate=1.0, clock=False)
    return replay.run(replay_args)


def build_parser() -> argparse.ArgumentParser:
    parser = core_cli.build_parser()
    parser.description = __doc__
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    rp = sub.add_parser("replay", help="a recorded bag through stereo_node's pipeline into an output bag")
    replay.add_arguments(rp)
    rp.set_defaults(func=replay.run)
    demo = sub.add_parser("demo", help="replay the sample bag through the shipped model (out/demo)")
    demo.add_argument("--out", default="out/demo", help="output bag; the panel goes to OUT_panel.png")
    demo.add_argument("--params", type=Path, help="stereo_node parameter file (default: the defaults)")
    demo.set_defaults(func=cmd_demo)
    bn = sub.add_parser("bench-node", help="stereo_node's per-frame cost beyond the network, over DDS")
    bench_node.add_arguments(bn)
    bn.set_defaults(func=bench_node.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    return core_cli.dispatch(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())

"""Write the Middlebury 2006 "Aloe" pair that Debian's opencv-doc package ships as a
Middlebury-2014 scene folder, at half size by default.

    python scripts/export_aloe.py [OUT_DIR (out/aloe)] [--deb opencv-doc_*.deb] [--factor 2]

The package's examples/data holds aloeL.jpg, aloeR.jpg (1282x1110) and aloeGT.png (the left
view's disparity in pixels, 0 where unknown). Without --deb the package is fetched with
`apt-get download opencv-doc` into a temporary folder. At --factor 2 (641x555, disparities
up to about 105 px) the scene is the size of the real scenes the training issue's bar names.
Views are reduced by area averaging; a reduced ground-truth pixel is the mean of its
factor x factor block divided by the factor, and unknown where any pixel of the block is
unknown or the block spans more than one full-size pixel of disparity (a depth edge).

It is a real rectified pair with ground truth: test data only, never used for training,
textures or tuning. The scene folder is written under a temporary name and renamed when
complete.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

import cv2
import numpy as np

from casstereo_core.realdata import write_middlebury_scene

MEMBERS = {"left": "aloeL.jpg", "right": "aloeR.jpg", "truth": "aloeGT.png"}
DATA = "./usr/share/doc/opencv-doc/examples/data/"
EDGE_SPAN = 1.0  # full-size px: a block whose known disparities spread further straddles an edge


def download_deb(folder: Path) -> Path:
    """Fetch opencv-doc's .deb into ``folder`` with apt-get; returns its path."""
    result = subprocess.run(["apt-get", "download", "opencv-doc"], cwd=folder, capture_output=True, text=True)
    debs = sorted(folder.glob("opencv-doc_*.deb"))
    if result.returncode != 0 or not debs:
        reason = (result.stderr.strip().splitlines() or ["no package fetched"])[-1]
        raise RuntimeError(f"apt-get download opencv-doc failed: {reason}")
    return debs[0]


def read_members(deb: Path) -> dict[str, np.ndarray]:
    """The three images from the package's data tree, decoded (views RGB uint8, truth uint8)."""
    wanted = {DATA + name: key for key, name in MEMBERS.items()}
    found: dict[str, np.ndarray] = {}
    with subprocess.Popen(["dpkg-deb", "--fsys-tarfile", str(deb)], stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE) as tree:
        try:
            with tarfile.open(fileobj=tree.stdout, mode="r|") as archive:
                for member in archive:
                    key = wanted.get(member.name)
                    if key is not None:
                        data = np.frombuffer(archive.extractfile(member).read(), np.uint8)
                        image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
                        if image is None:
                            raise RuntimeError(f"{deb}: {member.name} is not a readable image")
                        found[key] = image if key == "truth" else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        except tarfile.TarError:
            pass  # dpkg-deb's exit status and message say why
        while tree.stdout.read(1 << 20):  # the rest of the tree, so that dpkg-deb ends normally
            pass
        status = tree.wait()
        message = tree.stderr.read().decode(errors="replace").strip()
    if status != 0:
        reason = (message.splitlines() or ["dpkg-deb failed"])[-1]
        raise RuntimeError(f"{deb}: not a readable .deb ({reason})")
    missing = sorted(set(MEMBERS) - set(found))
    if missing:
        raise RuntimeError(f"{deb}: no {', '.join(MEMBERS[k] for k in missing)} under {DATA}")
    return found


def reduce_truth(truth: np.ndarray, factor: int) -> np.ndarray:
    """Full-size disparity H x W (0 unknown) -> H/f x W/f float32 in reduced pixels, inf unknown."""
    h, w = truth.shape[0] // factor, truth.shape[1] // factor
    blocks = truth[:h * factor, :w * factor].astype(np.float32).reshape(h, factor, w, factor)
    known = (blocks > 0).all(axis=(1, 3))
    span = blocks.max(axis=(1, 3)) - blocks.min(axis=(1, 3))
    mean = blocks.mean(axis=(1, 3)) / factor
    return np.where(known & (span <= EDGE_SPAN), mean, np.inf).astype(np.float32)


def write_scene(out: Path, name: str, images: dict[str, np.ndarray], factor: int) -> None:
    """Write OUT/NAME/{im0.png, im1.png, disp0.pfm, calib.txt}, complete or not at all."""
    truth = reduce_truth(images["truth"], factor)
    h, w = truth.shape
    views = [cv2.resize(images[k][:h * factor, :w * factor], (w, h), interpolation=cv2.INTER_AREA)
             for k in ("left", "right")]
    scene = out / name
    ndisp = write_middlebury_scene(scene, views[0], views[1], truth)
    unknown = 100.0 * float(np.mean(~np.isfinite(truth)))
    print(f"wrote {scene} ({w}x{h}, ndisp {ndisp}, {unknown:.1f} % of the ground truth unknown)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", nargs="?", type=Path, default=Path("out/aloe"))
    parser.add_argument("--deb", type=Path, help="opencv-doc_*.deb (default: apt-get download it)")
    parser.add_argument("--factor", type=int, default=2, choices=(1, 2, 3),
                        help="reduce the full-size pair by this factor (default 2)")
    args = parser.parse_args(argv)
    try:
        with tempfile.TemporaryDirectory(prefix="casstereo-aloe-") as folder:
            deb = args.deb or download_deb(Path(folder))
            images = read_members(deb)
        name = {1: "aloe_full", 2: "aloe", 3: "aloe_third"}[args.factor]
        write_scene(args.out, name, images, args.factor)
    except (OSError, RuntimeError) as error:
        print(f"export_aloe: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""scripts/export_aloe.py: the Aloe pair from an opencv-doc .deb as a scene `casstereo eval` reads."""

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from casstereo_core.imageio import read_image
from casstereo_core.realdata import iter_pairs

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "export_aloe.py"
pytestmark = pytest.mark.skipif(shutil.which("dpkg-deb") is None, reason="needs dpkg-deb")


def _run(*args: object) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True,
                          timeout=120)


def _package(tmp_path: Path, truth: np.ndarray, with_right: bool = True) -> Path:
    """A .deb laid out as opencv-doc: its examples/data holds the pair and the ground truth."""
    root = tmp_path / "pkg"
    data = root / "usr/share/doc/opencv-doc/examples/data"
    data.mkdir(parents=True)
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, truth.shape + (3,), dtype=np.uint8)
    cv2.imwrite(str(data / "aloeL.jpg"), left)
    if with_right:
        cv2.imwrite(str(data / "aloeR.jpg"), np.roll(left, -4, axis=1))
    cv2.imwrite(str(data / "aloeGT.png"), truth)
    (root / "DEBIAN").mkdir()
    (root / "DEBIAN/control").write_text("Package: opencv-doc\nVersion: 1.0\nArchitecture: all\n"
                                         "Maintainer: test <t@example.org>\nDescription: test\n")
    deb = tmp_path / "opencv-doc_1.0_all.deb"
    subprocess.run(["dpkg-deb", "--root-owner-group", "--build", str(root), str(deb)], check=True,
                   capture_output=True)
    return deb


def test_half_size_scene_averages_blocks_and_drops_unknown_and_edge_blocks(tmp_path: Path):
    truth = np.full((40, 60), 40, np.uint8)
    truth[:, 30:] = 41       # a one-pixel step within a block: still one surface
    truth[:, 45:] = 80       # a step inside blocks 22 (columns 44, 45): a depth edge
    truth[10, 10] = 0        # unknown
    out = tmp_path / "out"
    done = _run(out, "--deb", _package(tmp_path, truth))
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in out.iterdir()) == ["aloe"]  # no partial folder left
    [pair] = list(iter_pairs(out))
    assert pair.left.shape == (20, 30, 3) and pair.disparity.shape == (20, 30)
    assert pair.max_disparity == 64  # ndisp from the reduced range: 40 px -> ceil(40 / 16 + 1) * 16
    d = pair.disparity
    assert d[0, 0] == 20.0 and d[0, 15] == 20.5 and d[0, 23] == 40.0
    assert np.isnan(d[5, 5]) and np.isnan(d[0, 22])           # the unknown pixel's and the edge's blocks
    assert np.isfinite(d).sum() == 20 * 30 - 1 - 20
    full = cv2.cvtColor(cv2.imread(str(tmp_path / "pkg/usr/share/doc/opencv-doc/examples/data/aloeL.jpg")),
                        cv2.COLOR_BGR2RGB).astype(np.float32)
    expected = full.reshape(20, 2, 30, 2, 3).mean(axis=(1, 3))
    assert np.abs(read_image(out / "aloe" / "im0.png").astype(np.float32) - expected).max() <= 1.0


def test_a_package_without_the_pair_is_a_one_line_error_and_writes_nothing(tmp_path: Path):
    deb = _package(tmp_path, np.full((8, 8), 10, np.uint8), with_right=False)
    done = _run(tmp_path / "out", "--deb", deb)
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert done.stderr.strip() == f"export_aloe: {deb}: no aloeR.jpg under ./usr/share/doc/opencv-doc/examples/data/"
    assert not (tmp_path / "out").exists()
    data = tmp_path / "pkg/usr/share/doc/opencv-doc/examples/data"
    (data / "aloeR.jpg").write_bytes(b"not an image")
    subprocess.run(["dpkg-deb", "--root-owner-group", "--build", str(tmp_path / "pkg"), str(deb)], check=True,
                   capture_output=True)
    done = _run(tmp_path / "out", "--deb", deb)
    assert done.returncode == 1 and done.stderr.strip() == (
        f"export_aloe: {deb}: ./usr/share/doc/opencv-doc/examples/data/aloeR.jpg is not a readable image")
    broken = tmp_path / "broken.deb"
    broken.write_bytes(b"not a package")
    done = _run(tmp_path / "out", "--deb", broken)
    assert done.returncode == 1 and done.stderr.startswith(f"export_aloe: {broken}: not a readable .deb")
    assert len(done.stderr.strip().splitlines()) == 1

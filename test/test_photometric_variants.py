"""scripts/photometric_variants.py: altered copies of Middlebury pairs that `casstereo eval` reads."""

import subprocess
import sys
from pathlib import Path

import numpy as np

from casstereo_core.imageio import read_image, read_pfm
from casstereo_core.realdata import iter_pairs
from test_evaluate import textured_pair, write_test_scene

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "photometric_variants.py"
VARIANTS = {"gain0.7", "gamma1.4", "white_balance", "blur1", "noise4", "jpeg60"}


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True,
                          timeout=120)


def test_each_variant_alters_the_views_it_names_and_keeps_the_ground_truth(tmp_path: Path):
    source = tmp_path / "mb"
    write_test_scene(source / "Alpha", textured_pair("Alpha", 48, 96, 12, 1), ndisp=40)
    left, right = read_image(source / "Alpha" / "im0.png"), read_image(source / "Alpha" / "im1.png")
    done = _run(source, tmp_path / "out", "--seed", 3)
    assert done.returncode == 0, done.stderr
    assert {p.name for p in (tmp_path / "out").iterdir()} == VARIANTS  # no partial folder left
    for name in VARIANTS:
        pair = tmp_path / "out" / name / "Alpha"
        np.testing.assert_array_equal(read_pfm(pair / "disp0GT.pfm"), read_pfm(source / "Alpha" / "disp0GT.pfm"))
        assert (pair / "calib.txt").read_text() == (source / "Alpha" / "calib.txt").read_text()
        new_left, new_right = read_image(pair / "im0.png"), read_image(pair / "im1.png")
        assert new_left.shape == left.shape and new_right.dtype == np.uint8
        assert not np.array_equal(new_right, right)
        assert np.array_equal(new_left, left) == (name not in {"noise4", "jpeg60"})
    darker = read_image(tmp_path / "out" / "gain0.7" / "Alpha" / "im1.png").astype(float)
    assert abs(darker.mean() / right.mean() - 0.7) < 0.01
    records = list(iter_pairs(tmp_path / "out" / "blur1"))
    assert [r.name for r in records] == ["Alpha"] and records[0].max_disparity == 40


def test_a_folder_without_pairs_is_one_error_line(tmp_path: Path):
    (tmp_path / "empty").mkdir()
    done = _run(tmp_path / "empty", tmp_path / "out")
    assert done.returncode == 2 and done.stderr.strip() == f"error: no pair folder (im0.png and im1.png) in {tmp_path / 'empty'}"
    missing = _run(tmp_path / "nothing", tmp_path / "out")
    assert missing.returncode == 2 and "Traceback" not in missing.stderr and "is not a folder" in missing.stderr


def test_an_unreadable_image_is_one_error_line_and_leaves_no_partial_folder(tmp_path: Path):
    source = tmp_path / "mb"
    write_test_scene(source / "Alpha", textured_pair("Alpha", 48, 96, 12, 1))
    write_test_scene(source / "Beta", textured_pair("Beta", 48, 96, 12, 2))
    (source / "Beta" / "im1.png").write_bytes(b"garbage")
    done = _run(source, tmp_path / "out")
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert done.stderr.strip() == f"error: {source / 'Beta'}: im0.png and im1.png must be readable 8-bit mono or colour images"
    assert list((tmp_path / "out").iterdir()) == []

"""imageio: PFM, KITTI PNG, colour maps, atomic PNG writes, Middlebury calib."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from casstereo_core.imageio import (colorize_disparity, colorize_error, read_image,
                                    read_kitti_png, read_middlebury_calib, read_pfm,
                                    write_kitti_png, write_pfm, write_png)


def test_pfm_round_trip_grey_keeps_values_and_inf(tmp_path: Path) -> None:
    array = np.arange(12, dtype=np.float32).reshape(3, 4) * 0.25
    array[1, 2] = np.inf
    write_pfm(tmp_path / "d.pfm", array)
    back = read_pfm(tmp_path / "d.pfm")
    assert back.dtype == np.float32 and back.shape == (3, 4)
    np.testing.assert_array_equal(back, array)


def test_pfm_round_trip_colour(tmp_path: Path) -> None:
    array = np.random.default_rng(0).normal(size=(5, 7, 3)).astype(np.float32)
    write_pfm(tmp_path / "c.pfm", array)
    np.testing.assert_array_equal(read_pfm(tmp_path / "c.pfm"), array)


def test_pfm_stores_rows_bottom_to_top_little_endian(tmp_path: Path) -> None:
    array = np.array([[1, 2], [3, 4], [5, 6]], dtype=np.float32)
    write_pfm(tmp_path / "d.pfm", array)
    data = (tmp_path / "d.pfm").read_bytes()
    assert data.startswith(b"Pf\n2 3\n-1.0\n")
    stored = np.frombuffer(data[len(b"Pf\n2 3\n-1.0\n"):], dtype="<f4")
    np.testing.assert_array_equal(stored, [5, 6, 3, 4, 1, 2])


def test_pfm_big_endian_positive_scale(tmp_path: Path) -> None:
    rows_bottom_up = np.array([[7.5, 8.5, 9.5], [1.5, 2.5, 3.5]], dtype=">f4")
    (tmp_path / "be.pfm").write_bytes(b"Pf\n3 2\n1.0\n" + rows_bottom_up.tobytes())
    np.testing.assert_array_equal(read_pfm(tmp_path / "be.pfm"),
                                  [[1.5, 2.5, 3.5], [7.5, 8.5, 9.5]])


def test_pfm_rejects_bad_header_and_truncated_data(tmp_path: Path) -> None:
    (tmp_path / "bad.pfm").write_bytes(b"P6\n2 2\n255\n" + bytes(12))
    with pytest.raises(ValueError, match="bad.pfm"):
        read_pfm(tmp_path / "bad.pfm")
    (tmp_path / "short.pfm").write_bytes(b"Pf\n2 2\n-1.0\n" + bytes(8))
    with pytest.raises(ValueError, match="truncated"):
        read_pfm(tmp_path / "short.pfm")


def test_kitti_png_round_trip_to_1_256_px(tmp_path: Path) -> None:
    disparity = np.random.default_rng(1).uniform(0.01, 250.0, size=(6, 9)).astype(np.float32)
    disparity[0, 0] = np.nan
    disparity[0, 1] = -3.0
    disparity[0, 2] = 1000.0
    write_kitti_png(tmp_path / "d.png", disparity)
    raw = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    assert raw[0, 0] == 0 and raw[0, 1] == 0 and raw[0, 2] == 65535
    back = read_kitti_png(tmp_path / "d.png")
    assert back.dtype == np.float32
    assert np.isnan(back[0, 0]) and np.isnan(back[0, 1])
    assert back[0, 2] == pytest.approx(65535 / 256)
    ok = np.ones_like(disparity, dtype=bool)
    ok[0, :3] = False
    assert np.abs(back[ok] - disparity[ok]).max() <= 0.5 / 256 + 1e-6


def test_read_kitti_png_rejects_8_bit(tmp_path: Path) -> None:
    write_png(tmp_path / "eight.png", np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match="16-bit"):
        read_kitti_png(tmp_path / "eight.png")


def test_write_png_read_image_keeps_rgb_order(tmp_path: Path) -> None:
    rgb = np.zeros((4, 5, 3), np.uint8)
    rgb[..., 0] = 200
    rgb[..., 2] = 30
    write_png(tmp_path / "x.png", rgb)
    np.testing.assert_array_equal(read_image(tmp_path / "x.png"), rgb)
    bgr = cv2.imread(str(tmp_path / "x.png"))
    assert bgr[0, 0, 2] == 200


def test_read_image_grey_becomes_three_channels(tmp_path: Path) -> None:
    write_png(tmp_path / "g.png", np.full((3, 3), 77, np.uint8))
    image = read_image(tmp_path / "g.png")
    assert image.shape == (3, 3, 3) and (image == 77).all()


def test_read_image_unreadable_or_missing_names_file(tmp_path: Path) -> None:
    (tmp_path / "junk.png").write_bytes(b"not an image")
    with pytest.raises(ValueError, match="junk.png"):
        read_image(tmp_path / "junk.png")
    with pytest.raises(ValueError, match="absent.png"):
        read_image(tmp_path / "absent.png")


def test_write_png_is_atomic_and_replaces(tmp_path: Path) -> None:
    target = tmp_path / "p.png"
    write_png(target, np.zeros((2, 2, 3), np.uint8))
    write_png(target, np.full((2, 2, 3), 9, np.uint8))
    assert (read_image(target) == 9).all()
    with pytest.raises(ValueError):
        write_png(target, np.zeros((2, 2, 4), np.float32))
    assert (read_image(target) == 9).all()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.png"]


def test_colorize_disparity_scale_and_invalid_black() -> None:
    disparity = np.array([[0.0, 5.0, 10.0, 20.0, np.nan]], dtype=np.float32)
    rgb = colorize_disparity(disparity, max_disparity=10.0)
    assert rgb.shape == (1, 5, 3) and rgb.dtype == np.uint8
    assert (rgb[0, 4] == 0).all()
    np.testing.assert_array_equal(rgb[0, 2], rgb[0, 3])
    assert not np.array_equal(rgb[0, 0], rgb[0, 2])
    top = cv2.applyColorMap(np.array([[255]], np.uint8), cv2.COLORMAP_TURBO)[0, 0, ::-1]
    np.testing.assert_array_equal(rgb[0, 2], top)


def test_colorize_disparity_robust_default_scale() -> None:
    disparity = np.linspace(0, 100, 1000, dtype=np.float32).reshape(10, 100)
    disparity[0, 0] = 1e6
    rgb = colorize_disparity(disparity)
    assert len({tuple(c) for c in rgb.reshape(-1, 3)}) > 100


def test_colorize_error_black_without_ground_truth() -> None:
    error = np.array([[0.0, -3.0, 3.0, 10.0, np.nan]], dtype=np.float32)
    rgb = colorize_error(error, max_error=3.0)
    assert (rgb[0, 4] == 0).all()
    np.testing.assert_array_equal(rgb[0, 1], rgb[0, 2])
    np.testing.assert_array_equal(rgb[0, 2], rgb[0, 3])


def test_read_middlebury_calib(tmp_path: Path) -> None:
    (tmp_path / "calib.txt").write_text(
        "cam0=[3997.684 0 1176.728; 0 3997.684 1011.728; 0 0 1]\n"
        "cam1=[3997.684 0 1307.839; 0 3997.684 1011.728; 0 0 1]\n"
        "doffs=131.111\nbaseline=193.001\nwidth=2964\nheight=1988\nndisp=280\n"
        "isint=0\nvmin=31\nvmax=257\ndyavg=0.918\ndymax=1.516\n")
    calib = read_middlebury_calib(tmp_path / "calib.txt")
    assert calib["cam0"].shape == (3, 3) and calib["cam0"][0, 2] == pytest.approx(1176.728)
    assert calib["cam1"][0, 2] == pytest.approx(1307.839)
    assert calib["doffs"] == pytest.approx(131.111)
    assert calib["baseline"] == pytest.approx(193.001)
    assert (calib["width"], calib["height"], calib["ndisp"]) == (2964, 1988, 280)
    assert (calib["vmin"], calib["vmax"], calib["isint"]) == (31, 257, 0)

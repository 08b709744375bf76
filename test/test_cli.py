"""`casstereo infer` and `casstereo info` on real files; errors are one line, exit 2."""
import numpy as np
import pytest

from casstereo_core import StereoEstimator
from casstereo_core.cli import main
from casstereo_core.imageio import read_image, read_kitti_png, read_pfm, write_png
from casstereo_core.weights import save_weights


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (64, 96, 3), dtype=np.uint8)
    write_png(root / "l.png", left)
    write_png(root / "r.png", np.roll(left, -3, axis=1))
    est = StereoEstimator.from_preset("light_cas")
    save_weights(root / "w.safetensors", est.model.state_dict(), est.preset,
                 {"recipe": {"lr": 0.001}, "hardware": "test"})
    return root, est


def test_infer_pfm_and_png(files):
    root, est = files
    expected = est.predict(read_image(root / "l.png"), read_image(root / "r.png")).disparity
    for name in ("d.pfm", "d.png"):
        out = root / name
        assert main(["infer", str(root / "l.png"), str(root / "r.png"), "-o", str(out),
                     "--weights", str(root / "w.safetensors")]) == 0
        got = read_pfm(out) if name.endswith("pfm") else read_kitti_png(out)
        assert got.shape == (64, 96)
        assert np.nanmax(np.abs(got - expected)) <= (1e-5 if name.endswith("pfm") else 1 / 512 + 1e-5)
        assert read_image(root / (out.stem + ".color.png")).shape == (64, 96, 3)


def test_infer_auto_scale_fills_the_range(files):
    root, est = files
    left, right = read_image(root / "l.png"), read_image(root / "r.png")
    expected = est.predict(left, right, max_disparity=64.0, scale=1.5).disparity
    out = root / "auto.pfm"
    assert main(["infer", str(root / "l.png"), str(root / "r.png"), "-o", str(out), "--scale", "auto",
                 "--max-disparity", "64", "--weights", str(root / "w.safetensors")]) == 0
    assert np.nanmax(np.abs(read_pfm(out) - expected)) <= 1e-5


def test_info_prints_provenance(files, capsys):
    root, _ = files
    assert main(["info", str(root / "w.safetensors")]) == 0
    out = capsys.readouterr().out
    assert "preset: light_cas" in out and "hardware: test" in out and '"lr": 0.001' in out


@pytest.mark.parametrize("argv, message", [
    (["infer", "{root}/missing.png", "{root}/r.png", "-o", "{root}/x.pfm", "--weights", "{root}/w.safetensors"],
     "missing.png"),
    (["infer", "{root}/l.png", "{root}/r.png", "-o", "{root}/x.jpg", "--weights", "{root}/w.safetensors"],
     "must end in .pfm or .png"),
    (["infer", "{root}/l.png", "{root}/r.png", "-o", "{root}/x.pfm", "--weights", "{root}/nope.safetensors"],
     "weights file not found"),
    (["info", "{root}/l.png"], "not a readable safetensors file"),
])
def test_errors_are_one_line(files, capsys, argv, message):
    root, _ = files
    assert main([a.format(root=root) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and err.count("\n") == 1

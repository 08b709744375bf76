"""realdata loaders, evaluate_pairs with SGBM, the report and `casstereo eval`."""

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from casstereo_core import realdata
from casstereo_core.evaluate import (add_arguments, evaluate_pairs, rescale_pair, run,
                                     synthetic_pairs)
from casstereo_core.imageio import read_image, write_kitti_png, write_pfm, write_png
from casstereo_core.metrics import stereo_metrics
from casstereo_core.progress import progress
from casstereo_core.realdata import (PairRecord, SkippedPair, count_pairs, detect_layout,
                                     iter_pairs)
from casstereo_core.sgbm import SGBM

CALIB = ("cam0=[100 0 40; 0 100 24; 0 0 1]\ncam1=[100 0 40; 0 100 24; 0 0 1]\n"
         "doffs=0\nbaseline=100\nwidth=96\nheight=48\nndisp={ndisp}\nvmin=5\nvmax=30\n")


def textured_pair(name: str, height: int, width: int, disparity: int, seed: int,
                  max_disparity: float | None = None) -> PairRecord:
    """A fronto-parallel textured pair with a few unknown ground-truth pixels."""
    noise = np.random.default_rng(seed).integers(0, 256, (height, width + disparity, 3))
    texture = cv2.GaussianBlur(noise.astype(np.uint8), (0, 0), 1.0)
    gt = np.full((height, width), disparity, np.float32)
    gt[:3, :5] = np.nan
    return PairRecord(name, np.ascontiguousarray(texture[:, :width]),
                      np.ascontiguousarray(texture[:, disparity:disparity + width]), gt,
                      max_disparity)


def write_test_scene(directory: Path, pair: PairRecord, ndisp: int = 32,
                     gt_name: str = "disp0GT.pfm") -> None:
    """Write a pair as a Middlebury 2014 scene (unknown ground truth stored as inf)."""
    directory.mkdir(parents=True)
    write_png(directory / "im0.png", pair.left)
    write_png(directory / "im1.png", pair.right)
    write_pfm(directory / gt_name, np.nan_to_num(pair.disparity, nan=np.inf))
    (directory / "calib.txt").write_text(CALIB.format(ndisp=ndisp))


@pytest.fixture
def middlebury(tmp_path: Path) -> Path:
    root = tmp_path / "mb"
    write_test_scene(root / "Alpha", textured_pair("Alpha", 48, 96, 12, 1), ndisp=40)
    write_test_scene(root / "Beta", textured_pair("Beta", 48, 96, 20, 2), gt_name="disp0.pfm")
    write_test_scene(root / "Missing", textured_pair("Missing", 48, 96, 9, 3))
    (root / "Missing" / "im1.png").unlink()
    write_test_scene(root / "Resized", textured_pair("Resized", 48, 96, 9, 4))
    write_pfm(root / "Resized" / "disp0GT.pfm", np.ones((24, 48), np.float32))
    write_test_scene(root / "Corrupt", textured_pair("Corrupt", 48, 96, 9, 5))
    (root / "Corrupt" / "im0.png").write_bytes(b"garbage")
    (root / "notes").mkdir()
    return root


@pytest.fixture
def kitti(tmp_path: Path) -> Path:
    root = tmp_path / "kitti"
    for folder in ("image_2", "image_3", "disp_occ_0"):
        (root / folder).mkdir(parents=True)
    for index, disparity in enumerate((10, 14)):
        pair = textured_pair(f"{index:06d}", 40, 96, disparity, 10 + index)
        write_png(root / "image_2" / f"{index:06d}_10.png", pair.left)
        write_png(root / "image_3" / f"{index:06d}_10.png", pair.right)
        if index == 0:
            write_kitti_png(root / "disp_occ_0" / f"{index:06d}_10.png", pair.disparity)
    write_png(root / "image_2" / "000000_11.png", pair.left)
    return root


def test_middlebury_layout_loads_good_and_names_bad_scenes(middlebury: Path) -> None:
    assert detect_layout(middlebury) == "middlebury"
    assert count_pairs(middlebury) == 5
    items = {item.name: item for item in iter_pairs(middlebury)}
    assert sorted(items) == ["Alpha", "Beta", "Corrupt", "Missing", "Resized"]
    alpha, beta = items["Alpha"], items["Beta"]
    assert isinstance(alpha, PairRecord) and isinstance(beta, PairRecord)
    assert alpha.left.shape == (48, 96, 3) and alpha.left.dtype == np.uint8
    assert alpha.disparity.dtype == np.float32 and np.isnan(alpha.disparity[0, 0])
    assert np.nanmax(alpha.disparity) == 12.0
    assert alpha.max_disparity == 40.0 and beta.max_disparity == 32.0
    np.testing.assert_array_equal(alpha.left, read_image(middlebury / "Alpha" / "im0.png"))
    reasons = {name: item.reason for name, item in items.items() if isinstance(item, SkippedPair)}
    assert "im1.png" in reasons["Missing"]
    assert "48x24" in reasons["Resized"] and "96x48" in reasons["Resized"]
    assert "im0.png" in reasons["Corrupt"]


def test_single_middlebury_scene_as_root(middlebury: Path) -> None:
    items = list(iter_pairs(middlebury / "Alpha"))
    assert len(items) == 1 and isinstance(items[0], PairRecord) and items[0].name == "Alpha"


def test_a_written_scene_reads_back_and_replaces_an_older_one_whole(tmp_path: Path) -> None:
    pair = textured_pair("Beta", 40, 80, 9, 2)
    truth = pair.disparity.copy()
    truth[3, 4] = np.inf
    (tmp_path / "Beta").mkdir()
    (tmp_path / "Beta" / "stale.txt").write_text("from an older export")
    assert realdata.write_middlebury_scene(tmp_path / "Beta", pair.left, pair.right, truth) == 32  # 9+16 -> 32
    assert sorted(p.name for p in tmp_path.iterdir()) == ["Beta"]  # no partial folder left
    assert sorted(p.name for p in (tmp_path / "Beta").iterdir()) == ["calib.txt", "disp0.pfm", "im0.png", "im1.png"]
    [record] = list(iter_pairs(tmp_path))
    np.testing.assert_array_equal(record.left, pair.left)
    np.testing.assert_array_equal(record.right, pair.right)
    assert np.isnan(record.disparity[3, 4]) and record.max_disparity == 32
    assert np.array_equal(np.isfinite(record.disparity), np.isfinite(truth))


def test_a_scene_with_no_known_disparity_is_refused_and_nothing_written(tmp_path: Path) -> None:
    pair = textured_pair("Gamma", 40, 80, 9, 2)
    unknown = np.full(pair.disparity.shape, np.nan, np.float32)
    with pytest.raises(ValueError, match="Gamma: the ground truth has no known disparity"):
        realdata.write_middlebury_scene(tmp_path / "Gamma", pair.left, pair.right, unknown)
    assert list(tmp_path.iterdir()) == []


def test_kitti_layout(kitti: Path) -> None:
    assert detect_layout(kitti) == "kitti"
    assert count_pairs(kitti) == 2
    items = list(iter_pairs(kitti))
    assert [item.name for item in items] == ["000000_10", "000001_10"]
    good, missing = items
    assert isinstance(good, PairRecord) and good.disparity.shape == (40, 96)
    assert np.nanmax(np.abs(good.disparity - 10.0)) == 0.0 and np.isnan(good.disparity[0, 0])
    assert isinstance(missing, SkippedPair) and "disp_occ_0/000001_10.png" in missing.reason


def test_unknown_layout_and_missing_root_raise(tmp_path: Path) -> None:
    (tmp_path / "empty" / "sub").mkdir(parents=True)
    with pytest.raises(ValueError, match="empty"):
        iter_pairs(tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match="nowhere"):
        iter_pairs(tmp_path / "nowhere")


def test_evaluate_pairs_matches_direct_metrics_and_writes_panels(tmp_path: Path) -> None:
    pairs = [textured_pair("a", 48, 128, 11, 21), SkippedPair("broken", "missing im1.png"),
             textured_pair("b/c", 48, 128, 17, 22)]
    sgbm = SGBM(num_disparities=32)
    report = evaluate_pairs({"SGBM": sgbm}, pairs, tmp_path / "panels", show_progress=False)
    assert report.pairs == ["a", "b/c"]
    assert report.skipped == [SkippedPair("broken", "missing im1.png")]
    direct = [stereo_metrics(sgbm.predict(p.left, p.right).disparity, p.disparity)
              for p in (pairs[0], pairs[2])]
    rows = report.per_pair["SGBM"]
    for (name, metrics), expected in zip(rows, direct):
        assert {k: metrics[k] for k in expected} == pytest.approx(expected)
        assert metrics["time_ms"] > 0
    predictions = np.vstack([sgbm.predict(p.left, p.right).disparity for p in (pairs[0], pairs[2])])
    overall = stereo_metrics(predictions, np.vstack([pairs[0].disparity, pairs[2].disparity]))
    assert {k: report.overall["SGBM"][k] for k in overall} == pytest.approx(overall)
    assert report.overall["SGBM"]["time_ms"] > 0
    assert [p.name for p in report.panels] == ["a.png", "b_c.png"]
    panel = read_image(report.panels[0])
    assert panel.shape == (2 * 48, 2 * 128, 3)
    assert sorted(p.name for p in (tmp_path / "panels").iterdir()) == ["a.png", "b_c.png"]


def test_pair_bound_reaches_methods_that_take_it() -> None:
    pair = textured_pair("far", 48, 160, 40, 31, max_disparity=60.0)
    report = evaluate_pairs({"SGBM": SGBM(num_disparities=16)}, [pair], None, show_progress=False)
    assert report.overall["SGBM"]["bad3"] < 2.0
    assert report.panels == []


def test_report_markdown_and_json(tmp_path: Path) -> None:
    pairs = [textured_pair("a", 32, 96, 7, 41), SkippedPair("gone", "missing calib.txt")]
    report = evaluate_pairs({"SGBM": SGBM(num_disparities=16)}, pairs, None, show_progress=False)
    markdown = report.to_markdown()
    header = ("| method | EPE | bad-1 (%) | bad-2 (%) | bad-3 (%) | D1 (%) | density (%) "
              "| time (ms) |")
    assert header in markdown
    assert f"| SGBM | {report.overall['SGBM']['epe']:.3f} |" in markdown
    assert "dense" in report.note() and "background" in report.note()
    assert "1 pair skipped: gone (missing calib.txt)" in markdown
    assert "## Per pair: SGBM" in markdown and "| a |" in markdown
    document = json.loads(report.to_json())
    assert document["skipped"] == [{"name": "gone", "reason": "missing calib.txt"}]
    assert document["methods"]["SGBM"]["overall"]["epe"] == pytest.approx(
        report.overall["SGBM"]["epe"])
    assert document["methods"]["SGBM"]["pairs"][0]["name"] == "a"


def test_empty_report_writes_nan_as_null() -> None:
    report = evaluate_pairs({"SGBM": SGBM()}, [SkippedPair("x", "why")], None, show_progress=False)
    assert json.loads(report.to_json())["methods"]["SGBM"]["overall"]["epe"] is None
    assert "n/a" in report.to_markdown()


def test_rescale_pair_scales_disparity() -> None:
    pair = textured_pair("s", 40, 80, 10, 51, max_disparity=32.0)
    half = rescale_pair(pair, 0.5)
    assert half.left.shape == (20, 40, 3) and half.disparity.shape == (20, 40)
    assert np.nanmax(half.disparity) == 5.0 and half.max_disparity == 16.0
    assert rescale_pair(pair, 1.0) is pair


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(list(argv))


def test_arguments() -> None:
    args = parse("--data", "a", "b", "--data", "c", "--no-sgbm", "--scale", "0.5")
    assert [str(p) for p in args.data] == ["a", "b", "c"]
    assert args.no_sgbm and args.scale == 0.5 and args.synthetic == 0 and args.device == "cpu"
    assert args.synthetic_size == "512x256"


@pytest.mark.parametrize("argv, message", [
    (("--data", "{tmp}/nowhere"), "nowhere"),
    (("--data", "{tmp}"), "neither"),
    ((), "nothing to evaluate"),
    (("--synthetic", "1", "--scale", "0"), "--scale"),
    (("--synthetic", "1", "--synthetic-size", "48x256"), "--synthetic-size 48x256"),
    (("--synthetic", "1", "--synthetic-size", "wide"), "'wide'"),
    (("--synthetic", "1", "--synthetic-jpeg", "101"), "--synthetic-jpeg 101: a JPEG quality"),
    (("--data", "{mb}", "--synthetic-jpeg", "60"), "give --synthetic N as well"),
    (("--data", "{mb}", "--weights", "{tmp}/absent.safetensors"), "absent.safetensors"),
])
def test_run_expected_failures(tmp_path: Path, middlebury: Path, capsys: pytest.CaptureFixture,
                               argv: tuple, message: str) -> None:
    args = parse(*(a.format(tmp=tmp_path / "x", mb=middlebury) for a in argv), "--out",
                 str(tmp_path / "out"))
    (tmp_path / "x").mkdir()
    assert run(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and message in err and "\n" not in err


@pytest.fixture(scope="module")
def weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained light_cas network saved as a weights file."""
    from casstereo_core import StereoEstimator
    from casstereo_core.weights import save_weights

    estimator = StereoEstimator.from_preset("light_cas")
    path = tmp_path_factory.mktemp("weights") / "net.safetensors"
    save_weights(path, estimator.model.state_dict(), estimator.preset, {"recipe": "test"})
    return path


def test_run_end_to_end_with_saved_weights(tmp_path: Path, middlebury: Path, weights: Path,
                                           capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "out"
    args = parse("--weights", str(weights), "--data", str(middlebury), "--out", str(out))
    assert run(args) == 0
    printed = capsys.readouterr().out
    assert "| casstereo |" in printed and "| SGBM |" in printed
    document = json.loads((out / "eval.json").read_text())
    assert list(document["sources"]) == ["real: mb"]
    assert document["sources"]["real: mb"]["pairs"] == ["mb/Alpha", "mb/Beta"]
    assert len(document["sources"]["real: mb"]["skipped"]) == 3
    assert "3 pairs skipped" in (out / "eval.md").read_text()
    assert (f"casstereo: {weights} (preset light_cas), input scale auto (the factor at which each pair's "
            "range fills the network's, at most 1.5), SGBM fusion off, census propagation off, plane fitting off.") in (out / "eval.md").read_text()
    assert sorted(p.name for p in (out / "panels").iterdir()) == ["mb_Alpha.png", "mb_Beta.png"]
    assert read_image(out / "panels" / "mb_Alpha.png").shape == (3 * 48, 2 * 96, 3)


def test_propagation_option_scores_the_network_with_it(tmp_path: Path, middlebury: Path, weights: Path,
                                                      capsys: pytest.CaptureFixture) -> None:
    from casstereo_core.evaluate import NETWORK_NAME, _build_methods, _takes_max_disparity
    args = parse("--weights", str(weights), "--data", str(middlebury), "--out", str(tmp_path / "out"),
                 "--no-sgbm", "--propagation")
    network = _build_methods(args)[NETWORK_NAME]
    assert network.propagation and _takes_max_disparity(network)  # the pair's bound still reaches it
    assert run(args) == 0 and "| casstereo |" in capsys.readouterr().out
    assert not parse("--data", "a").propagation


def test_auto_network_scale_fills_the_networks_range_with_each_pairs(weights: Path) -> None:
    """--network-scale auto (the default) runs the network at range_fill_scale of each pair's bound
    (Middlebury's ndisp): 1.5 for a pair of ndisp 40, 1 for the 192 px synthetic pairs."""
    from casstereo_core.evaluate import NETWORK_NAME, _build_methods
    network = _build_methods(parse("--weights", str(weights), "--no-sgbm", "--data", "a"))[NETWORK_NAME]
    assert network.scale == "auto" and not network.propagation
    near = textured_pair("near", 64, 128, 12, 41, max_disparity=40.0)
    far = next(synthetic_pairs(1, 64, 128, 192.0))
    report = evaluate_pairs({"casstereo": network}, [near, far], None, show_progress=False)
    for (name, metrics), pair, scale in zip(report.per_pair["casstereo"], (near, far), (1.5, 1.0)):
        out = network.estimator.predict(pair.left, pair.right, max_disparity=pair.max_disparity, scale=scale)
        expected = stereo_metrics(out.disparity, pair.disparity)
        assert {k: metrics[k] for k in expected} == pytest.approx(expected), name
    assert parse("--network-scale", "0.5").network_scale == 0.5


def test_run_scores_each_source_in_its_own_table(tmp_path: Path, middlebury: Path,
                                                kitti: Path, weights: Path,
                                                capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "out"
    args = parse("--weights", str(weights), "--data", str(middlebury), str(kitti), "--out",
                 str(out))
    assert run(args) == 0
    printed = capsys.readouterr().out
    assert printed.index("## real: mb") < printed.index("## real: kitti")
    sources = json.loads((out / "eval.json").read_text())["sources"]
    assert list(sources) == ["real: mb", "real: kitti"]
    assert sources["real: kitti"]["pairs"] == ["kitti/000000_10"]
    assert sources["real: kitti"]["skipped"][0]["name"] == "kitti/000001_10"
    alone = evaluate_pairs({"SGBM": SGBM()}, iter_pairs(kitti), None, show_progress=False)
    assert sources["real: kitti"]["methods"]["SGBM"]["overall"]["epe"] == pytest.approx(
        alone.overall["SGBM"]["epe"])
    markdown = (out / "eval.md").read_text()
    assert markdown.startswith("# Evaluation") and "### Per pair: casstereo" in markdown
    assert sorted(p.name for p in (out / "panels").iterdir()) == [
        "kitti_000000_10.png", "mb_Alpha.png", "mb_Beta.png"]


def test_run_with_every_pair_skipped_fails_after_writing_the_report(
        tmp_path: Path, middlebury: Path, weights: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "out"
    args = parse("--weights", str(weights), "--data", str(middlebury / "Missing"), "--out",
                 str(out), "--no-sgbm")
    assert run(args) == 2
    assert "error: no pair could be evaluated (1 skipped)" in capsys.readouterr().err
    assert "Missing (missing im1.png)" in (out / "eval.md").read_text()


def test_ctrl_c_while_the_report_is_written_leaves_both_files(
        tmp_path: Path, middlebury: Path, weights: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A SIGINT that lands between eval.md and eval.json waits until both are written, then
    interrupts (the CLI's exit 130)."""
    import os
    import signal

    import casstereo_core.evaluate as evaluate

    write = evaluate.write_bytes_atomic
    written: list[str] = []

    def write_then_interrupt(path: Path, data: bytes) -> None:
        write(path, data)
        written.append(path.name)
        if len(written) == 1:
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(evaluate, "write_bytes_atomic", write_then_interrupt)
    out = tmp_path / "out"
    args = parse("--weights", str(weights), "--data", str(middlebury / "Alpha"), "--out", str(out), "--no-sgbm")
    with pytest.raises(KeyboardInterrupt):
        run(args)
    assert written == ["eval.md", "eval.json"]
    assert json.loads((out / "eval.json").read_text())["sources"]


def test_progress_passes_items_through() -> None:
    assert list(progress(range(4), desc="t", unit="x", disable=True)) == [0, 1, 2, 3]
    with progress(total=3, desc="t") as bar:
        bar.update(3)
        assert bar.n == 3


def test_synthetic_pairs_from_heldout_set() -> None:
    pairs = list(synthetic_pairs(2, 64, 128, 32))
    assert len(pairs) == 2 and len({p.name for p in pairs}) == 2
    for pair in pairs:
        assert pair.left.shape == (64, 128, 3) and pair.disparity.shape == (64, 128)
        assert pair.max_disparity == 32.0


def test_synthetic_jpeg_scores_the_compressed_pairs_in_a_table_of_their_own(
        tmp_path: Path, weights: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "out"
    args = parse("--weights", str(weights), "--synthetic", "1", "--synthetic-size", "160x96",
                 "--synthetic-jpeg", "40", "--out", str(out))
    assert run(args) == 0
    printed = capsys.readouterr().out
    assert "## heldout synthetic (1 pair, 160x96)" in printed
    assert "## heldout synthetic (1 pair, 160x96, JPEG quality 40)" in printed
    sources = json.loads((out / "eval.json").read_text())["sources"]
    clean, compressed = (sources[t]["methods"]["SGBM"]["overall"] for t in (
        "heldout synthetic (1 pair, 160x96)", "heldout synthetic (1 pair, 160x96, JPEG quality 40)"))
    assert clean["epe"] != compressed["epe"]
    assert len(list((out / "panels").iterdir())) == 2


def test_run_renders_the_synthetic_set_at_the_size_asked(tmp_path: Path, weights: Path,
                                                         capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "out"
    args = parse("--weights", str(weights), "--synthetic", "1", "--synthetic-size", "160x96",
                 "--no-sgbm", "--out", str(out))
    assert run(args) == 0
    assert "## heldout synthetic (1 pair, 160x96)" in capsys.readouterr().out
    panel = read_image(next((out / "panels").iterdir()))
    assert panel.shape == (2 * 96, 2 * 160, 3)


def test_the_network_runs_in_the_backend_and_precision_asked_for(tmp_path: Path) -> None:
    from casstereo_core.evaluate import NETWORK_NAME, _build_methods, network_settings
    args = parse("--synthetic", "1", "--out", str(tmp_path), "--backend", "openvino", "--precision", "int8")
    network = _build_methods(args)[NETWORK_NAME]
    assert network.estimator.backend.name == "openvino" and network.estimator.precision == "int8"
    assert network_settings(network).endswith("Backend openvino, precision int8.")

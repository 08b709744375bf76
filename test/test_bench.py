"""`casstereo bench`: fresh-process measurements, the table with ratios, accuracy, JSON and
the plot; `casstereo bench-node`: the real node's overhead over DDS."""
import json

import pytest

from casstereo_core.bench import MIN_RISE_MB
from casstereo_core.cli import main
from casstereo_core.imageio import read_image


def test_bench_writes_table_json_and_plot(tmp_path, capsys):
    out = tmp_path / "bench"
    methods = "light_cas,light_cas:onnxruntime,light_cas@0.5,sgbm,nope"
    assert main(["bench", "--sizes", "160x96", "--methods", methods,
                 "--repeats", "2", "--warmup", "0", "--accuracy-pairs", "1", "--threads", "2",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    report = json.loads((out / "bench.json").read_text())
    ok = {r["method"]: r for r in report["results"] if "error" not in r}
    assert set(ok) == {"light_cas", "light_cas:onnxruntime", "light_cas@0.5", "sgbm"}
    assert ok["light_cas"]["peak_mb"] > ok["light_cas"]["inference_mb"] >= 0
    assert {"features", "stage1", "stage3", "total"} <= set(ok["light_cas"]["timings_ms"])
    assert {"network", "total"} <= set(ok["light_cas:onnxruntime"]["timings_ms"])
    failed = next(r for r in report["results"] if r["method"] == "nope")
    assert "unknown preset 'nope'" in failed["error"]
    assert "| light_cas | 160x96 |" in printed and "failed: " in printed
    # trained methods are scored on the held-out set, the backends alike; nothing else is
    scores = report["accuracy"]
    assert scores["nope"] is None and scores["sgbm"]["epe"] > 0
    assert abs(scores["light_cas"]["epe"] - scores["light_cas:onnxruntime"]["epe"]) < 0.05
    assert "| light_cas:onnxruntime |" in printed.split("Held-out synthetic accuracy")[1]
    assert scores["light_cas@0.5"]["epe"] != scores["light_cas"]["epe"]  # the network ran at half size
    assert read_image(out / "bench.png").shape[2] == 3


def timed(tmp_path, capsys, size, methods):
    """The printed table and the JSON results of a short timing-only bench run."""
    out = tmp_path / "bench"
    assert main(["bench", "--sizes", size, "--methods", methods, "--repeats", "2", "--warmup", "0",
                 "--accuracy-pairs", "0", "--threads", "2", "--out", str(out)]) == 0
    return capsys.readouterr().out, json.loads((out / "bench.json").read_text())["results"]


def test_default_preset_is_timed_beside_sgbm_at_640x480(tmp_path, capsys):
    printed, (method, sgbm) = timed(tmp_path, capsys, "640x480", "light_cas:openvino@0.25,sgbm")
    assert method["beside"]["method"] == "sgbm" and method["beside"]["ms"] > 0 and "beside" not in sgbm
    assert method["beside"]["own_ms"] == method["timings_ms"]["total"]["median"]
    ratio = method["timings_ms"]["total"]["median"] / method["beside"]["ms"]
    rise = f"{method['inference_mb'] / sgbm['inference_mb']:.2f}" if sgbm["inference_mb"] >= MIN_RISE_MB else "-"
    assert f"| light_cas:openvino@0.25 / sgbm | 640x480 | {rise} | " in printed
    assert printed.split("| light_cas:openvino@0.25 / sgbm | 640x480 |")[1].split("\n")[0].endswith(f" {ratio:.2f} |")
    assert "SGBM timed on the same frame after each run" in printed


def test_a_cascade_is_timed_beside_its_single_volume_after_its_memory_is_read(tmp_path, capsys):
    printed, (cascade, single) = timed(tmp_path, capsys, "160x96", "gwcnet_cas,gwcnet")
    paired = cascade["beside"]
    assert paired["method"] == "gwcnet" and paired["ms"] > 0 and paired["own_ms"] > 0 and "beside" not in single
    # the ratio is the alternation's, not the two processes' medians
    row = printed.split("| gwcnet_cas / gwcnet | 160x96 |")[1].split("\n")[0]
    assert row.endswith(f" {paired['own_ms'] / paired['ms']:.2f} |")
    rise = single["inference_mb"]
    assert row.split("|")[0].strip() == (f"{cascade['inference_mb'] / rise:.2f}" if rise >= MIN_RISE_MB else "-")
    assert "the two alternate frame by frame in the cascade's process" in printed


def test_bench_node_reports_overhead_beyond_predict(tmp_path, capsys, monkeypatch):
    from ros_helpers import domain_id

    from casstereo_ros.cli import main as ros_main
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain_id()))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    assert ros_main(["bench-node", "--size", "160x96", "--frames", "3", "--out", str(tmp_path)]) == 0
    table = capsys.readouterr().out
    rows = {line.split("|")[1].strip(): line for line in table.splitlines() if line.startswith("| ")}
    assert {"decode", "encode", "publish", "overhead", "inference", "latency"} <= set(rows)
    overhead = float(rows["overhead"].split("|")[2])
    parts = sum(float(rows[s].split("|")[2]) for s in ("decode", "encode", "publish"))
    assert overhead > 0 and abs(overhead - parts) < 0.5
    assert (tmp_path / "bench_node.md").read_text().strip() == table.strip()


def test_profile_splits_flops_and_time_into_blocks(tmp_path, capsys):
    from casstereo_core.profile import blocks
    out = tmp_path / "profile"
    assert main(["profile", "--preset", "light_cas", "--size", "150x90", "--backends", "torch,openvino,openvino-int8",
                 "--repeats", "1", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    report = json.loads((out / "profile.json").read_text())
    assert report["size"] == [160, 96]  # rounded up to the input multiple
    assert set(report["gflop"]) == set(blocks(3)) == set(report["ms"]["torch"]) == set(report["ms"]["openvino"]) \
        == set(report["ms"]["openvino-int8"])
    # every block's convolutions are counted, the oneDNN 3D ones of the first stage included
    for block in ("features", "stage1 regularization", "stage2 regularization", "stage3 upsampler"):
        assert report["gflop"][block] > 0.01, block
    for backend in ("torch", "openvino", "openvino-int8"):
        times = report["ms"][backend]
        assert all(times[b] > 0 for b in blocks(3) if b != "other"), (backend, times)
    assert "| stage1 regularization |" in printed and "| **total** |" in printed
    assert (out / "profile.md").read_text() in printed
    assert main(["profile", "--backends", "tensorrt", "--out", str(out)]) == 2
    assert "unknown backend 'tensorrt'" in capsys.readouterr().err


def test_bench_variants_pick_backend_and_precision():
    from casstereo_core.bench import make_runner
    runner = make_runner("light_cas:openvino-bf16", "cpu", "fp32")
    assert runner.backend.name == "openvino" and runner.precision == "bf16"
    runner = make_runner("light_cas:openvino-int8", "cpu", "fp32")
    assert runner.backend.name == "openvino" and runner.precision == "int8"
    with pytest.raises(ValueError, match="unknown variant 'tensorrt' in 'light_cas:tensorrt'"):
        make_runner("light_cas:tensorrt", "cpu", "fp32")


def test_line_chart_draws_each_series_in_its_colour_across_its_span():
    import numpy as np

    from casstereo_core.plots import line_chart, series_colours
    chart = line_chart("t", {"a": [(0.0, 1.0), (2.0, 3.0)], "b": [(1.0, 5.0), (2.0, 5.0)]}, "x", from_zero=False)
    assert chart.shape == (360, 520, 3) and chart.dtype == np.uint8
    colour_a, colour_b = series_colours(2)
    assert colour_a != colour_b
    for colour in (colour_a, colour_b):
        assert (chart == colour).all(axis=2).sum() > 50
    ys_of_b = np.nonzero((chart == colour_b).all(axis=2)[:, 150:])[0]
    assert ys_of_b.min() < 40  # b holds the top of the span (5)
    empty = line_chart("t", {"a": []}, "x")
    assert empty.shape == (360, 520, 3)

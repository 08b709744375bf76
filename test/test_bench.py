"""`casstereo bench`: fresh-process measurements, the table with ratios, JSON and the plot."""
import json

from casstereo_core.cli import main
from casstereo_core.imageio import read_image


def test_bench_writes_table_json_and_plot(tmp_path, capsys):
    out = tmp_path / "bench"
    assert main(["bench", "--sizes", "160x96", "--methods", "light_cas,sgbm,nope", "--repeats", "2",
                 "--warmup", "0", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    results = json.loads((out / "bench.json").read_text())
    ok = {r["method"]: r for r in results if "error" not in r}
    assert set(ok) == {"light_cas", "sgbm"}
    assert ok["light_cas"]["peak_mb"] >= ok["light_cas"]["baseline_mb"] > 0
    assert {"features", "stage1", "stage3", "total"} <= set(ok["light_cas"]["timings_ms"])
    failed = next(r for r in results if r["method"] == "nope")
    assert "unknown preset 'nope'" in failed["error"]
    assert "| light_cas | 160x96 |" in printed and "failed: " in printed
    assert read_image(out / "bench.png").shape[2] == 3

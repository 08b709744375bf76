"""scripts/compare_logs.py: two training logs side by side at common steps, and their curves."""

import csv
import subprocess
import sys
from pathlib import Path

from casstereo_core.imageio import read_image
from casstereo_core.train import CSV_FIELDS

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "compare_logs.py"


def _run(*args: object) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True,
                          timeout=60)


def _write_log(path: Path, rows: list[tuple[int, float, float]]) -> Path:
    with open(path, "w", newline="") as f:
        log = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        log.writeheader()
        for step, epe, bad2 in rows:
            log.writerow({"step": step, "samples": 4 * step, "minutes": "1.0", "lr": "1e-3", "loss": "2.0",
                          "epe": epe, "bad2": bad2, "val_epe": "", "val_bad2": ""})
    return path


def test_table_takes_each_runs_row_nearest_each_step_and_the_png_is_written(tmp_path: Path):
    a = _write_log(tmp_path / "a.csv", [(90, 9.0, 50.0), (210, 8.0, 45.0), (290, 7.5, 44.0)])
    b = _write_log(tmp_path / "b.csv", [(110, 9.5, 52.0), (180, 8.5, 47.0), (420, 6.0, 40.0)])
    done = _run(f"first={a}", f"second={b}", "--every", 100, "--out", tmp_path / "cmp.png")
    assert done.returncode == 0, done.stderr
    rows = [line for line in done.stdout.splitlines() if line.startswith("| 1") or line.startswith("| 2")]
    assert rows == ["| 100 | 9.00 (90) | 50.0 | 9.50 (110) | 52.0 |",
                    "| 200 | 8.00 (210) | 45.0 | 8.50 (180) | 47.0 |"]  # up to the shorter run's last step
    panel = read_image(tmp_path / "cmp.png")
    assert panel.ndim == 3 and panel.shape[1] > panel.shape[0]


def test_a_file_that_is_not_a_training_log_is_one_line_naming_it(tmp_path: Path):
    good = _write_log(tmp_path / "a.csv", [(100, 9.0, 50.0)])
    other = tmp_path / "other.csv"
    other.write_text("name,value\nx,1\n")
    done = _run(f"a={good}", f"b={other}", "--out", tmp_path / "cmp.png")
    assert done.returncode == 2 and "Traceback" not in done.stderr
    expected = f"error: {other}: not a training log with rows (no step, epe, bad2 column)"
    assert done.stderr.strip().splitlines() == [expected]
    assert not (tmp_path / "cmp.png").exists()
    done = _run(str(good))
    assert done.returncode == 2 and "NAME=PATH" in done.stderr

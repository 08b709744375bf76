"""scripts/input_scale.py: input scales scored on tuning pairs of smaller ranges, at any size."""
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "input_scale.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=300)


def test_each_scale_the_range_allows_is_scored_and_the_auto_one_marked():
    done = _run("--pairs", "1", "--ranges", "96", "--scales", "1", "1.5", "--size", "256x128")
    assert done.returncode == 0, done.stderr
    assert "1 from seed" in done.stdout and "256x128" in done.stdout
    rows = [line.split("|")[1:-1] for line in done.stdout.splitlines() if line.startswith("| 96")]
    assert [r[1].strip() for r in rows] == ["1", "1.5 (auto)", "2"]  # 2: the scale that fills 192 px
    assert all(0.0 <= float(r[3]) <= 100.0 and float(r[2]) > 0.0 for r in rows)
    plants = _run("--pairs", "1", "--ranges", "96", "--scales", "1.5", "--size", "256x128", "--scenes", "foliage")
    assert plants.returncode == 0, plants.stderr
    assert "foliage scenes" in plants.stdout and "full scenes" in done.stdout
    bad = _run("--size", "256by128")
    assert bad.returncode == 2 and bad.stderr.strip() == "error: --size: size must look like 640x480, got '256by128'"

"""Choosing weights on the tuning pairs: scores, run folders, and the ship rule."""
import importlib.util
import shutil
from pathlib import Path

import numpy as np
import pytest

from casstereo_core.cascade import build_model
from casstereo_core.presets import load_preset
from casstereo_core.selection import candidate_weights, score_weights, tuning_pairs
from casstereo_core.weights import read_weights, save_weights, shipped_weights

ROOT = Path(__file__).resolve().parents[1]


def _ship_weights():
    spec = importlib.util.spec_from_file_location("ship_weights", ROOT / "scripts" / "ship_weights.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _untrained(path: Path, seed: int) -> Path:
    import torch
    torch.manual_seed(seed)
    preset = load_preset("light_cas")
    save_weights(path, build_model(preset).state_dict(), preset, {"steps": 0})
    return path


def test_trained_weights_score_better_than_untrained_on_the_tuning_pairs(tmp_path):
    trained, untrained = shipped_weights("light_cas"), _untrained(tmp_path / "random.safetensors", 0)
    scores = score_weights([untrained, trained], tuning_pairs(2))
    assert [s.weights for s in scores] == [trained, untrained]
    assert scores[0].bad2 < 60.0 < scores[1].bad2 and scores[0].epe < scores[1].epe


def test_a_run_folder_gives_its_snapshots_and_weights(tmp_path):
    run = tmp_path / "run"
    for name in ("snapshots/step_000002.safetensors", "snapshots/step_000001.safetensors", "model.safetensors"):
        (run / name).parent.mkdir(parents=True, exist_ok=True)
        (run / name).write_bytes(b"")
    loose = tmp_path / "loose.safetensors"
    loose.write_bytes(b"")
    assert candidate_weights([run, loose, loose]) == [
        run / "snapshots/step_000001.safetensors", run / "snapshots/step_000002.safetensors",
        run / "model.safetensors", loose]
    with pytest.raises(FileNotFoundError, match="no such weights file or run folder"):
        candidate_weights([tmp_path / "missing"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="holds no model.safetensors"):
        candidate_weights([tmp_path / "empty"])


def test_weights_ship_only_when_they_beat_the_current_file_on_the_tuning_pairs(tmp_path, capsys):
    ship = _ship_weights()
    current = tmp_path / "current.safetensors"
    shutil.copyfile(shipped_weights("light_cas"), current)
    before = current.read_bytes()
    loser = _untrained(tmp_path / "random.safetensors", 1)
    assert ship.main([str(loser), "--tuning", "2", "--into", str(current), "--out", str(tmp_path / "a")]) == 0
    assert "nothing shipped" in capsys.readouterr().out and current.read_bytes() == before

    run = tmp_path / "run"
    _untrained(run / "snapshots" / "step_000001.safetensors", 2)
    shutil.copyfile(shipped_weights("light_cas"), run / "model.safetensors")
    stale = _untrained(tmp_path / "stale.safetensors", 3)
    assert ship.main([str(run), "--tuning", "2", "--synthetic", "1", "--into", str(stale),
                      "--out", str(tmp_path / "b")]) == 0
    assert f"shipped {run / 'model.safetensors'} as {stale}" in capsys.readouterr().out
    metadata = read_weights(stale)[2]
    assert '"chosen_from": 2' in metadata["selection"] and '"tuning_pairs": 2' in metadata["selection"]
    assert "synthetic" in metadata["evaluation"] and (tmp_path / "b" / "eval.md").is_file()


def test_jpeg_tuning_pairs_are_the_pairs_then_their_compressed_copies():
    from casstereo_core.data.camera import jpeg_compress
    (plain,), pool = tuning_pairs(1), tuning_pairs(1, jpeg_quality=50)
    assert len(pool) == 2
    np.testing.assert_array_equal(pool[0].left, plain.left)
    np.testing.assert_array_equal(pool[1].left, jpeg_compress(plain.left, 50))
    np.testing.assert_array_equal(pool[1].disparity, plain.disparity)


def test_tuning_pairs_at_another_size_are_the_same_scenes_rendered_larger():
    small, large = tuning_pairs(2, 96.0), tuning_pairs(2, 96.0, size=(640, 480))
    assert [p.seed for p in large] == [p.seed for p in small]
    assert all(p.left.shape == (480, 640, 3) and p.disparity.shape == (480, 640) for p in large)
    assert all(np.nanmax(p.disparity) <= 96.0 + 1e-3 for p in large)
    assert not np.array_equal(large[0].disparity, large[1].disparity)


def test_shipping_chosen_with_compressed_pairs_records_and_reports_them(tmp_path, capsys):
    ship = _ship_weights()
    target = _untrained(tmp_path / "target.safetensors", 4)
    assert ship.main([str(shipped_weights("light_cas")), "--tuning", "1", "--jpeg-quality", "60", "--synthetic", "1",
                      "--into", str(target), "--out", str(tmp_path / "c")]) == 0
    assert "and the same 1 at JPEG quality 60" in capsys.readouterr().out
    metadata = read_weights(target)[2]
    assert '"jpeg_quality": 60' in metadata["selection"] and "--jpeg-quality 60" in metadata["evaluation"]
    assert "JPEG quality 60" in (tmp_path / "c" / "eval.md").read_text()
    assert ship.main([str(target), "--jpeg-quality", "0", "--into", str(tmp_path / "y.safetensors")]) == 2
    err = capsys.readouterr().err
    assert err == "error: --jpeg-quality 0: between 1 and 100\n"


def test_ship_weights_names_a_bad_candidate_in_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not safetensors")
    assert _ship_weights().main([str(bad), "--into", str(tmp_path / "x.safetensors")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {bad}") and err.count("\n") == 1

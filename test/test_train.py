"""`casstereo train`: real short runs, exact resume, checkpoint errors, interruption."""
import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from casstereo_core.cli import main
from casstereo_core.data import SCENE_SETS
from casstereo_core.train import add_arguments, data_workers

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["--crop", "64x128", "--batch", "1", "--val-pairs", "1", "--workers", "0", "--warmup", "2"]


def _train(out, *extra):
    return main(["train", "--out", str(out), *SMALL, *extra])


def test_resume_is_exact(tmp_path):
    assert _train(tmp_path / "a", "--stop-after", "4") == 0
    assert _train(tmp_path / "b", "--stop-after", "2") == 0
    assert _train(tmp_path / "b", "--stop-after", "2", "--resume") == 0
    a = load_file(str(tmp_path / "a" / "model.safetensors"))
    b = load_file(str(tmp_path / "b" / "model.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        assert torch.allclose(a[k], b[k], atol=1e-6), k
    log = (tmp_path / "b" / "log.csv").read_text().splitlines()
    assert log[0].startswith("step,") and log[-1].startswith("4,")


def test_refuses_to_overwrite_and_checks_checkpoint(tmp_path, capsys):
    assert _train(tmp_path, "--stop-after", "1") == 0
    assert _train(tmp_path, "--stop-after", "1") == 2
    assert "exists: pass --resume" in capsys.readouterr().err
    assert _train(tmp_path, "--stop-after", "1", "--resume", "--lr", "0.5") == 2
    assert "has lr=0.001, this run asks for 0.5" in capsys.readouterr().err
    assert _train(tmp_path, "--stop-after", "1", "--resume", "--scenes", "simple") == 2
    assert "has scenes='full', this run asks for 'simple'" in capsys.readouterr().err
    ckpt = tmp_path / "checkpoint.pt"
    ckpt.write_bytes(ckpt.read_bytes()[:5000])
    assert _train(tmp_path, "--stop-after", "1", "--resume") == 2
    err = capsys.readouterr().err
    assert "checkpoint.pt is unreadable" in err and err.count("\n") == 1


def test_loss_options_are_part_of_the_recipe(tmp_path, capsys):
    """--distribution-loss and --single-modal train, are recorded and are checked on resume;
    a checkpoint from before the options existed resumes as a run without them."""
    from casstereo_core.weights import read_weights
    assert _train(tmp_path, "--stop-after", "1", "--distribution-loss", "0.3") == 0
    assert "0.3 x each stage's histogram cross-entropy" in read_weights(tmp_path / "model.safetensors")[2]["recipe"]
    assert _train(tmp_path, "--stop-after", "1", "--resume") == 2
    assert "has distribution_weight=0.3, this run asks for 0.0" in capsys.readouterr().err
    assert _train(tmp_path, "--stop-after", "1", "--resume", "--distribution-loss", "0.3", "--single-modal") == 2
    assert "has single_modal=False, this run asks for True" in capsys.readouterr().err
    assert _train(tmp_path / "modal", "--stop-after", "1", "--single-modal") == 0
    assert "single-modal regression as at inference" in read_weights(tmp_path / "modal" / "model.safetensors")[2]["recipe"]
    assert _train(tmp_path / "old", "--stop-after", "1") == 0
    ckpt = tmp_path / "old" / "checkpoint.pt"
    state = torch.load(ckpt, weights_only=True)
    del state["recipe"]["distribution_weight"], state["recipe"]["single_modal"]
    torch.save(state, ckpt)
    assert _train(tmp_path / "old", "--stop-after", "1", "--resume") == 0


@pytest.mark.parametrize("flag, key, share, recorded, bad", [
    ("--low-noise", "low_noise", "0.5", "50% of the pairs at low sensor noise", "1.5"),
    ("--jpeg", "jpeg", "0.3", "30% of the pairs JPEG-compressed", "-0.1"),
])
def test_data_shares_are_part_of_the_recipe_and_checked(tmp_path, capsys, flag, key, share, recorded, bad):
    from casstereo_core.weights import read_weights
    assert _train(tmp_path, "--stop-after", "1", flag, share) == 0
    assert recorded in read_weights(tmp_path / "model.safetensors")[2]["recipe"]
    assert _train(tmp_path, "--stop-after", "1", "--resume") == 2
    assert f"has {key}={float(share)}, this run asks for 0.0" in capsys.readouterr().err
    assert _train(tmp_path / "bad", flag, bad) == 2
    err = capsys.readouterr().err
    assert f"{flag} {bad}: a share of the training pairs, between 0 and 1" in err and err.count("\n") == 1


def test_missing_checkpoint_on_resume(tmp_path, capsys):
    assert _train(tmp_path / "none", "--resume") == 2
    assert "none/checkpoint.pt does not exist" in capsys.readouterr().err


@pytest.mark.parametrize("sig, workers, group", [(signal.SIGINT, "0", False), (signal.SIGTERM, "1", False),
                                                 (signal.SIGINT, "1", True)],
                         ids=["SIGINT", "SIGTERM-with-a-loader-worker", "terminal-Ctrl-C-with-a-loader-worker"])
def test_interrupt_saves_a_checkpoint_of_whole_steps(tmp_path, sig, workers, group):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "casstereo_core.cli", "train", "--out", str(tmp_path), *SMALL,
                             "--checkpoint-minutes", "0.02", "--workers", workers],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=group)
    deadline = time.time() + 120
    while time.time() < deadline and not (tmp_path / "checkpoint.pt").exists():
        time.sleep(0.5)
        if proc.poll() is not None:
            break
    time.sleep(3)
    if group:  # what a terminal does: the signal reaches the loader worker as well
        os.killpg(proc.pid, sig)
    else:
        proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-500:]
    assert "interrupted at step" in out and "Traceback" not in err
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    step = state["step"]
    adam_steps = {int(s["step"]) for s in state["optimizer"]["state"].values()}
    assert step > 0 and state["scheduler"]["last_epoch"] == step and adam_steps == {step}
    assert f"interrupted at step {step};" in out and (tmp_path / "log.csv").exists()


def test_two_ranks_under_torchrun_stop_together_on_the_time_budget(tmp_path):
    """Ranks reach --minutes at different times; they agree on the step to stop at, or the
    first to leave would hang the other in the gradient all-reduce."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    with socket.socket() as probe:  # a port free now, not one derived from the pid
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    done = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2",
                           "--master-port", str(port), "-m", "casstereo_core.cli", "train",
                           "--out", str(tmp_path), *SMALL, "--minutes", "0.1", "--steps", "100000"],
                          env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-800:]
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert state["step"] > 0 and state["recipe"]["batch"] == 2
    assert done.stdout.count(f"stopped at step {state['step']};") == 2  # one line per rank, the same step


def test_init_starts_a_new_run_from_weights_and_keeps_history(tmp_path, capsys):
    assert _train(tmp_path / "a", "--stop-after", "2") == 0
    first = tmp_path / "a" / "model.safetensors"
    assert _train(tmp_path / "b", "--init", str(first), "--stop-after", "0", "--lr", "0.0005") == 0
    a, b = load_file(str(first)), load_file(str(tmp_path / "b" / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    from casstereo_core.weights import read_weights
    _, _, meta = read_weights(tmp_path / "b" / "model.safetensors")
    history = json.loads(meta["history"])
    assert len(history) == 1 and history[0]["steps"] == 2 and history[0]["recipe"]["lr"] == 0.001
    assert _train(tmp_path / "c", "--init", str(first), "--resume") == 2
    assert "pass one of them" in capsys.readouterr().err
    assert _train(tmp_path / "d", "--init", str(first), "--preset", "gwcnet") == 2
    assert "differs from the run's 'gwcnet'" in capsys.readouterr().err


def _trained_alone(tmp_path, preset: str, train_only: str) -> Path:
    """Run "a" (light_cas, one step), then run "b": ``preset`` from a's weights, two steps of
    ``--train-only train_only``. Returns a's weights file."""
    assert _train(tmp_path / "a", "--stop-after", "1") == 0
    first = tmp_path / "a" / "model.safetensors"
    assert _train(tmp_path / "b", "--preset", preset, "--init", str(first),
                  "--train-only", train_only, "--stop-after", "2") == 0
    return first


def test_a_refinement_is_added_to_trained_weights_and_trained_alone(tmp_path, capsys):
    first = _trained_alone(tmp_path, "light_cas_refine", "refinement")
    assert "the refinement starts untrained" in capsys.readouterr().out
    a, b = load_file(str(first)), load_file(str(tmp_path / "b" / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    # the weight average of an untrained module warms up instead of holding its initial zeros
    raw = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)["model"]["refinement.head.weight"]
    averaged = b["refinement.head.weight"]
    assert torch.any(raw != 0) and averaged.norm() > 0.5 * raw.norm()
    assert _train(tmp_path / "c", "--train-only", "refinement", "--stop-after", "0") == 2
    assert "--train-only refinement: preset light_cas has no refinement" in capsys.readouterr().err
    assert _train(tmp_path / "d", "--init", str(tmp_path / "b" / "model.safetensors"), "--stop-after", "0") == 2
    assert "holds preset 'light_cas_refine' that differs from the run's 'light_cas'" in capsys.readouterr().err


def test_a_volume_filter_is_added_to_trained_weights_and_trained_alone(tmp_path, capsys):
    first = _trained_alone(tmp_path, "light_cas_hybrid", "volume_filter")
    assert "the stages.1.volume_filter starts untrained" in capsys.readouterr().out
    a, b = load_file(str(first)), load_file(str(tmp_path / "b" / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a) and any(".volume_filter." in k for k in b)
    assert _train(tmp_path / "c", "--train-only", "volume_filter", "--stop-after", "0") == 2
    assert "--train-only volume_filter: preset light_cas has no volume_filter" in capsys.readouterr().err


def test_candidates_are_added_to_trained_weights_and_trained_alone(tmp_path, capsys):
    first = _trained_alone(tmp_path, "light_cas_candidates", "candidate_scoring")
    assert "the stages.2.regularization.candidate_scoring starts untrained" in capsys.readouterr().out
    a, b = load_file(str(first)), load_file(str(tmp_path / "b" / "model.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a) and any(".candidate_scoring." in k for k in b)


def test_a_stacked_hourglass_grows_from_trained_weights(tmp_path, capsys):
    """light_cas weights start light_cas_stacked with the same disparities (its second
    first-stage hourglass an identity); training the first stage alone then moves it."""
    from casstereo_core import StereoEstimator
    from casstereo_core.data import heldout_set
    assert _train(tmp_path / "a", "--stop-after", "1") == 0
    first = tmp_path / "a" / "model.safetensors"
    assert _train(tmp_path / "b", "--preset", "light_cas_stacked", "--init", str(first), "--stop-after", "0") == 0
    assert "stage 1: the added hourglasses start as identities" in capsys.readouterr().out
    pair = heldout_set(1, 64, 128, max_disparity=48)[0]
    light, stacked = (StereoEstimator.from_pretrained(weights=w) for w in (first, tmp_path / "b" / "model.safetensors"))
    a, b = (e.predict(pair.left, pair.right, max_disparity=48).disparity for e in (light, stacked))
    assert np.abs(a - b).max() < 1e-4
    assert _train(tmp_path / "c", "--preset", "light_cas_stacked", "--init", str(first),
                  "--train-only", "stages.0", "--stop-after", "2") == 0
    before = load_file(str(tmp_path / "b" / "model.safetensors"))
    after = torch.load(tmp_path / "c" / "checkpoint.pt", weights_only=True)["model"]
    grown = "stages.0.regularization.hourglasses.1.up1.1.weight"
    assert torch.all(before[grown] == 0) and torch.any(after[grown] != 0)
    assert all(torch.equal(before[k], after[k]) for k in before if not k.startswith("stages.0."))


def test_a_longer_range_starts_from_the_same_weights(tmp_path, capsys):
    """light_cas weights start light_cas_288 (72 first-stage planes, 288 px) as they are; on a
    scene within 192 px both search the same planes, so the disparities agree; other presets
    still refuse them."""
    from casstereo_core import StereoEstimator
    from casstereo_core.data import heldout_set
    assert _train(tmp_path / "a", "--stop-after", "1") == 0
    first = tmp_path / "a" / "model.safetensors"
    assert _train(tmp_path / "b", "--preset", "light_cas_288", "--init", str(first), "--stop-after", "0") == 0
    assert "is the run's network with a range of 192 px, not 288: the same weights" in capsys.readouterr().out
    a, b = load_file(str(first)), load_file(str(tmp_path / "b" / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    pair = heldout_set(1, 64, 128, max_disparity=48)[0]
    light, longer = (StereoEstimator.from_pretrained(weights=w) for w in (first, tmp_path / "b" / "model.safetensors"))
    assert longer.preset.max_disparity == 288
    x, y = (e.predict(pair.left, pair.right, max_disparity=48).disparity for e in (light, longer))
    assert np.nanmax(np.abs(x - y)) < 0.05
    assert _train(tmp_path / "c", "--preset", "gwcnet_cas", "--init", str(first), "--stop-after", "0") == 2
    from casstereo_core.presets import load_preset
    light, longer, refined = (load_preset(n) for n in ("light_cas", "light_cas_288", "light_cas_refine"))
    assert longer.ranges_over(light) and light.ranges_over(longer) and not light.ranges_over(refined)


def test_added_modules_learn_at_their_own_rate_and_resume_exactly(tmp_path, capsys):
    """--new-lr puts the modules --init adds (here the stacked hourglass and its head) in an
    optimiser group of their own at that rate; a resumed run rebuilds the groups exactly;
    without additions --new-lr is refused in one line."""
    assert _train(tmp_path / "a", "--stop-after", "1") == 0
    first = str(tmp_path / "a" / "model.safetensors")
    grow = ["--preset", "light_cas_stacked", "--init", first, "--train-only", "stages.0", "--lr", "1e-5"]
    assert _train(tmp_path / "fast", *grow, "--new-lr", "1e-2", "--stop-after", "4") == 0
    assert _train(tmp_path / "slow", *grow, "--stop-after", "4") == 0
    assert _train(tmp_path / "half", *grow, "--new-lr", "1e-2", "--stop-after", "2") == 0
    capsys.readouterr()
    assert _train(tmp_path / "half", *grow[:2], "--train-only", "stages.0", "--lr", "1e-5", "--new-lr", "1e-2",
                  "--stop-after", "2", "--resume") == 0
    states = {run: torch.load(tmp_path / run / "checkpoint.pt", weights_only=True) for run in ("fast", "slow", "half")}
    grown = "stages.0.regularization.hourglasses.1.up1.1.weight"
    assert states["fast"]["model"][grown].abs().mean() > 10 * states["slow"]["model"][grown].abs().mean() > 0
    rates = [g["lr"] for g in states["fast"]["optimizer"]["param_groups"]]
    assert len(rates) == 2 and rates[1] / rates[0] == pytest.approx(1000)
    assert all(torch.equal(states["fast"]["model"][k], states["half"]["model"][k]) for k in states["fast"]["model"])
    capsys.readouterr()
    assert _train(tmp_path / "none", "--new-lr", "1e-2", "--stop-after", "1") == 2
    err = capsys.readouterr().err
    assert "--new-lr sets the rate of the modules --init adds" in err and err.count("\n") == 1


def test_the_third_stage_and_its_features_train_alone(tmp_path, capsys):
    """--train-only stages.2,features.levels.2 (qualified names) moves the third stage and
    its feature level, nothing else; an unknown entry is named."""
    a = load_file(str(_trained_alone(tmp_path, "light_cas", "stages.2,features.levels.2")))
    b = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)["model"]
    moved = ("stages.2.", "features.levels.2.")
    assert all(torch.equal(a[k], b[k]) for k in a if not k.startswith(moved))
    assert all(any(not torch.equal(a[k], b[k]) for k in a if k.startswith(m)) for m in moved)
    assert _train(tmp_path / "c", "--train-only", "stages.2,stages.7", "--stop-after", "0") == 2
    assert "--train-only stages.7: preset light_cas has no stages.7" in capsys.readouterr().err


def test_precision_can_change_on_resume_and_is_recorded(tmp_path, capsys):
    from casstereo_core.estimator import bf16_is_native
    from casstereo_core.weights import read_weights
    assert _train(tmp_path, "--stop-after", "2") == 0
    assert "bf16 is emulated" not in capsys.readouterr().err
    assert _train(tmp_path, "--stop-after", "2", "--resume", "--precision", "bf16") == 0
    # a CPU without bf16 instructions is named before the (slow) emulated steps
    assert ("bf16 is emulated" in capsys.readouterr().err) != bf16_is_native(torch.device("cpu"))
    tensors, _, meta = read_weights(tmp_path / "model.safetensors")
    assert meta["precision"] == "fp32 from step 0, bf16 from step 2"
    assert all(torch.isfinite(t).all() for t in tensors.values())
    assert (tmp_path / "log.csv").read_text().splitlines()[-1].startswith("4,")


def test_weight_average_is_validated_shipped_and_resumed(tmp_path):
    """With --ema the run ships the average, not the raw weights; resume restores the average
    exactly; --ema 0 ships the raw weights."""
    assert _train(tmp_path / "a", "--stop-after", "4", "--ema", "0.5") == 0
    assert _train(tmp_path / "b", "--stop-after", "2", "--ema", "0.5") == 0
    assert _train(tmp_path / "b", "--stop-after", "2", "--ema", "0.5", "--resume") == 0
    shipped_a = load_file(str(tmp_path / "a" / "model.safetensors"))
    shipped_b = load_file(str(tmp_path / "b" / "model.safetensors"))
    raw = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=True)
    assert raw["ema"]["updates"] == 4
    assert all(torch.allclose(shipped_a[k], shipped_b[k], atol=1e-6) for k in shipped_a)
    assert all(torch.equal(shipped_a[k], raw["ema"]["weights"][k]) for k in shipped_a)
    from casstereo_core.weights import read_weights
    assert read_weights(tmp_path / "a" / "model.safetensors")[2]["weight_average"] == "EMA, decay 0.5"
    floating = [k for k in shipped_a if shipped_a[k].is_floating_point() and "running" not in k]
    assert any(not torch.allclose(shipped_a[k], raw["model"][k]) for k in floating)
    assert _train(tmp_path / "c", "--stop-after", "2", "--ema", "0") == 0
    raw_c = torch.load(tmp_path / "c" / "checkpoint.pt", weights_only=True)
    shipped_c = load_file(str(tmp_path / "c" / "model.safetensors"))
    assert "ema" not in raw_c and all(torch.equal(shipped_c[k], raw_c["model"][k]) for k in shipped_c)


def test_snapshots_keep_each_checkpoint_and_validation_scores_the_tuning_pairs(tmp_path):
    """--keep-snapshots writes every checkpoint's shipped weights; the curves PNG follows the
    log; the logged validation is that of the tuning pairs (never the held-out test pairs)."""
    from casstereo_core.data import heldout_set
    from casstereo_core.estimator import StereoEstimator
    from casstereo_core.evaluate import SYNTHETIC_HEIGHT, SYNTHETIC_WIDTH
    from casstereo_core.selection import tuning_pairs
    from casstereo_core.train import validate
    assert _train(tmp_path, "--stop-after", "2", "--checkpoint-minutes", "0", "--keep-snapshots") == 0
    snapshots = sorted(p.name for p in (tmp_path / "snapshots").iterdir())
    assert snapshots == ["step_000001.safetensors", "step_000002.safetensors"]
    last, shipped = (load_file(str(tmp_path / name)) for name in (f"snapshots/{snapshots[-1]}", "model.safetensors"))
    assert last.keys() == shipped.keys() and all(torch.equal(last[k], shipped[k]) for k in last)
    first = load_file(str(tmp_path / "snapshots" / snapshots[0]))
    assert any(not torch.equal(first[k], last[k]) for k in last if last[k].is_floating_point())
    from casstereo_core.imageio import read_image
    assert read_image(tmp_path / "curves.png").shape == (360, 3 * 520, 3)
    model = StereoEstimator.from_pretrained(weights=tmp_path / "model.safetensors").model
    held_out = heldout_set(1, SYNTHETIC_HEIGHT, SYNTHETIC_WIDTH, model.preset.max_disparity)
    for pairs, logged in ((tuning_pairs(1), True), (held_out, False)):
        epe, _ = validate(model, pairs, torch.device("cpu"))
        row = (tmp_path / "log.csv").read_text().splitlines()[-1].split(",")
        # training validates its channels-last copy: other kernels, whose rounding flips a few of
        # an untrained network's mode picks at depth edges (0.003 px EPE here); the sets differ by px
        assert (abs(float(row[-2]) - epe) < 0.02) == logged


def test_weight_average_starts_from_a_checkpoint_without_one(tmp_path, capsys):
    assert _train(tmp_path, "--stop-after", "1", "--ema", "0") == 0
    assert _train(tmp_path, "--stop-after", "1", "--resume") == 0
    assert "holds no weight average; it starts from the resumed weights" in capsys.readouterr().out
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=True)["ema"]["updates"] == 1


def test_weight_average_of_trained_weights_skips_the_warm_up():
    """From random weights the first update nearly replaces the average (decay 1/10); from
    trained ones (--init, an older checkpoint) it is the full decay, and a saved average keeps
    which it was."""
    from casstereo_core.ema import WeightEMA

    model = torch.nn.Linear(3, 2)
    start = model.weight.detach().clone()
    fresh, trained = WeightEMA(model, 0.99), WeightEMA(model, 0.99, trained=True)
    with torch.no_grad():
        model.weight.add_(1.0)
    fresh.update(model)
    trained.update(model)
    assert torch.allclose(fresh.state["weight"], start + 0.9)
    assert torch.allclose(trained.state["weight"], start + 0.01)
    restored = WeightEMA(model, 0.99)
    restored.load_state_dict(trained.state_dict())
    assert restored.warm_up is False and restored.updates == 1


def test_data_workers_default_to_the_training_process_on_a_cpu_without_spare_cores():
    threads = torch.get_num_threads()
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    try:
        torch.set_num_threads(os.cpu_count())
        assert data_workers(None, cpu) == 0 and data_workers(None, cuda) == 1
        assert data_workers(3, cpu) == 3
        if os.cpu_count() > 1:
            torch.set_num_threads(os.cpu_count() - 1)
            assert data_workers(None, cpu) == 1
    finally:
        torch.set_num_threads(threads)


def test_scenes_choices_are_the_scene_sets() -> None:
    # train.py lists them by hand so that building the CLI does not import the generator
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    scenes = next(a for a in parser._actions if a.dest == "scenes")
    assert sorted(scenes.choices) == sorted(SCENE_SETS)

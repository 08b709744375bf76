"""safetensors weights: round trip, metadata, and each error case."""
import json

import pytest
import torch
from safetensors.torch import save_file

from casstereo_core.cascade import build_model
from casstereo_core.presets import load_preset
from casstereo_core.weights import WeightsError, load_into, read_weights, save_weights


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_model(load_preset("light_cas"))


def test_round_trip_keeps_tensors_and_provenance(model, tmp_path):
    path = tmp_path / "m.safetensors"
    save_weights(path, model.state_dict(), model.preset, {"hardware": "2-core CPU", "evaluation": {"epe": 1.5}})
    tensors, preset, meta = read_weights(path)
    assert preset == model.preset and json.loads(meta["evaluation"]) == {"epe": 1.5}
    assert meta["hardware"] == "2-core CPU"
    fresh = build_model(preset)
    load_into(fresh, tensors, str(path))
    for k, v in model.state_dict().items():
        assert torch.equal(fresh.state_dict()[k], v)
    assert [p.name for p in tmp_path.iterdir()] == ["m.safetensors"]


def test_an_interrupt_just_after_the_rename_leaves_the_file_complete(model, tmp_path, monkeypatch):
    """Ctrl-C landing after the rename (as `casstereo train` saw in CI) is re-raised as the
    interrupt, not as an error about the temp file that no longer exists."""
    import casstereo_core.weights as weights
    real_replace = weights.os.replace

    def replace_then_interrupt(src, dst):
        real_replace(src, dst)
        raise KeyboardInterrupt

    monkeypatch.setattr(weights.os, "replace", replace_then_interrupt)
    path = tmp_path / "m.safetensors"
    with pytest.raises(KeyboardInterrupt):
        save_weights(path, model.state_dict(), model.preset, {})
    assert read_weights(path)[1] == model.preset
    assert [p.name for p in tmp_path.iterdir()] == ["m.safetensors"]


def test_truncated_file(model, tmp_path):
    path = tmp_path / "m.safetensors"
    save_weights(path, model.state_dict(), model.preset, {})
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(WeightsError, match="not a readable safetensors file"):
        read_weights(path)


def test_foreign_file_without_metadata(tmp_path):
    path = tmp_path / "x.safetensors"
    save_file({"a": torch.zeros(2)}, str(path))
    with pytest.raises(WeightsError, match="metadata 'format' is None"):
        read_weights(path)


def test_bad_preset_metadata(model, tmp_path):
    path = tmp_path / "m.safetensors"
    save_file({"a": torch.zeros(2)}, str(path), metadata={"format": "casstereo-weights-1", "preset": '{"name": 1}'})
    with pytest.raises(WeightsError, match="metadata.backbone: missing"):
        read_weights(path)


def test_shape_and_name_mismatches(model):
    state = dict(model.state_dict())
    name = "stages.0.upsampler.mask.0.weight"
    wrong = dict(state, **{name: torch.zeros(3, 3)})
    with pytest.raises(WeightsError, match=rf"tensor '{name}' has shape \(3, 3\), the network expects"):
        load_into(model, wrong, "w")
    missing = {k: v for k, v in state.items() if k != name}
    with pytest.raises(WeightsError, match=f"missing tensor '{name}'"):
        load_into(model, missing, "w")
    with pytest.raises(WeightsError, match="unexpected tensor 'extra'"):
        load_into(model, dict(state, extra=torch.zeros(1)), "w")


def test_weights_of_a_bundled_preset_run_with_the_packages_inference_settings(tmp_path):
    import dataclasses

    from casstereo_core import StereoEstimator
    light = load_preset("light_cas")
    plain = light.over_all_planes()
    path = tmp_path / "older.safetensors"  # as saved before the inference setting existed
    save_weights(path, build_model(plain).state_dict(), plain, {})
    est = StereoEstimator.from_pretrained(weights=path)
    assert [s.spec.single_modal_radius for s in est.model.stages] == [4, 4, 0]
    other = dataclasses.replace(light, stages=(dataclasses.replace(light.stages[0], planes=24, interval=8),
                                               *light.stages[1:]))
    save_weights(path, build_model(other).state_dict(), other, {})
    with pytest.raises(WeightsError, match="differs from the bundled preset"):
        StereoEstimator.from_pretrained(weights=path)

"""casstereo_ros.params: defaults, validation, descriptors and the YAML parameter file."""
from pathlib import Path

import pytest
import yaml
from rcl_interfaces.msg import ParameterType

from casstereo_ros.params import (ParamError, StereoParams, defaults, descriptor, load_yaml, names)

CONFIG = Path(__file__).resolve().parents[1] / "config" / "stereo_node.yaml"


def test_config_file_lists_every_parameter_at_its_default():
    document = yaml.safe_load(CONFIG.read_text())
    (section,) = document.values()
    assert set(section["ros__parameters"]) == set(names())
    assert load_yaml(CONFIG) == StereoParams()
    assert defaults()["preset"] == "light_cas" and defaults()["image_transport"] == "raw"


@pytest.mark.parametrize("changes, name", [
    ({"scale": 3.0}, "scale"),
    ({"scale": -0.5}, "scale"),
    ({"scale": 0.05}, "scale"),
    ({"confidence_threshold": -0.1}, "confidence_threshold"),
    ({"device": "tpu"}, "device"),
    ({"precision": "int4"}, "precision"),
    ({"depth_encoding": "mono16"}, "depth_encoding"),
    ({"image_transport": "theora"}, "image_transport"),
    ({"queue_size": 0}, "queue_size"),
    ({"queue_size": 2.5}, "queue_size"),
    ({"publish_depth": "yes"}, "publish_depth"),
    ({"preset": "no_such_preset"}, "preset"),
])
def test_invalid_values_name_the_parameter(changes, name):
    with pytest.raises(ParamError) as info:
        StereoParams().replace(**changes)
    assert str(info.value).startswith(f"{name}:")


def test_unknown_names_are_refused_and_ros_keys_ignored():
    with pytest.raises(ParamError, match="^sclae: unknown parameter"):
        StereoParams().replace(sclae=0.5)
    with pytest.raises(ParamError, match="^sclae: unknown parameter"):
        StereoParams.from_mapping({"sclae": 0.5})
    params = StereoParams.from_mapping({"scale": 0.5, "use_sim_time": True,
                                        "qos_overrides": {"/left/image_rect": {}}})
    assert params.scale == 0.5


def test_integers_are_accepted_for_floats_and_custom_presets_need_weights():
    assert StereoParams(max_disparity=64).max_disparity == 64.0
    assert isinstance(StereoParams(max_disparity=64).max_disparity, float)
    assert StereoParams(preset="tiny", weights="/some/tiny.safetensors").preset == "tiny"


def test_model_and_sync_changes_are_told_apart():
    base = StereoParams()
    assert base.model_changed(base.replace(weights="/w.safetensors"))
    assert not base.model_changed(base.replace(scale=0.5))
    # the ONNX backends take their threads at load, so a thread change reloads them; torch's does not
    assert not base.model_changed(base.replace(torch_threads=1))
    onnx = base.replace(backend="openvino")
    assert onnx.model_changed(onnx.replace(torch_threads=1))
    assert base.sync_changed(base.replace(approximate_sync=True))
    assert not base.sync_changed(base.replace(publish_points=True))


def test_descriptors_carry_types_ranges_and_read_only():
    scale = descriptor("scale")
    assert scale.type == ParameterType.PARAMETER_DOUBLE
    assert (scale.floating_point_range[0].from_value, scale.floating_point_range[0].to_value) == (0.0, 2.0)
    queue = descriptor("queue_size")
    assert queue.type == ParameterType.PARAMETER_INTEGER and queue.integer_range[0].to_value == 100
    assert descriptor("publish_points").type == ParameterType.PARAMETER_BOOL
    transport = descriptor("image_transport")
    assert transport.read_only and "compressed" in transport.additional_constraints
    assert "light_cas" in descriptor("preset").additional_constraints
    for name in names():
        assert descriptor(name).description


def test_load_yaml_sections(tmp_path):
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump({
        "/**": {"ros__parameters": {"scale": 0.5}},
        "/robot/stereo_node": {"ros__parameters": {"publish_points": True}},
        "other_node": {"ros__parameters": {"scale": 2.0, "anything": 1}},
    }))
    params = load_yaml(path)
    assert (params.scale, params.publish_points) == (0.5, True)

    path.write_text(yaml.safe_dump({"stereo_node": {"ros__parameters": {"scale": 7.0}}}))
    with pytest.raises(ParamError, match="^scale:"):
        load_yaml(path)
    path.write_text(yaml.safe_dump({"stereo_node": {"scale": 0.5}}))
    with pytest.raises(ParamError, match="ros__parameters"):
        load_yaml(path)
    with pytest.raises(ParamError, match="cannot read"):
        load_yaml(tmp_path / "missing.yaml")

"""stereo_node's parameters: one dataclass with defaults, ranges and validation.

The same definitions declare the ROS parameters (with descriptors) and load the YAML
parameter file (``stereo_node: ros__parameters: {...}``) for the offline replay.
Errors name the parameter.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType

import casstereo_core
from casstereo_core.backends import BACKENDS, PRECISIONS

from .conversions import DEPTH_ENCODINGS

NODE_NAME = "stereo_node"
# Keys of a parameter file that are not ours: rclpy's QoS overrides and clock source.
FOREIGN_KEYS = ("qos_overrides", "use_sim_time")
MIN_SCALE = 0.1  # the smallest non-zero scale (0: the one at which max_disparity fills the range)


class ParamError(ValueError):
    """An invalid parameter value; the message starts with the parameter's name."""


def _param(default: Any, description: str, *, choices: tuple[str, ...] | None = None,
           bounds: tuple[float, float] | None = None, read_only: bool = False) -> Any:
    return field(default=default, metadata={"description": description, "choices": choices,
                                            "bounds": bounds, "read_only": read_only})


@dataclass(frozen=True)
class StereoParams:
    """All stereo_node parameters, validated on construction (ParamError names the parameter)."""

    preset: str = _param("light_cas", "network preset (casstereo_core/presets)")
    weights: str = _param("", "safetensors weights file; empty: the shipped weights of the preset")
    device: str = _param("auto", "inference device; auto picks CUDA when available",
                         choices=("auto", "cpu", "cuda"))
    precision: str = _param("fp32", "inference precision (fp16: CUDA; int8: backend openvino)",
                            choices=tuple(PRECISIONS))
    backend: str = _param("torch", "inference engine: torch, or the network exported to ONNX and run by "
                                   "onnxruntime or openvino (CPU; fp32, or bf16 or int8 with openvino)",
                          choices=BACKENDS)
    max_disparity: float = _param(0.0, "disparity search range in input pixels; 0: the preset's",
                                  bounds=(0.0, 1024.0))
    scale: float = _param(1.0, "run the network at this fraction of the input size; outputs stay "
                               "at the input size; 0: the scale at which max_disparity fills the "
                               "network's range (at most 1.5; 1 when max_disparity is 0)", bounds=(0.0, 2.0))
    sgbm_fusion: bool = _param(False, "SGBM fusion: OpenCV SGBM runs beside the network and a learned "
                                      "selector takes its disparity where it scores it the nearer to the truth")
    propagation: bool = _param(False, "census propagation at depth edges: pixels near an edge take a "
                                      "neighbour's disparity where it matches the images clearly better")
    plane_fit: bool = _param(False, "plane fitting in textureless segments: each flat region of the left "
                                    "image whose disparities mostly lie on a plane takes that plane")
    confidence_threshold: float = _param(0.0, "pixels with a lower confidence are invalid (NaN) in "
                                              "disparity, depth and points", bounds=(0.0, 1.0))
    publish_depth: bool = _param(True, "publish depth (needs a non-zero baseline)")
    publish_confidence: bool = _param(True, "publish confidence (32FC1 in [0, 1])")
    publish_color: bool = _param(True, "publish disparity/color (rgb8) for image viewers")
    publish_points: bool = _param(False, "publish points2 (organised PointCloud2 with rgb)")
    depth_encoding: str = _param("32FC1", "depth image encoding: 32FC1 metres (NaN invalid) or "
                                          "16UC1 millimetres (0 invalid)", choices=DEPTH_ENCODINGS)
    image_transport: str = _param("raw", "raw: sensor_msgs/Image; compressed: <image>/compressed "
                                         "sensor_msgs/CompressedImage (JPEG/PNG)",
                                  choices=("raw", "compressed"), read_only=True)
    approximate_sync: bool = _param(False, "pair messages by nearest stamps instead of equal stamps")
    approximate_sync_tolerance_seconds: float = _param(
        0.0, "approximate sync: largest stamp difference to the left image; 0: no bound",
        bounds=(0.0, 10.0))
    queue_size: int = _param(5, "messages kept per input stream while waiting for a match",
                             bounds=(1, 100))
    torch_threads: int = _param(0, "CPU threads of PyTorch (and of the ONNX backends, set when they load); 0: PyTorch's default", bounds=(0, 256))
    max_image_pixels: int = _param(3840 * 2160, "larger input images are rejected (too_large)",
                                   bounds=(1024, 1 << 28))

    def __post_init__(self) -> None:
        for spec in dataclasses.fields(self):
            value = getattr(self, spec.name)
            if spec.type == "float" and isinstance(value, int) and not isinstance(value, bool):
                object.__setattr__(self, spec.name, float(value))
            _check(spec, getattr(self, spec.name))
        if 0.0 < self.scale < MIN_SCALE:
            raise ParamError(f"scale: {self.scale!r} is below {MIN_SCALE} (0 picks the scale from max_disparity)")
        bundled = casstereo_core.presets()
        if not self.weights and self.preset not in bundled:
            raise ParamError(f"preset: {self.preset!r} is not a bundled preset ({', '.join(bundled)}); "
                             "set weights to a file to use another")

    def replace(self, **changes: Any) -> StereoParams:
        """A validated copy with ``changes`` applied (unknown names raise ParamError)."""
        unknown = sorted(set(changes) - set(names()))
        if unknown:
            raise ParamError(f"{unknown[0]}: unknown parameter of {NODE_NAME}")
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_mapping(cls, values: dict[str, Any], source: str = "parameters") -> StereoParams:
        """Validated params from a flat name -> value mapping; missing names keep their defaults."""
        unknown = sorted(set(values) - set(names()) - set(FOREIGN_KEYS))
        if unknown:
            raise ParamError(f"{unknown[0]}: unknown parameter of {NODE_NAME} (in {source})")
        return cls(**{k: v for k, v in values.items() if k in names()})

    def model_changed(self, other: StereoParams) -> bool:
        """Whether going from self to other needs a new network (weights, preset, device,
        precision, backend; and torch_threads for the ONNX backends, which read it at load)."""
        if any(getattr(self, n) != getattr(other, n) for n in MODEL_PARAMS):
            return True
        return other.backend != "torch" and self.torch_threads != other.torch_threads

    def sync_changed(self, other: StereoParams) -> bool:
        return any(getattr(self, n) != getattr(other, n) for n in SYNC_PARAMS)


MODEL_PARAMS = ("preset", "weights", "device", "precision", "backend")
SYNC_PARAMS = ("approximate_sync", "approximate_sync_tolerance_seconds", "queue_size")


def names() -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(StereoParams))


_TYPES = {"str": str, "float": float, "int": int, "bool": bool}


def _check(spec: dataclasses.Field, value: Any) -> None:
    kind = _TYPES[spec.type]
    if type(value) is not kind:
        raise ParamError(f"{spec.name}: expected {kind.__name__}, got {value!r}")
    choices = spec.metadata["choices"]
    if choices is not None and value not in choices:
        raise ParamError(f"{spec.name}: {value!r} is not one of {', '.join(choices)}")
    bounds = spec.metadata["bounds"]
    if bounds is not None and not bounds[0] <= value <= bounds[1]:
        raise ParamError(f"{spec.name}: {value!r} is outside [{bounds[0]}, {bounds[1]}]")


def descriptor(name: str) -> ParameterDescriptor:
    """The ROS ParameterDescriptor of one parameter (type, description, range, read-only)."""
    spec = {f.name: f for f in dataclasses.fields(StereoParams)}[name]
    default = spec.default
    desc = ParameterDescriptor(name=name, description=spec.metadata["description"],
                               read_only=spec.metadata["read_only"])
    bounds = spec.metadata["bounds"]
    if isinstance(default, bool):
        desc.type = ParameterType.PARAMETER_BOOL
    elif isinstance(default, int):
        desc.type = ParameterType.PARAMETER_INTEGER
        desc.integer_range = [IntegerRange(from_value=int(bounds[0]), to_value=int(bounds[1]), step=1)]
    elif isinstance(default, float):
        desc.type = ParameterType.PARAMETER_DOUBLE
        desc.floating_point_range = [FloatingPointRange(from_value=float(bounds[0]),
                                                        to_value=float(bounds[1]), step=0.0)]
    else:
        desc.type = ParameterType.PARAMETER_STRING
    if spec.metadata["choices"] is not None:
        desc.additional_constraints = f"one of: {', '.join(spec.metadata['choices'])}"
    elif name == "preset":
        desc.additional_constraints = (f"bundled: {', '.join(casstereo_core.presets())}; "
                                       "another needs a weights file that holds it")
    return desc


def defaults() -> dict[str, Any]:
    """Parameter name -> default value."""
    return dataclasses.asdict(StereoParams())


def load_yaml(path: str | Path, node_name: str = NODE_NAME) -> StereoParams:
    """Params from a ROS 2 parameter file: ``<node_name>:`` (or ``/**:``, ``/**/<node_name>:``,
    ``/ns/<node_name>:``) ``ros__parameters: {...}``, later sections overriding earlier ones;
    other nodes' sections are ignored."""
    path = Path(path)
    try:
        document = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ParamError(f"{path}: cannot read the parameter file ({exc})") from None
    if not isinstance(document, dict):
        raise ParamError(f"{path}: expected a mapping of node names at the top level")
    values: dict[str, Any] = {}
    for key, section in document.items():
        if str(key) not in ("/**", node_name) and not str(key).endswith(f"/{node_name}"):
            continue
        params = section.get("ros__parameters") if isinstance(section, dict) else None
        if not isinstance(params, dict):
            raise ParamError(f"{path}: {key}: expected a 'ros__parameters' mapping")
        values.update(params)
    return StereoParams.from_mapping(values, source=str(path))

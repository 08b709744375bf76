"""ONNX export of a cascade network: any input size, max disparity as a graph input."""
from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import torch
from torch import nn

from .cascade import CascadeStereo

OPSET = 17
INPUTS = ("left", "right", "max_disparity")


def output_names(stages: int) -> list[str]:
    """Graph outputs: confidence, then each stage's full-resolution disparity, coarse to fine."""
    return ["confidence"] + [f"stage{k + 1}" for k in range(stages)]


class ExportedCascade(nn.Module):
    """The cascade with plain tensor outputs, as the exported graph computes it."""

    def __init__(self, model: CascadeStereo) -> None:
        super().__init__()
        self.model = model

    def forward(self, left: torch.Tensor, right: torch.Tensor,
                max_disparity: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """left, right: 1 x 3 x H x W in [0, 1] (H, W multiples of the preset's input
        multiple); max_disparity: 0-d, full-resolution pixels, at most the preset's range.
        Returns confidence and the stages' disparities, each 1 x 1 x H x W."""
        out = self.model(left, right, max_disparity=max_disparity)
        return (out.confidence, *[stage.full for stage in out.stages])


def export_onnx(model: CascadeStereo, path: str | Path, metadata: dict[str, str] | None = None) -> Path:
    """Write ``model`` as ONNX to ``path`` (complete or not there). Height and width are
    dynamic; ``metadata`` (plus the preset) goes into the model's metadata_props."""
    import onnx

    path = Path(path)
    if path.suffix != ".onnx":
        raise ValueError(f"export path must end in .onnx, got {path}")
    preset = model.preset
    multiple = preset.input_multiple
    example = torch.rand(1, 3, 4 * multiple, 6 * multiple)
    wrapper = ExportedCascade(model).eval()
    tmp = path.with_name(f".{path.name}.tmp")
    path.parent.mkdir(parents=True, exist_ok=True)
    sizes = {2: "height", 3: "width"}
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # tracer notes on shape checks that are constant per preset
            torch.onnx.export(wrapper, (example, example.clone(), torch.tensor(float(preset.max_disparity))),
                              str(tmp), dynamo=False, opset_version=OPSET, input_names=list(INPUTS),
                              output_names=output_names(len(preset.stages)),
                              dynamic_axes={"left": sizes, "right": sizes,
                                            **{name: sizes for name in output_names(len(preset.stages))}})
        graph = onnx.load(str(tmp))
        for key, value in {"preset": preset.to_json(), **(metadata or {})}.items():
            entry = graph.metadata_props.add()
            entry.key, entry.value = key, value if isinstance(value, str) else json.dumps(value)
        onnx.save(graph, str(tmp))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path

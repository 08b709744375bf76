"""safetensors weights with the preset and provenance in the file's metadata (never pickle)."""
from __future__ import annotations

import json
import os
import tempfile
from importlib import resources
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from .presets import Preset, PresetError, load_preset, preset_from_json, presets

FORMAT = "casstereo-weights-1"
DEFAULT_PRESET = "light_cas"


class WeightsError(ValueError):
    """Weights that are missing, unreadable or do not fit the network; names the problem."""


def shipped_weights(preset: str) -> Path:
    """Where the package keeps the trained weights of a preset (the file may not exist)."""
    return Path(str(resources.files("casstereo_core") / "weights" / f"{preset}.safetensors"))


def save_weights(path: str | Path, state: dict[str, torch.Tensor], preset: Preset,
                 provenance: dict[str, object]) -> None:
    """Write atomically: a temp file in the same folder, then rename; complete or absent.

    provenance: recipe, steps, hardware, evaluation ... (JSON-serialisable values).
    """
    metadata = {"format": FORMAT, "preset": preset.to_json()}
    metadata.update({k: v if isinstance(v, str) else json.dumps(v, sort_keys=True)
                     for k, v in provenance.items()})
    write_safetensors(path, state, metadata)


def write_safetensors(path: str | Path, state: dict[str, torch.Tensor], metadata: dict[str, str]) -> None:
    """Write ``state`` and ``metadata`` atomically: a temp file in the same folder, then rename."""
    path = Path(path)
    tensors = {k: v.detach().to("cpu").contiguous() for k, v in state.items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    os.close(fd)
    try:
        save_file(tensors, tmp, metadata=metadata)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:  # an interrupt may land after the rename: the temp file is gone then
        Path(tmp).unlink(missing_ok=True)
        raise


def read_weights(path: str | Path) -> tuple[dict[str, torch.Tensor], Preset, dict[str, str]]:
    """Tensors, preset and metadata of a weights file."""
    tensors, metadata = read_safetensors(path, FORMAT)
    if "preset" not in metadata:
        raise WeightsError(f"{path}: metadata has no 'preset'")
    try:
        preset = preset_from_json(metadata["preset"], f"{path} metadata")
    except PresetError as exc:
        raise WeightsError(str(exc)) from None
    return tensors, preset, metadata


def read_safetensors(path: str | Path, file_format: str) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Tensors and metadata of a safetensors file whose metadata 'format' is ``file_format``."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"weights file not found: {path}")
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = dict(f.metadata() or {})
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError) as exc:
        raise WeightsError(f"{path}: not a readable safetensors file ({exc})") from None
    if metadata.get("format") != file_format:
        raise WeightsError(f"{path}: metadata 'format' is {metadata.get('format')!r}, expected {file_format!r}")
    return tensors, metadata


def runnable_preset(spec: Preset, path: str | Path) -> Preset:
    """The preset to run weights of preset ``spec`` (read from ``path``) with: the bundled
    preset of that name, whose inference settings are the package's (it must be the same
    network), or ``spec`` itself for a preset the package does not bundle."""
    if spec.name not in presets():
        return spec
    bundled = load_preset(spec.name)
    if not bundled.same_network(spec):
        raise WeightsError(f"{path}: its preset {spec.name!r} differs from the bundled preset of that name")
    return bundled


def load_into(model: torch.nn.Module, tensors: dict[str, torch.Tensor], source: str,
              fresh: tuple[str, ...] = ()) -> None:
    """Copy tensors into the model after checking every name and shape; the tensors of modules
    under ``fresh`` prefixes (such as "refinement.") may be absent and keep their initial
    values."""
    expected = model.state_dict()
    missing = sorted(k for k in set(expected) - set(tensors) if not k.startswith(fresh))
    unexpected = sorted(set(tensors) - set(expected))
    if missing:
        raise WeightsError(f"{source}: missing tensor {missing[0]!r} ({len(missing)} missing in all)")
    if unexpected:
        raise WeightsError(f"{source}: unexpected tensor {unexpected[0]!r} ({len(unexpected)} in all)")
    for name, value in expected.items():
        if name in tensors and tensors[name].shape != value.shape:
            raise WeightsError(f"{source}: tensor {name!r} has shape {tuple(tensors[name].shape)}, "
                               f"the network expects {tuple(value.shape)}")
    model.load_state_dict(tensors, strict=not fresh)

"""Model presets: YAML files in casstereo_core/presets, validated once at load."""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from importlib import resources
from typing import Any, Callable

import yaml

BACKBONES = ("gwcnet", "psmnet", "light")
CHOICES = {"aggregation": ("3d", "2d"), "correlation": ("dot", "cosine")}
BACKBONE_STRIDES = {"gwcnet": (2, 4), "psmnet": (2, 4), "light": (2, 4, 8)}


class PresetError(ValueError):
    """A preset that is missing, malformed or inconsistent; the message names the key."""


@dataclass(frozen=True)
class StageSpec:
    """One cascade stage.

    stride: feature stride of the stage's volume (4 = quarter resolution).
    planes: hypotheses D_k regressed per pixel; interval: I_k, in full-resolution pixels.
    volume_planes: planes actually built in the cost volume; its cost is interpolated along
      D to ``planes`` (the official implementation's D_k / scale).
    channels: correlation feature width; groups: group-wise correlation groups (0: none);
    concat: concatenation feature width per view (0: none).
    regularization_channels / hourglasses: the stage's own 3D regularisation.
    spread: widen the window by the local 3x3 disparity spread (refining stages only).
    aggregation: "3d" (hourglasses of 3D convolutions, the paper's) or "2d" (planes as
      channels of 2D hourglasses beside the left features; much cheaper on CPUs).
    correlation: "dot" (GwcNet's mean of products per group) or "cosine" (the same of
      per-group L2-normalised features: informative from the first step, so training
      leaves the predict-the-mean plateau sooner).
    single_modal_radius: at inference, the stage's disparity is the soft-argmin over the
      hypotheses within this many planes of the most probable one (single-modal weighting,
      Chen et al. 2019), so that where the distribution has two modes (a depth edge) the next
      window sits on one surface instead of between them; 0: over all planes. An inference
      setting: training regresses over all planes whatever it is, unless asked to use it
      (``casstereo train --single-modal``).
    volume_filter: channels of a 3D filter over a 2D-aggregation stage's volume (two 3D
      convolutions, a residual pair, one hourglass, a scoring head that starts at zero) whose
      scores add to the 2D heads': shift-equivariant matching along D beside the 2D context;
      0: none.
    candidates: planes of each of two more windows (a refining, 2D-aggregation stage only),
      centred on the lowest and the highest previous disparity within ``candidate_radius``
      pixels of the stage's pixel, at the stage's interval: at a depth edge the window then
      reaches the surface on the other side of it, which the previous stage may have placed a
      few pixels off. The stage regresses over the planes within its own window's width (plus a
      plane) of its most probable one, in training too; 0: none.
    candidate_radius: that neighbourhood's radius, in the stage's pixels (>= 1 with candidates).
    """

    stride: int
    planes: int
    interval: float
    volume_planes: int
    channels: int
    groups: int
    concat: int
    regularization_channels: int
    hourglasses: int
    spread: bool = False
    aggregation: str = "3d"
    correlation: str = "dot"
    single_modal_radius: int = 0
    volume_filter: int = 0
    candidates: int = 0
    candidate_radius: int = 0

    @property
    def upsample_planes(self) -> int:
        return self.planes // self.volume_planes

    @property
    def windows(self) -> tuple[int, ...]:
        """Planes of each window along D, in order: (candidates, planes, candidates) for a
        stage with neighbour candidates (low, own, high), else (planes,)."""
        return (self.candidates, self.planes, self.candidates) if self.candidates else (self.planes,)

    @property
    def hypothesis_count(self) -> int:
        """Hypotheses regressed per pixel, all windows together."""
        return sum(self.windows)

    @property
    def volume_channels(self) -> int:
        return self.groups + 2 * self.concat


@dataclass(frozen=True)
class RefinementSpec:
    """Refinement of the last stage's disparity at that stage's resolution, before its
    upsampling: a gated move towards a learned mix of its neighbours' disparities, guided by
    the left image and the warped right image's photometric error (``refinement.py``).

    channels: width of its 2D convolutions; dilations: one residual 3x3 convolution per entry
    (their sum sets the reach). In training the refined disparity is the last stage's final
    head and the unrefined one a head before it (``loss.head_weights``).
    """

    channels: int
    dilations: tuple[int, ...]


@dataclass(frozen=True)
class Preset:
    """A network preset: backbone, stages coarse to fine, max disparity, loss weights."""

    name: str
    description: str
    backbone: str
    max_disparity: float
    stages: tuple[StageSpec, ...]
    loss_weights: tuple[float, ...]
    refinement: RefinementSpec | None = None

    @property
    def input_multiple(self) -> int:
        """Inputs are padded to a multiple of this (two hourglass levels at the coarsest stride)."""
        return 4 * max(s.stride for s in self.stages)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["stages"] = [dataclasses.asdict(s) for s in self.stages]
        d["loss_weights"] = list(self.loss_weights)
        if self.refinement is None:
            del d["refinement"]
        else:
            d["refinement"]["dilations"] = list(self.refinement.dilations)
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    def over_all_planes(self) -> Preset:
        """This preset without its inference settings: every stage regresses over all planes."""
        return dataclasses.replace(self, stages=tuple(dataclasses.replace(s, single_modal_radius=0)
                                                      for s in self.stages))

    def same_network(self, other: Preset) -> bool:
        """Equal but for inference settings (``single_modal_radius``) and the description:
        the same weights train and load either way."""
        return (dataclasses.replace(self.over_all_planes(), description="")
                == dataclasses.replace(other.over_all_planes(), description=""))

    def cascade(self) -> Preset:
        """The cascade alone: no refinement, name, description or loss weights (what weights
        of another preset must match for ``casstereo train --init`` to start this one)."""
        return dataclasses.replace(self.over_all_planes(), name="", description="", refinement=None,
                                   loss_weights=())

    def additions_over(self, saved: Preset) -> list[str] | None:
        """Module prefixes of the optional parts (refinement, stages' volume filters, stages'
        neighbour candidates, more stacked hourglasses in a 3D stage) this preset has and
        ``saved`` lacks, when ``saved`` is this network with only those left out (its weights
        start this preset, those parts untrained, a stack's new hourglasses as identities:
        ``CostRegularization.continue_stack``); None when it differs in anything else."""
        if len(saved.stages) != len(self.stages):
            return None
        if saved.refinement is not None and saved.refinement != self.refinement:
            return None
        fresh = ["refinement."] if self.refinement is not None and saved.refinement is None else []
        stages = []
        for k, (mine, theirs) in enumerate(zip(self.stages, saved.stages)):
            if mine.volume_filter and not theirs.volume_filter:
                mine = dataclasses.replace(mine, volume_filter=0)
                fresh.append(f"stages.{k}.volume_filter.")
            if mine.candidates and not theirs.candidates:
                mine = dataclasses.replace(mine, candidates=0, candidate_radius=0)
                fresh.append(f"stages.{k}.regularization.candidate_scoring.")
            if mine.aggregation == "3d" and mine.hourglasses > theirs.hourglasses >= 1:
                fresh += [f"stages.{k}.regularization.{part}.{i}."
                          for i in range(theirs.hourglasses, mine.hourglasses) for part in ("hourglasses", "heads")]
                mine = dataclasses.replace(mine, hourglasses=theirs.hourglasses)
            stages.append(mine)
        same = dataclasses.replace(self.cascade(), stages=tuple(stages)).over_all_planes() == saved.cascade()
        return fresh if same else None

    def ranges_over(self, saved: Preset) -> bool:
        """Whether this preset is ``saved`` with another disparity range only: its max_disparity
        and first stage's planes differ, at the same interval and planes per volume plane, so the
        same weights run it (a 3D regularisation slides along any number of planes)."""
        mine, theirs = self.stages[0], saved.stages[0]
        if (mine.aggregation != "3d" or mine.interval != theirs.interval
                or mine.upsample_planes != theirs.upsample_planes):
            return False
        first = dataclasses.replace(mine, planes=theirs.planes, volume_planes=theirs.volume_planes)
        moved = dataclasses.replace(self, max_disparity=saved.max_disparity, stages=(first, *self.stages[1:]))
        return moved.cascade() == saved.cascade() and self.refinement == saved.refinement


_STAGE_TYPES: dict[str, type] = {f.name: f.type for f in dataclasses.fields(StageSpec)}
_STAGE_REQUIRED = [f.name for f in dataclasses.fields(StageSpec) if f.default is dataclasses.MISSING]
_TOP_KEYS = {"name", "description", "backbone", "max_disparity", "stages", "loss_weights", "refinement"}
_OPTIONAL_KEYS = {"description", "refinement"}
_REFINEMENT_KEYS = {"channels", "dilations"}


def _check_number(where: str, value: Any, kind: str) -> float | int | bool | str:
    if kind == "str":
        choices = CHOICES[where.rsplit(".", 1)[-1]]
        if value not in choices:
            raise PresetError(f"{where}: expected one of {', '.join(choices)}, got {value!r}")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise PresetError(f"{where}: expected true/false, got {value!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise PresetError(f"{where}: expected a number, got {value!r}")
    if kind == "int":
        if float(value) != int(value):
            raise PresetError(f"{where}: expected an integer, got {value!r}")
        return int(value)
    return float(value)


def _parse_stage(source: str, k: int, raw: Any) -> StageSpec:
    where = f"{source}: stages[{k}]"
    if not isinstance(raw, dict):
        raise PresetError(f"{where}: expected a mapping, got {type(raw).__name__}")
    unknown = set(raw) - set(_STAGE_TYPES)
    if unknown:
        raise PresetError(f"{where}: unknown key {sorted(unknown)[0]!r}")
    for key in _STAGE_REQUIRED:
        if key not in raw:
            raise PresetError(f"{where}.{key}: missing")
    values = {key: _check_number(f"{where}.{key}", value, _STAGE_TYPES[key])
              for key, value in raw.items()}
    stage = StageSpec(**values)
    for key in ("stride", "planes", "volume_planes", "channels", "regularization_channels"):
        if getattr(stage, key) <= 0:
            raise PresetError(f"{where}.{key}: must be positive, got {getattr(stage, key)}")
    for key in ("groups", "concat", "hourglasses", "single_modal_radius", "volume_filter", "candidates",
                "candidate_radius"):
        if getattr(stage, key) < 0:
            raise PresetError(f"{where}.{key}: must be >= 0, got {getattr(stage, key)}")
    if stage.interval <= 0:
        raise PresetError(f"{where}.interval: must be positive, got {stage.interval}")
    if stage.planes % stage.volume_planes:
        raise PresetError(f"{where}.planes: {stage.planes} is not a multiple of volume_planes {stage.volume_planes}")
    if stage.hourglasses and stage.aggregation == "3d" and stage.volume_planes % 4:
        raise PresetError(f"{where}.volume_planes: must be a multiple of 4 with hourglasses, got {stage.volume_planes}")
    if stage.volume_filter and stage.aggregation != "2d":
        raise PresetError(f"{where}.volume_filter: only a 2d-aggregation stage has one, this stage is 3d")
    if stage.volume_filter and stage.volume_planes % 4:
        raise PresetError(f"{where}.volume_planes: must be a multiple of 4 with a volume_filter, "
                          f"got {stage.volume_planes}")
    if stage.groups and stage.channels % stage.groups:
        raise PresetError(f"{where}.groups: {stage.channels} channels do not split into {stage.groups} groups")
    if stage.volume_channels == 0:
        raise PresetError(f"{where}: groups and concat are both 0, the stage has no cost volume")
    if stage.correlation == "cosine" and not stage.groups:
        raise PresetError(f"{where}.correlation: cosine needs group-wise correlation (groups > 0)")
    if k == 0 and stage.spread:
        raise PresetError(f"{where}.spread: the first stage spans the whole range and has no spread")
    if stage.candidates:
        if k == 0:
            raise PresetError(f"{where}.candidates: the first stage has no previous disparity to take them from")
        if stage.aggregation != "2d":
            raise PresetError(f"{where}.candidates: only a 2d-aggregation stage has them, this stage is 3d")
        if stage.volume_planes != stage.planes:
            raise PresetError(f"{where}.candidates: need volume_planes equal to planes, got "
                              f"{stage.volume_planes} and {stage.planes}")
        if stage.volume_filter:
            raise PresetError(f"{where}.candidates: a stage has either candidates or a volume_filter, not both")
        if stage.candidate_radius < 1:
            raise PresetError(f"{where}.candidate_radius: must be >= 1 with candidates, got {stage.candidate_radius}")
    elif stage.candidate_radius:
        raise PresetError(f"{where}.candidate_radius: set without candidates")
    return stage


def parse_preset(raw: Any, source: str = "preset") -> Preset:
    """Validate a preset mapping (as loaded from YAML); errors name the offending key."""
    if not isinstance(raw, dict):
        raise PresetError(f"{source}: expected a mapping at the top level")
    unknown = set(raw) - _TOP_KEYS
    if unknown:
        raise PresetError(f"{source}: unknown key {sorted(unknown)[0]!r}")
    for key in sorted(_TOP_KEYS - _OPTIONAL_KEYS):
        if key not in raw:
            raise PresetError(f"{source}.{key}: missing")
    if raw["backbone"] not in BACKBONES:
        raise PresetError(f"{source}.backbone: {raw['backbone']!r} is not one of {', '.join(BACKBONES)}")
    max_disparity = _check_number(f"{source}.max_disparity", raw["max_disparity"], "float")
    if max_disparity <= 0:
        raise PresetError(f"{source}.max_disparity: must be positive")
    if not isinstance(raw["stages"], list) or not 1 <= len(raw["stages"]) <= 4:
        raise PresetError(f"{source}.stages: expected a list of 1 to 4 stages")
    stages = tuple(_parse_stage(source, k, s) for k, s in enumerate(raw["stages"]))
    for k, stage in enumerate(stages):
        if stage.stride not in BACKBONE_STRIDES[raw["backbone"]]:
            raise PresetError(f"{source}: stages[{k}].stride: backbone {raw['backbone']} "
                              f"offers strides {BACKBONE_STRIDES[raw['backbone']]}, got {stage.stride}")
        if k and stage.stride > stages[k - 1].stride:
            raise PresetError(f"{source}: stages[{k}].stride: stages go coarse to fine, "
                              f"{stage.stride} follows {stages[k - 1].stride}")
    first = stages[0]
    if abs(first.planes * first.interval - max_disparity) > 1e-6:
        raise PresetError(f"{source}: stages[0]: planes x interval = {first.planes * first.interval:g} "
                          f"must equal max_disparity {max_disparity:g}")
    weights = raw["loss_weights"]
    if not isinstance(weights, list) or len(weights) != len(stages):
        raise PresetError(f"{source}.loss_weights: expected one weight per stage ({len(stages)})")
    weights = tuple(_check_number(f"{source}.loss_weights[{i}]", w, "float") for i, w in enumerate(weights))
    name = raw["name"]
    if not isinstance(name, str) or not name:
        raise PresetError(f"{source}.name: expected a non-empty string")
    refinement = _parse_refinement(source, raw["refinement"]) if raw.get("refinement") is not None else None
    return Preset(name=name, description=str(raw.get("description", "")), backbone=raw["backbone"],
                  max_disparity=max_disparity, stages=stages, loss_weights=weights, refinement=refinement)


def _parse_refinement(source: str, raw: Any) -> RefinementSpec:
    where = f"{source}.refinement"
    if not isinstance(raw, dict):
        raise PresetError(f"{where}: expected a mapping, got {type(raw).__name__}")
    if unknown := set(raw) - _REFINEMENT_KEYS:
        raise PresetError(f"{where}: unknown key {sorted(unknown)[0]!r}")
    if missing := _REFINEMENT_KEYS - set(raw):
        raise PresetError(f"{where}.{sorted(missing)[0]}: missing")
    channels = _check_number(f"{where}.channels", raw["channels"], "int")
    if channels <= 0:
        raise PresetError(f"{where}.channels: must be positive, got {channels}")
    if not isinstance(raw["dilations"], list) or not raw["dilations"]:
        raise PresetError(f"{where}.dilations: expected a non-empty list of positive integers")
    dilations = tuple(_check_number(f"{where}.dilations[{i}]", d, "int") for i, d in enumerate(raw["dilations"]))
    if min(dilations) <= 0:
        raise PresetError(f"{where}.dilations: must be positive, got {list(dilations)}")
    return RefinementSpec(channels=channels, dilations=dilations)


def _preset_files() -> dict[str, Any]:
    folder = resources.files("casstereo_core") / "presets"
    return {p.name[:-5]: p for p in folder.iterdir() if p.name.endswith(".yaml")}


def presets() -> list[str]:
    """Names of all bundled presets, sorted."""
    return sorted(_preset_files())


def _read_yaml(name: str) -> Any:
    """The mapping of bundled preset ``name``'s YAML file, as written (no base resolved)."""
    files = _preset_files()
    if name not in files:
        raise PresetError(f"unknown preset {name!r}; available: {', '.join(sorted(files))}")
    try:
        return yaml.safe_load(files[name].read_text())
    except yaml.YAMLError as exc:
        raise PresetError(f"presets/{name}.yaml: not valid YAML ({exc})") from None


def resolve_base(raw: Any, name: str, read: Callable[[str], Any] = _read_yaml) -> Any:
    """A preset mapping with its ``base`` key resolved: the named preset's mapping (its own base
    resolved first), whose top-level keys this one's replace. ``read`` gives a preset's mapping
    by name; an unknown base or a cycle is a PresetError naming the file's ``base`` key."""
    chain = [name]
    while isinstance(raw, dict) and "base" in raw:
        where = f"presets/{chain[-1]}.yaml.base"
        base = raw["base"]
        if not isinstance(base, str):
            raise PresetError(f"{where}: expected a preset name, got {base!r}")
        if base in chain:
            raise PresetError(f"{where}: presets form a cycle: {' -> '.join([*chain, base])}")
        try:
            inherited = read(base)
        except PresetError as exc:
            raise PresetError(f"{where}: {exc}") from None
        if not isinstance(inherited, dict):
            raise PresetError(f"{where}: presets/{base}.yaml is not a mapping")
        raw = {**inherited, **{k: v for k, v in raw.items() if k != "base"}}
        chain.append(base)
    return raw


def load_preset(name: str) -> Preset:
    """Load and validate a bundled preset by name (a ``base`` key names the preset it extends)."""
    source = f"presets/{name}.yaml"
    preset = parse_preset(resolve_base(_read_yaml(name), name), source)
    if preset.name != name:
        raise PresetError(f"{source}.name: {preset.name!r} differs from the file name")
    return preset


def preset_from_json(text: str, source: str) -> Preset:
    """A preset stored as JSON (weights metadata), validated like a YAML one."""
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as exc:
        raise PresetError(f"{source}: preset metadata is not valid JSON ({exc})") from None
    return parse_preset(raw, source)

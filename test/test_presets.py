"""Presets are data, validated at load, errors naming the key."""
import copy

import pytest

import casstereo_core
from casstereo_core.presets import PresetError, load_preset, parse_preset

SECOND = {"stride": 4, "planes": 8, "interval": 1, "volume_planes": 8, "channels": 32, "groups": 8,
          "concat": 0, "regularization_channels": 16, "hourglasses": 1, "aggregation": "2d"}


def _second(**keys):
    """An edit that gives BASE a refining 2D stage with these keys."""
    return lambda p: p.update(stages=[p["stages"][0], {**SECOND, **keys}], loss_weights=[1.0, 1.0])


BASE = {
    "name": "t", "backbone": "light", "max_disparity": 192,
    "stages": [{"stride": 8, "planes": 48, "interval": 4, "volume_planes": 12, "channels": 64, "groups": 8,
                "concat": 8, "regularization_channels": 16, "hourglasses": 1}],
    "loss_weights": [1.0],
}


def test_bundled_presets():
    names = casstereo_core.presets()
    assert {"gwcnet_cas", "psmnet_cas", "gwcnet", "psmnet", "light_cas"} <= set(names)
    cas = load_preset("gwcnet_cas")
    assert [(s.planes, s.interval, s.stride) for s in cas.stages] == [(48, 4, 4), (24, 1, 2)]
    assert cas.max_disparity == 192 and cas.loss_weights == (0.5, 2.0)
    assert [(s.channels, s.groups, s.concat) for s in cas.stages] == [(320, 40, 12), (160, 20, 6)]
    psm = load_preset("psmnet_cas")
    assert [(s.groups, 2 * s.concat) for s in psm.stages] == [(0, 64), (0, 32)]
    assert len(load_preset("gwcnet").stages) == 1 and len(load_preset("psmnet").stages) == 1


def test_unknown_preset_lists_choices():
    with pytest.raises(PresetError, match="unknown preset 'nope'.*gwcnet_cas"):
        load_preset("nope")


@pytest.mark.parametrize("edit, message", [
    (lambda p: p.pop("backbone"), r"\.backbone: missing"),
    (lambda p: p.update(backbone="vgg"), r"backbone: 'vgg' is not one of"),
    (lambda p: p["stages"][0].update(planes=50), r"stages\[0\]\.planes: 50 is not a multiple"),
    (lambda p: p["stages"][0].update(groups=7), r"stages\[0\]\.groups"),
    (lambda p: p["stages"][0].update(colour=1), r"stages\[0\]: unknown key 'colour'"),
    (lambda p: p["stages"][0].update(interval="x"), r"stages\[0\]\.interval: expected a number"),
    (lambda p: p["stages"][0].update(stride=16), r"stages\[0\]\.stride"),
    (lambda p: p.update(loss_weights=[1, 2]), r"loss_weights: expected one weight per stage"),
    (lambda p: p.update(max_disparity=100), r"planes x interval = 192 must equal max_disparity 100"),
    (lambda p: p.update(extra=1), r"unknown key 'extra'"),
    (lambda p: p["stages"][0].update(correlation="l1"), r"stages\[0\]\.correlation: expected one of dot, cosine"),
    (lambda p: p["stages"][0].update(groups=0, concat=4, correlation="cosine"), r"cosine needs group-wise"),
    (lambda p: p["stages"][0].update(aggregation="1d"), r"stages\[0\]\.aggregation: expected one of 3d, 2d"),
    (lambda p: p["stages"][0].update(single_modal_radius=-1), r"stages\[0\]\.single_modal_radius: must be >= 0"),
    (lambda p: p["stages"][0].update(volume_filter=8), r"stages\[0\]\.volume_filter: only a 2d-aggregation stage"),
    (lambda p: p["stages"][0].update(volume_filter=-1), r"stages\[0\]\.volume_filter: must be >= 0"),
    (lambda p: p["stages"][0].update(aggregation="2d", volume_filter=8, volume_planes=6, planes=48),
     r"stages\[0\]\.volume_planes: must be a multiple of 4 with a volume_filter"),
    (lambda p: p["stages"][0].update(candidates=4, candidate_radius=2, aggregation="2d", volume_planes=48),
     r"stages\[0\]\.candidates: the first stage has no previous"),
    (_second(candidates=4, candidate_radius=2, aggregation="3d"),
     r"stages\[1\]\.candidates: only a 2d-aggregation stage"),
    (_second(candidates=4, candidate_radius=2, volume_planes=4),
     r"stages\[1\]\.candidates: need volume_planes equal to planes"),
    (_second(candidates=4, candidate_radius=2, volume_filter=8), r"stages\[1\]\.candidates: a stage has either"),
    (_second(candidates=4),
     r"stages\[1\]\.candidate_radius: must be >= 1 with candidates"),
    (_second(candidate_radius=2), r"stages\[1\]\.candidate_radius: set without candidates"),
    (_second(candidates=-1), r"stages\[1\]\.candidates: must be >= 0"),
    (lambda p: p.update(refinement=[16]), r"refinement: expected a mapping"),
    (lambda p: p.update(refinement={"channels": 16}), r"refinement\.dilations: missing"),
    (lambda p: p.update(refinement={"channels": 0, "dilations": [1]}), r"refinement\.channels: must be positive"),
    (lambda p: p.update(refinement={"channels": 8, "dilations": [1, 0]}), r"refinement\.dilations: must be positive"),
    (lambda p: p.update(refinement={"channels": 8, "dilations": [1], "gain": 2}), r"refinement: unknown key 'gain'"),
])
def test_validation_names_the_key(edit, message):
    raw = copy.deepcopy(BASE)
    edit(raw)
    with pytest.raises(PresetError, match=message):
        parse_preset(raw, "x.yaml")
    parse_preset(copy.deepcopy(BASE))
    two = copy.deepcopy(BASE)
    _second(candidates=4, candidate_radius=2)(two)
    assert parse_preset(two).stages[1].windows == (4, 8, 4)


def test_single_modal_radius_is_an_inference_setting():
    import dataclasses
    light = load_preset("light_cas")
    assert [s.single_modal_radius for s in light.stages] == [4, 4, 0]
    plain = light.over_all_planes()
    assert plain != light and plain.same_network(light)
    other = dataclasses.replace(light, stages=(dataclasses.replace(light.stages[0], planes=24, interval=8),
                                               *light.stages[1:]))
    assert not other.same_network(light)


def test_a_description_does_not_make_another_network():
    """Weights saved before a preset's description was reworded still load and resume."""
    import dataclasses
    light = load_preset("light_cas")
    assert dataclasses.replace(light, description="reworded").same_network(light)
    assert not dataclasses.replace(light, max_disparity=96.0).same_network(light)


def test_refinement_is_part_of_the_network_and_survives_json():
    from casstereo_core.presets import preset_from_json
    light, refined = load_preset("light_cas"), load_preset("light_cas_refine")
    assert light.refinement is None and refined.refinement.dilations == (1, 2, 4, 8, 1, 1)
    assert not refined.same_network(light) and refined.cascade() == light.cascade()
    assert preset_from_json(refined.to_json(), "x") == refined
    assert "refinement" not in light.to_dict() and preset_from_json(light.to_json(), "x") == light


def test_added_parts_are_named_by_their_modules():
    """Weights of light_cas start light_cas_refine, light_cas_hybrid, light_cas_candidates or light_cas_stacked
    (their added parts untrained); no other pairing passes."""
    import dataclasses
    light, refined, hybrid = (load_preset(n) for n in ("light_cas", "light_cas_refine", "light_cas_hybrid"))
    assert hybrid.stages[1].volume_filter == 8 and not hybrid.same_network(light)
    assert hybrid.additions_over(light) == ["stages.1.volume_filter."]
    assert refined.additions_over(light) == ["refinement."] and light.additions_over(light) == []
    assert light.additions_over(hybrid) is None and light.additions_over(refined) is None
    assert hybrid.additions_over(refined) is None and load_preset("gwcnet_cas").additions_over(light) is None
    candidates = load_preset("light_cas_candidates")
    assert candidates.stages[2].windows == (6, 8, 6) and candidates.stages[2].hypothesis_count == 20
    assert candidates.additions_over(light) == ["stages.2.regularization.candidate_scoring."]
    assert light.additions_over(candidates) is None
    wider = dataclasses.replace(hybrid, stages=(*hybrid.stages[:2], dataclasses.replace(hybrid.stages[2], planes=16)))
    assert wider.additions_over(light) is None
    stacked = load_preset("light_cas_stacked")
    assert stacked.additions_over(light) == ["stages.0.regularization.hourglasses.1.",
                                             "stages.0.regularization.heads.1."]
    assert light.additions_over(stacked) is None and stacked.additions_over(candidates) is None


def test_base_extends_another_preset_and_names_its_problems():
    from casstereo_core.presets import resolve_base
    light, refined = load_preset("light_cas"), load_preset("light_cas_refine")
    assert refined.stages == light.stages and refined.loss_weights == light.loss_weights
    files = {"t": BASE, "loop1": {"base": "loop2"}, "loop2": {"base": "loop1"}, "list": [1]}

    def read(name):
        if name not in files:
            raise PresetError(f"unknown preset {name!r}")
        return copy.deepcopy(files[name])

    child = resolve_base({"base": "t", "name": "u", "loss_weights": [2.0]}, "u", read)
    assert "base" not in child and child["stages"] == BASE["stages"] and child["loss_weights"] == [2.0]
    assert parse_preset(child).name == "u" and BASE["name"] == "t"
    for raw, message in [({"base": "nope"}, r"presets/x\.yaml\.base: unknown preset 'nope'"),
                         ({"base": 3}, r"presets/x\.yaml\.base: expected a preset name"),
                         ({"base": "loop1"}, r"presets/loop2\.yaml\.base: presets form a cycle: x -> loop1 -> loop2 -> loop1"),
                         ({"base": "list"}, r"presets/list\.yaml is not a mapping")]:
        with pytest.raises(PresetError, match=message):
            resolve_base(raw, "x", read)

"""Tests of the procedural stereo data generator (real rendering, small images)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import skimage.data
import torch

from casstereo_core.data import (
    HELDOUT_SEED_BASE, TUNING_SEED_BASE, ProceduralStereoDataset, SceneConfig, StereoSample, heldout_set,
    render_pair,
)
from casstereo_core.data.camera import JPEG_QUALITY, camera_effects, jpeg_compress, training_effects
from casstereo_core.data.scenes import build_layers, make_layer, render_layers
from casstereo_core.data.textures import FORBIDDEN_PHOTOS, PHOTO_NAMES, photo_bank, random_texture

H, W, MAX_D = 96, 192, 48.0


def _arrays(sample: StereoSample) -> list[np.ndarray]:
    return [sample.left, sample.right, sample.disparity, sample.occlusion, sample.disparity_right]


def _warp_right_to_left(sample: StereoSample) -> np.ndarray:
    """Right view sampled at (x - d(x), y) for every left pixel: HxWx3 float32."""
    h, w = sample.disparity.shape
    map_x = (np.arange(w, dtype=np.float32)[None, :] - sample.disparity).astype(np.float32)
    map_y = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w)).astype(np.float32)
    return cv2.remap(sample.right, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float32)


def _colour_error(sample: StereoSample) -> np.ndarray:
    return np.abs(_warp_right_to_left(sample) - sample.left.astype(np.float32)).mean(axis=2)


@pytest.fixture(scope="module")
def clean_samples() -> list[StereoSample]:
    return [render_pair(seed, H, W, MAX_D, augment=False) for seed in range(6)]


def test_same_seed_same_arrays_and_different_seeds_differ() -> None:
    first, again = render_pair(11, H, W, MAX_D), render_pair(11, H, W, MAX_D)
    for a, b in zip(_arrays(first), _arrays(again)):
        np.testing.assert_array_equal(a, b)
    other = render_pair(12, H, W, MAX_D)
    assert not np.array_equal(first.left, other.left)
    assert not np.array_equal(first.disparity, other.disparity)


def test_augmentation_changes_views_but_not_ground_truth() -> None:
    clean, augmented = render_pair(3, H, W, MAX_D, augment=False), render_pair(3, H, W, MAX_D, augment=True)
    np.testing.assert_array_equal(clean.disparity, augmented.disparity)
    np.testing.assert_array_equal(clean.occlusion, augmented.occlusion)
    assert not np.array_equal(clean.left, augmented.left)
    assert not np.array_equal(clean.right, augmented.right)


@pytest.mark.parametrize("height,width,max_disparity", [(96, 192, 48.0), (75, 133, 8.0), (64, 256, 192.0)])
def test_shapes_dtypes_and_disparity_range(height: int, width: int, max_disparity: float) -> None:
    for seed in range(4):
        s = render_pair(seed, height, width, max_disparity)
        assert s.seed == seed
        assert s.left.shape == s.right.shape == (height, width, 3)
        assert s.left.dtype == s.right.dtype == np.uint8
        assert s.disparity.shape == s.occlusion.shape == s.disparity_right.shape == (height, width)
        assert s.disparity.dtype == np.float32 and s.occlusion.dtype == bool
        assert np.isfinite(s.disparity).all() and np.isfinite(s.disparity_right).all()
        assert s.disparity.min() >= 0.0
        assert s.disparity.max() <= 1.1 * max_disparity + 1e-3


@pytest.mark.parametrize("config,height,width,max_disparity", [
    (SceneConfig(p_room=1.0, p_curved=1.0, p_holes=1.0), 48, 96, 48.0),
    (SceneConfig(p_room=1.0, p_near_background=1.0, p_beyond_range=1.0, p_small_range=0.0), 48, 96, 48.0),
    (SceneConfig(p_room=1.0, p_near_background=1.0), 40, 80, 1000.0),
    (SceneConfig(p_thin=1.0), 8, 300, 100.0),
    (SceneConfig(p_thin=0.0, p_lattice=1.0), 48, 96, 48.0),
    (SceneConfig(p_thin=0.0, p_foliage=1.0), 48, 96, 48.0),
])
def test_extreme_configs_leave_no_holes(config: SceneConfig, height: int, width: int, max_disparity: float) -> None:
    for seed in range(10):
        s = render_pair(seed, height, width, max_disparity, config=config, augment=False)
        assert np.isfinite(s.disparity).all() and np.isfinite(s.disparity_right).all()
        assert 0.0 <= s.disparity.min() and s.disparity.max() <= 1.1 * max_disparity + 1e-3


def test_scene_disparity_ranges_are_varied() -> None:
    peaks = [render_pair(seed, 40, 80, 64.0, augment=False).disparity.max() for seed in range(40)]
    assert min(peaks) < 0.35 * 64 and max(peaks) > 0.8 * 64


def test_simple_scene_set_stays_in_half_the_range() -> None:
    from casstereo_core.data import SCENE_SETS
    simple = [render_pair(seed, 40, 80, 64.0, config=SCENE_SETS["simple"], augment=False).disparity.max()
              for seed in range(40)]
    assert max(simple) <= 0.5 * 64 + 1e-3
    assert np.mean(simple) < np.mean([render_pair(seed, 40, 80, 64.0, augment=False).disparity.max()
                                      for seed in range(40)])


def _edge_share(config: SceneConfig) -> float:
    """Share of pixels beside a ground-truth disparity step of more than 1 px, 12 scenes."""
    steps = []
    for seed in range(12):
        d = render_pair(seed, 96, 192, 64.0, config=config, augment=False).disparity
        steps.append(np.abs(np.diff(np.nan_to_num(d), axis=1)) > 1.0)
    return float(np.mean(steps))


def test_clutter_scenes_have_more_depth_edges() -> None:
    from casstereo_core.data import SCENE_SETS
    assert _edge_share(SCENE_SETS["clutter"]) > 1.5 * _edge_share(SCENE_SETS["full"])


_ONE_LARGE_OBJECT = dict(object_count=(1, 1), object_size=(0.6, 0.8), p_room=0.0, p_thin=0.0, p_textureless=0.0)


def _steps_and_colour_error(config: SceneConfig, h: int = 128, w: int = 256) -> tuple[float, float]:
    """Depth steps (> 1 px) per row and the views' mean colour error at visible pixels, 16 clean scenes."""
    counts, colour = [], []
    for seed in range(16):
        s = render_pair(seed, h, w, MAX_D, config=config, augment=False)
        counts.append((np.abs(np.diff(s.disparity, axis=1)) > 1.0).sum() / h)
        core = cv2.erode((~s.occlusion).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        colour.append(_colour_error(s)[core].mean())
    return float(np.mean(counts)), float(np.mean(colour))


def test_lattices_show_the_scene_behind_between_their_bars() -> None:
    lattice = _steps_and_colour_error(SceneConfig(p_lattice=1.0, **_ONE_LARGE_OBJECT))
    solid = _steps_and_colour_error(SceneConfig(**_ONE_LARGE_OBJECT))
    assert lattice[0] > 4 * solid[0], (lattice, solid)
    # the views agree on the bars as on solid surfaces (the backgrounds' textures set the level)
    assert lattice[1] < 1.5 * solid[1] + 0.5, (lattice, solid)


def test_plants_are_leaves_at_their_own_depths_with_the_scene_between_them() -> None:
    config = SceneConfig(p_foliage=1.0, **_ONE_LARGE_OBJECT)
    plant, solid = _steps_and_colour_error(config), _steps_and_colour_error(SceneConfig(**_ONE_LARGE_OBJECT))
    assert plant[0] > 2 * solid[0], (plant, solid)
    assert plant[1] < 1.5 * solid[1] + 0.5, (plant, solid)
    for seed in range(8):  # the background plane, then 6-40 leaves at spread depths
        leaves = build_layers(np.random.default_rng(seed), config, 128, 256, MAX_D)[1:]
        assert 6 <= len(leaves) <= 40
        depths = [float(np.median(leaf.disparity)) for leaf in leaves]
        assert np.ptp(depths) > 0.01 * max(depths), depths


def test_foliage_scenes_are_detailed_scenes_with_plants() -> None:
    from casstereo_core.data import SCENE_SETS
    foliage, detailed = SCENE_SETS["foliage"], SCENE_SETS["detailed"]
    assert foliage.p_foliage > 0.0 and foliage.texture_scales == detailed.texture_scales
    # at p_foliage 0 no plant is drawn for, so the full scenes (and the held-out set) render as
    # before plants existed; any chance above 0 draws once per object and changes the scene
    unset = render_pair(3, 64, 128, MAX_D, config=SceneConfig(p_foliage=0.0), augment=False)
    drawn = render_pair(3, 64, 128, MAX_D, config=SceneConfig(p_foliage=1e-12), augment=False)
    assert not np.array_equal(unset.left, drawn.left)


def test_right_view_matches_left_at_visible_pixels_only(clean_samples: list[StereoSample]) -> None:
    visible_errors, occluded_errors = [], []
    for s in clean_samples:
        error = _colour_error(s)
        in_frame = np.arange(W)[None, :] - s.disparity >= 1.0
        core = cv2.erode((~s.occlusion).astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        visible_errors.append(error[core].mean())
        occluded = s.occlusion & in_frame
        if occluded.sum() > 50:
            occluded_errors.append(error[occluded].mean())
    assert max(visible_errors) < 4.0, visible_errors
    assert occluded_errors and np.mean(occluded_errors) > 5 * np.mean(visible_errors), occluded_errors


def test_occlusion_mask_consistent_with_right_disparity(clean_samples: list[StereoSample]) -> None:
    for s in clean_samples:
        x_right = np.rint(np.arange(W)[None, :] - s.disparity).astype(int)
        seen = np.take_along_axis(s.disparity_right, np.clip(x_right, 0, W - 1), axis=1)
        visible = ~s.occlusion
        assert s.occlusion[x_right < 0].all()
        assert (seen[visible] <= s.disparity[visible] + 1.0).all()
        same_surface = np.abs(seen - s.disparity) < 1.0
        assert same_surface[visible].mean() > 0.97
        assert 0.0 < s.occlusion.mean() < 0.6


def _flat_layer(x0: int, y0: int, h: int, w: int, disparity: float, value: int) -> object:
    texture = np.full((h, w + 1, 3), value, np.uint8)
    texture[:, ::2] //= 2  # vertical stripes so matching is unambiguous
    return make_layer(x0, y0, np.ones((h, w), np.float32), texture, (0.0, 0.0, disparity))


def test_handmade_square_occludes_exactly_its_disparity_jump() -> None:
    background = _flat_layer(0, 0, 40, 120, 4.0, 200)
    square = _flat_layer(50, 10, 20, 20, 14.0, 90)
    s = render_layers([background, square], 40, 80)
    assert np.all(s.disparity[10:30, 50:70] == 14.0) and s.disparity[0, 0] == 4.0
    np.testing.assert_array_equal(s.right[10:30, 36:56], s.left[10:30, 50:70])
    assert s.occlusion[20, 40:50].all() and not s.occlusion[20, 52:80].any()  # half-occlusion 10 px wide
    assert s.occlusion[20, :4].all() and not s.occlusion[20, 5:40].any()  # left border


def test_curved_layer_right_view_is_geometrically_consistent() -> None:
    h, w = 48, 96
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    bump = 8.0 * (1.0 - ((xs - w / 2) / (w / 2)) ** 2)  # |d bump / dx| <= 0.34
    rng = np.random.default_rng(0)
    texture = random_texture(rng, h, w + 1, p_flat=0.0)
    layer = make_layer(0, 0, np.ones((h, w), np.float32), texture, (0.1, 0.02, 3.0), bump=bump)
    s = render_layers([layer], h, w)
    x_right = np.arange(w, dtype=np.float32)[None, :]
    source = x_right + s.disparity_right  # left x that each right pixel sees
    expected = 0.1 * source + 0.02 * ys + 3.0 + 8.0 * (1.0 - ((source - w / 2) / (w / 2)) ** 2)
    inside = source < w - 1
    assert np.abs(s.disparity_right - expected)[inside].max() < 0.05


def test_camera_effects_are_deterministic_and_keep_format() -> None:
    s = render_pair(5, H, W, MAX_D, augment=False)
    for effect in (camera_effects, training_effects):
        a = effect(s.left, s.right, np.random.default_rng(1))
        b = effect(s.left, s.right, np.random.default_rng(1))
        for x, y in zip(a, b):
            assert x.shape == (H, W, 3) and x.dtype == np.uint8
            np.testing.assert_array_equal(x, y)


def test_low_noise_pairs_carry_less_sensor_noise() -> None:
    """On a flat grey scene only the sensor noise makes pixels differ from their neighbours."""
    flat = np.full((64, 64, 3), 128, np.uint8)

    def roughness(low_noise: float) -> float:
        total = 0.0
        for seed in range(30):
            _, right = training_effects(flat, flat, np.random.default_rng(seed), low_noise)
            total += float(np.abs(np.diff(right.astype(np.float32), axis=1)).mean())
        return total

    assert roughness(1.0) < 0.5 * roughness(0.0)
    quiet = camera_effects(flat, flat, np.random.default_rng(3), noise=0.25)[1].astype(np.float32)
    loud = camera_effects(flat, flat, np.random.default_rng(3))[1].astype(np.float32)
    assert 0.0 < np.abs(np.diff(quiet, axis=1)).mean() < np.abs(np.diff(loud, axis=1)).mean()


def test_jpeg_pairs_are_the_same_pairs_compressed_last() -> None:
    """--jpeg 0 draws nothing (runs before the option keep their pairs); a compressed pair is the
    uncompressed one through JPEG at one quality of JPEG_QUALITY for both views."""
    sample = render_pair(5, H, W, MAX_D, augment=False)
    compressed = 0
    for seed in range(8):
        plain = training_effects(sample.left, sample.right, np.random.default_rng(seed))
        for x, y in zip(plain, training_effects(sample.left, sample.right, np.random.default_rng(seed), jpeg=0.0)):
            np.testing.assert_array_equal(x, y)
        left, right = training_effects(sample.left, sample.right, np.random.default_rng(seed), jpeg=1.0)
        qualities = [q for q in range(JPEG_QUALITY[0], JPEG_QUALITY[1] + 1)
                     if np.array_equal(left, jpeg_compress(plain[0], q))
                     and np.array_equal(right, jpeg_compress(plain[1], q))]
        assert qualities, f"seed {seed}: not the plain pair through JPEG at one quality"
        compressed += not np.array_equal(left, plain[0])
    assert compressed == 8
    assert np.abs(jpeg_compress(sample.left, 30).astype(int) - sample.left).mean() > \
        np.abs(jpeg_compress(sample.left, 95).astype(int) - sample.left).mean() > 0


def test_compressed_heldout_pairs_keep_scene_and_ground_truth() -> None:
    clean, compressed = heldout_set(2, 48, 96, 32.0), heldout_set(2, 48, 96, 32.0, jpeg_quality=60)
    for a, b in zip(clean, compressed):
        np.testing.assert_array_equal(a.disparity, b.disparity)
        np.testing.assert_array_equal(b.left, jpeg_compress(a.left, 60))
        np.testing.assert_array_equal(b.right, jpeg_compress(a.right, 60))
    with pytest.raises(ValueError, match="JPEG quality 0: between 1 and 100"):
        heldout_set(1, 48, 96, 32.0, jpeg_quality=0)


def test_texture_bank_excludes_stereo_test_data() -> None:
    assert "stereo_motorcycle" in FORBIDDEN_PHOTOS
    assert "stereo_motorcycle" not in PHOTO_NAMES
    bank = photo_bank()
    assert [p.name for p in bank] == list(PHOTO_NAMES)
    motorcycle = skimage.data.stereo_motorcycle()[:2]
    for photo in bank:
        for view in motorcycle:
            assert not (photo.levels[0].shape == view.shape and np.array_equal(photo.levels[0], view))


def test_textures_are_deterministic_uint8() -> None:
    a = random_texture(np.random.default_rng(7), 33, 57, scale=1.3)
    b = random_texture(np.random.default_rng(7), 33, 57, scale=1.3)
    assert a.shape == (33, 57, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)


def test_heldout_set_is_deterministic_and_outside_training_seeds() -> None:
    first, again = heldout_set(2, 48, 96, 32.0), heldout_set(2, 48, 96, 32.0)
    assert [s.seed for s in first] == [HELDOUT_SEED_BASE, HELDOUT_SEED_BASE + 1]
    tuning = heldout_set(2, 48, 96, 32.0, base=TUNING_SEED_BASE)
    assert [s.seed for s in tuning] == [TUNING_SEED_BASE, TUNING_SEED_BASE + 1]
    assert not np.array_equal(tuning[0].left, first[0].left)
    for a, b in zip(first, again):
        for x, y in zip(_arrays(a), _arrays(b)):
            np.testing.assert_array_equal(x, y)
    assert first[0].left.shape == (48, 96, 3)
    full = heldout_set(2, 48, 96, 32.0, config=SceneConfig())
    assert all(np.array_equal(a.left, b.left) for a, b in zip(first, full))
    from casstereo_core.data import SCENE_SETS
    plants = heldout_set(2, 48, 96, 32.0, config=SCENE_SETS["foliage"])  # same seeds, another scene set
    assert [s.seed for s in plants] == [s.seed for s in first] and not np.array_equal(plants[0].left, first[0].left)
    with pytest.raises(ValueError, match="below the tuning and held-out seeds"):
        ProceduralStereoDataset(10, 48, 96, base_seed=TUNING_SEED_BASE - 5)
    assert len(ProceduralStereoDataset(10, 48, 96, base_seed=TUNING_SEED_BASE - 10)) == 10


def test_dataset_items() -> None:
    ds = ProceduralStereoDataset(3, 48, 96, max_disparity=24.0, base_seed=40)
    assert len(ds) == 3
    item = ds[1]
    assert set(item) == {"left", "right", "disparity"}
    assert item["left"].shape == item["right"].shape == (3, 48, 96)
    assert item["disparity"].shape == (48, 96)
    assert all(v.dtype == torch.float32 for v in item.values())
    assert 0.0 <= float(item["left"].min()) and float(item["right"].max()) <= 1.0
    reference = render_pair(41, 48, 96, 24.0)
    np.testing.assert_array_equal(item["disparity"].numpy(), reference.disparity)
    np.testing.assert_allclose(item["left"].permute(1, 2, 0).numpy() * 255.0, reference.left, atol=1e-3)
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=2)))
    assert batch["left"].shape == (2, 3, 48, 96)
    with pytest.raises(IndexError):
        ds[3]


@pytest.mark.parametrize("kwargs,field", [
    ({"p_room": 1.5}, "p_room"),
    ({"object_count": (5, 2)}, "object_count"),
    ({"main_range": (0.8, 0.2)}, "main_range"),
    ({"beyond_factor": 0.5}, "beyond_factor"),
    ({"p_small_range": 0.7, "p_beyond_range": 0.6}, "p_beyond_range"),
])
def test_scene_config_validation_names_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        SceneConfig(**kwargs)


def test_scene_config_knobs_take_effect() -> None:
    bare = SceneConfig(object_count=(0, 0), p_room=0.0, p_textureless=1.0, scale_log2=(0.0, 0.0))
    s = render_pair(2, H, W, MAX_D, config=bare, augment=False)
    slope_x = np.diff(s.disparity, axis=1)
    assert np.ptp(slope_x) < 1e-3  # a single background plane
    assert np.abs(np.diff(s.left.astype(np.float32), axis=1)).mean() < 3.0  # textureless: faint noise only


def _local_contrast(config: SceneConfig) -> float:
    """Median 9x9 grey standard deviation of 8 clean left views."""
    values = []
    for seed in range(8):
        grey = cv2.cvtColor(render_pair(seed, 96, 192, 64.0, config=config, augment=False).left,
                            cv2.COLOR_RGB2GRAY).astype(np.float32)
        mean, square = cv2.blur(grey, (9, 9)), cv2.blur(grey * grey, (9, 9))
        values.append(np.sqrt(np.maximum(square - mean * mean, 0.0)))
    return float(np.median(values))


def test_detailed_scenes_keep_more_texture_detail() -> None:
    from casstereo_core.data import SCENE_SETS
    assert _local_contrast(SCENE_SETS["detailed"]) > 1.2 * _local_contrast(SCENE_SETS["full"])


def test_mixed_scenes_take_full_and_detailed_in_turn_by_seed() -> None:
    from casstereo_core.data import SCENE_SETS
    from casstereo_core.data.scenes import SceneMix
    mixed = SCENE_SETS["mixed"]
    for seed in (10, 11):
        own = SCENE_SETS["full" if seed % 2 == 0 else "detailed"]
        other = SCENE_SETS["detailed" if seed % 2 == 0 else "full"]
        sample = render_pair(seed, 48, 96, 64.0, config=mixed, augment=False)
        assert np.array_equal(sample.left, render_pair(seed, 48, 96, 64.0, config=own, augment=False).left)
        assert not np.array_equal(sample.left, render_pair(seed, 48, 96, 64.0, config=other, augment=False).left)
    with pytest.raises(ValueError, match="at least one"):
        SceneMix(())

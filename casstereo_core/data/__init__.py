"""Procedural training data for casstereo: layered stereo scenes with exact ground truth."""

from .dataset import ProceduralStereoDataset, render_pair
from .heldout import HELDOUT_SEED_BASE, TUNING_SEED_BASE, heldout_set
from .scenes import SCENE_SETS, SceneConfig, StereoSample

__all__ = [
    "HELDOUT_SEED_BASE",
    "TUNING_SEED_BASE",
    "SCENE_SETS",
    "ProceduralStereoDataset",
    "SceneConfig",
    "StereoSample",
    "heldout_set",
    "render_pair",
]

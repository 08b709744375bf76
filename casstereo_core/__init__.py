"""casstereo_core: cascade cost-volume stereo in pure PyTorch (no ROS)."""
from .estimator import StereoEstimator, StereoOutput
from .presets import presets

__all__ = ["StereoEstimator", "StereoOutput", "presets"]

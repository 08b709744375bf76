"""The network's input scale: the factor its input is resized by (outputs stay at the input's size)."""
from __future__ import annotations

# The largest scale that "auto" picks, chosen among 1.5, 1.75 and 2 on the tuning pairs
# rendered with smaller disparity ranges (README, Input scale).
MAX_FILL_SCALE = 1.5


def range_fill_scale(max_disparity: float | None, network_range: float) -> float:
    """The network input scale at which a scene's disparities, up to ``max_disparity`` input
    pixels, fill the network's ``network_range``: network_range / max_disparity, at most
    MAX_FILL_SCALE (below 1 when the scene's range is the larger); 1 when it is unknown (None).
    A scene of small disparities then gets the network's resolution of a closer one."""
    if max_disparity is None:
        return 1.0
    return min(MAX_FILL_SCALE, network_range / max_disparity)


def input_scale(text: str) -> float | str:
    """A command line's network input scale: "auto" or a number (an argparse type)."""
    return text if text == "auto" else float(text)

"""Per-stage hypothesis planes: centring, plane count, range, interval, volume planes."""
import torch

from casstereo_core.hypotheses import (local_spread, residual_hypotheses, uniform_hypotheses,
                                       volume_hypotheses)


def test_uniform_planes_span_the_range():
    h = uniform_hypotheses(48, 4.0, torch.zeros(2, 7, 5, 6))
    assert h.shape == (2, 48, 5, 6)
    assert h[0, 0, 0, 0] == 0 and h[0, -1, 0, 0] == 188 and torch.all(h.diff(dim=1) == 4)


def test_residual_planes_centre_on_previous_prediction():
    center = torch.tensor([[[[50.0, 100.25], [12.0, 170.5]]]])
    h = residual_hypotheses(center, 24, 1.0, 192.0)
    assert h.shape == (1, 24, 2, 2)
    assert torch.allclose(h.mean(dim=1, keepdim=True), center)
    assert torch.allclose(h.diff(dim=1), torch.ones(1, 23, 2, 2))


def test_window_shifts_inside_range_keeping_planes():
    center = torch.tensor([[[[0.0, 3.0, 190.0, 192.0]]]])
    h = residual_hypotheses(center, 24, 1.0, 192.0)
    assert h.shape[1] == 24
    assert h.min() >= 0 and h.max() <= 192
    assert torch.allclose(h.diff(dim=1), torch.ones(1, 23, 1, 4))
    assert torch.all(h[:, 0, 0, :2] == 0)
    assert torch.all(h[:, -1, 0, 2:] == 192)


def test_spread_widens_window():
    prev = torch.zeros(1, 1, 5, 5)
    prev[..., 2:, :] = 60.0
    spread = local_spread(prev)
    assert spread[0, 0, 2, 2] == 60 and spread[0, 0, 0, 0] == 0
    h = residual_hypotheses(prev, 8, 1.0, 192.0, spread)
    assert torch.allclose(h[0, :, 0, 0].diff(), torch.ones(7))
    assert torch.allclose(h[0, :, 2, 2].diff(), torch.full((7,), 7.5))
    assert h.min() >= 0


def test_window_wider_than_range_is_squeezed_not_truncated():
    h = residual_hypotheses(torch.full((1, 1, 1, 1), 5.0), 16, 4.0, 30.0)
    assert h.shape[1] == 16 and h.min() >= 0 and h.max() <= 30 + 1e-5


def test_volume_planes_are_group_means():
    h = uniform_hypotheses(48, 4.0, torch.zeros(1, 1, 2, 2))
    v = volume_hypotheses(h, 4)
    assert v.shape == (1, 12, 2, 2)
    assert v[0, 0, 0, 0] == 6 and torch.all(v.diff(dim=1) == 16)


def test_candidate_windows_sit_on_the_neighbourhood_extremes():
    """Beside a depth edge (10 | 40) the low window centres on 10 and the high one on 40 on
    both sides of it, within the radius; farther away all three windows coincide."""
    from casstereo_core.candidates import candidate_hypotheses
    from casstereo_core.presets import load_preset
    spec = load_preset("light_cas_candidates").stages[2]
    center = torch.tensor([10.0] * 6 + [40.0] * 6).view(1, 1, 1, 12)
    own = residual_hypotheses(center, spec.planes, spec.interval, 192.0)
    h = candidate_hypotheses(own, center, spec, 192.0)
    low, mine, high = h.split(list(spec.windows), dim=1)
    assert h.shape == (1, spec.hypothesis_count, 1, 12) and torch.equal(mine, own)
    near = slice(6 - spec.candidate_radius, 6 + spec.candidate_radius)
    assert torch.allclose(low.mean(1)[0, 0, near], torch.tensor(10.0))
    assert torch.allclose(high.mean(1)[0, 0, near], torch.tensor(40.0))
    assert torch.allclose(low.mean(1)[..., 0], center[..., 0]) and torch.allclose(high.mean(1)[..., -1], center[..., -1])
    assert torch.allclose(low.diff(dim=1), torch.full_like(low.diff(dim=1), spec.interval))

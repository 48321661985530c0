import math

import pytest
import torch

from trajhf_rl.data.schema import empty_scenes
from trajhf_rl.data.style_stats import style_statistics, summarize


def _straight(v0: float, acc: float) -> torch.Tensor:
    t = torch.arange(1, 9) * 0.5
    x = v0 * t + 0.5 * acc * t**2
    return torch.stack([x, torch.zeros(8), torch.zeros(8)], -1)


def test_constant_speed_closed_form():
    td = empty_scenes(1)
    td["ego", "state"][0, 0] = 20.0
    td["future"][0] = _straight(20.0, 0.0)
    s = style_statistics(td)
    assert s["speed"].item() == pytest.approx(20.0)
    assert s["acc"].item() == pytest.approx(0.0, abs=1e-5)
    assert s["jerk"].item() == pytest.approx(0.0, abs=1e-5)
    assert math.isnan(s["headway"].item())  # no leader
    assert s["lane_change"].item() == 0


def test_constant_acceleration_closed_form():
    # segment speeds of x = v0 t + a t^2 / 2 are v0 + a (t_k - 0.25); v0 itself enters first
    td = empty_scenes(1)
    td["ego", "state"][0, 0] = 10.0
    td["future"][0] = _straight(10.0, 2.0)
    s = style_statistics(td)
    seg = 10.0 + 2.0 * (torch.arange(1, 9) * 0.5 - 0.25)
    assert s["speed"].item() == pytest.approx(seg.mean().item(), rel=1e-5)
    # mean acceleration telescopes: (v_8 - v_0) / (8 * 0.5)
    assert s["acc"].item() == pytest.approx((seg[-1].item() - 10.0) / 4.0, rel=1e-5)


def test_headway_to_leader():
    td = empty_scenes(1)
    td["ego", "state"][0, 0] = 20.0
    td["future"][0] = _straight(20.0, 0.0)
    td["ego", "size"][0] = torch.tensor([5.0, 2.0])
    td["agents", "mask"][0, 0] = True
    td["agents", "size"][0, 0] = torch.tensor([5.0, 2.0])
    td["agents", "pose"][0, 0] = torch.tensor([45.0, 0.5, 0.0])  # 40 m gap, same lane
    td["agents", "future"][0, 0] = _straight(20.0, 0.0)[:, :2] + torch.tensor([45.0, 0.5])
    td["agents", "future_mask"][0, 0] = True
    s = style_statistics(td)
    assert s["headway"].item() == pytest.approx(2.0)  # 40 m / 20 m/s at every step
    td["agents", "pose"][0, 0, 1] = 3.7  # next lane: not a leader
    td["agents", "future"][0, 0, :, 1] = 3.7
    assert math.isnan(style_statistics(td)["headway"].item())


def test_lane_change_and_grouped_input():
    td = empty_scenes(2)
    td["ego", "state"][:, 0] = 20.0
    traj = _straight(20.0, 0.0).expand(2, 3, 8, 3).clone()
    traj[0, 1, :, 1] = torch.linspace(0.4, 3.6, 8)
    s = style_statistics(td, traj)
    assert s.batch_size == (2, 3)
    assert s["lane_change"][0, 1].item() == 1 and s["lane_change"].sum().item() == 1
    summ = summarize(s)
    assert summ["speed"]["n"] == 6

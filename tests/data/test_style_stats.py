import math

import pytest
import torch

from trajhf_rl.data.schema import empty_scenes
from trajhf_rl.data.style_stats import plan_feature_names, plan_features, style_statistics, summarize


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


def _leader_scene():
    """The ego at 20 m/s and one car 40 m (bumper to bumper) ahead in its lane, recorded at 20 m/s."""
    td = empty_scenes(1)
    td["ego", "state"][0, 0] = 20.0
    td["future"][0] = _straight(20.0, 0.0)
    td["ego", "size"][0] = torch.tensor([5.0, 2.0])
    td["agents", "mask"][0, 0] = True
    td["agents", "size"][0, 0] = torch.tensor([5.0, 2.0])
    td["agents", "pose"][0, 0] = torch.tensor([45.0, 0.5, 0.0])
    td["agents", "future"][0, 0] = _straight(20.0, 0.0)[:, :2] + torch.tensor([45.0, 0.5])
    td["agents", "future_mask"][0, 0] = True
    return td


def test_headway_to_leader():
    td = _leader_scene()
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


def test_constant_velocity_agent_futures_ignore_the_recording():
    td = _leader_scene()
    td["agents", "velocity"][0, 0] = torch.tensor([20.0, 0.0])  # as fast as the ego at t = 0
    # the recording says the leader brakes to a stop; the constant-velocity projection does not read it
    td["agents", "future"][0, 0] = torch.tensor([45.0, 0.5]).expand(8, 2)
    assert style_statistics(td)["headway"].item() < 2.0
    assert style_statistics(td, agent_futures="constant_velocity")["headway"].item() == pytest.approx(2.0)
    with pytest.raises(ValueError, match="agent_futures"):
        style_statistics(td, agent_futures="oracle")


def test_plan_features_closed_form():
    td = empty_scenes(2)
    td["ego", "state"][:, 0] = 10.0
    traj = torch.stack([_straight(10.0, 0.0), _straight(10.0, 2.0)])
    traj[1, :, 1] = torch.linspace(0.4, 3.6, 8)  # the second one also changes lane
    f = plan_features(td, traj)
    names = plan_feature_names(8)
    assert f.shape == (2, len(names)) == (2, 17)
    col = {n: f[:, i] for i, n in enumerate(names)}
    assert col["speed"][0].item() == pytest.approx(1.0)  # 10 m/s / 10
    assert col["speed_change"][0].item() == pytest.approx(0.0, abs=1e-5)
    assert col["headway"][0].item() == pytest.approx(2.0)  # no leader counts as the 6 s cap, / 3
    assert col["speed_rel_traffic"][0].item() == 0.0  # no neighbours
    assert col["lateral"][1].item() == pytest.approx(1.2) and col["lane_change"].tolist() == [0.0, 1.0]
    # per-step accelerations of the constant-acceleration plan: the first step from v0 (a/2), then a, / 2
    seg = (traj[1, :, :2] - torch.cat([torch.zeros(1, 2), traj[1, :-1, :2]])).norm(dim=-1) / 0.5
    acc = torch.diff(torch.cat([torch.tensor([10.0]), seg])) / 0.5
    assert torch.allclose(f[1, 9:], acc / 2.0, atol=1e-4)
    assert torch.allclose(f[0, 9:], torch.zeros(8), atol=1e-4)
    with pytest.raises(ValueError, match=r"\[B, L, 2\|3\] with B = 2 scenes"):
        plan_features(td, traj[:1])

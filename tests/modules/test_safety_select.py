"""Safety selection of the samples before the EM aggregation, against hand-built scenes with known answers."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from trajhf_rl.data.schema import empty_scenes
from trajhf_rl.keys import SCENE
from trajhf_rl.modules.em import em_aggregate
from trajhf_rl.modules.safety_select import SELECT_TERMS, SafetySelectedPlanner

T = torch.arange(1, 9, dtype=torch.float32) * 0.5


def straight(speed: float, y: float = 0.0) -> torch.Tensor:
    return torch.stack([speed * T, torch.full_like(T, y), torch.zeros_like(T)], -1)


class Fixed(torch.nn.Module):
    """Stand-in planner: the same K given plans for every scene (``plan`` as a real planner's: EM of all)."""

    def __init__(self, plans):
        super().__init__()
        self.plans = torch.stack(plans)

    def sample(self, scenes, k, **kw):
        s = self.plans[:k].expand(scenes.batch_size[0], k, *self.plans.shape[1:]).clone()
        return TensorDict({"samples": s}, batch_size=scenes.batch_size)

    def plan(self, scenes, k, **kw):
        out = self.sample(scenes, k)
        out["plan"] = em_aggregate(out["samples"])[0]
        return out


def road(n: int):
    """Scenes with two 4 m lanes (y = 0 and 4), ego 5 x 2 m at 20 m/s."""
    td = empty_scenes(n)
    td[SCENE.ego_size][:] = torch.tensor([5.0, 2.0])
    td[SCENE.ego_state][:, 0] = 20.0
    xs = torch.linspace(-30, 90, td[SCENE.lanes].shape[-2])
    for i, y in enumerate((0.0, 4.0)):
        td[SCENE.lanes][:, i] = torch.stack([xs, torch.full_like(xs, y)], -1)
        td[SCENE.lanes_mask][:, i] = True
        td[SCENE.lane_width][:, i] = 4.0
    return td


def stopped_car(td, row: int, x: float, y: float = 0.0) -> None:
    td[SCENE.agents_mask][row, 0] = True
    td[SCENE.agents_pose][row, 0] = torch.tensor([x, y, 0.0])
    td[SCENE.agents_size][row, 0] = torch.tensor([5.0, 2.0])


def test_the_samples_that_pass_every_check_are_aggregated() -> None:
    plans = [straight(20.0), straight(20.0), straight(20.0), straight(7.0)]
    td = road(2)
    stopped_car(td, 1, 40.0)  # scene 1: only the 7 m/s plan stops short of the car
    out = SafetySelectedPlanner(Fixed(plans)).plan(td, 4)
    assert out["selected"].tolist() == [[True] * 4, [False, False, False, True]]
    assert out["safety_passed"].shape == (2, 4, len(SELECT_TERMS))
    assert torch.allclose(out["plan"][1, :, :2], straight(7.0)[:, :2], atol=1e-4)  # the safe one
    # where every sample passes, the plan is the wrapped planner's own
    assert torch.allclose(out["plan"][0, :, :2], Fixed(plans).plan(td[:1], 4)["plan"][0], atol=1e-5)


def test_without_a_fully_safe_sample_the_more_important_checks_decide() -> None:
    # sample 0 collides, sample 1 leaves the road (y = 9) but collides with nothing, sample 2 collides off the road
    plans = [straight(20.0), straight(7.0, y=9.0), straight(20.0, y=9.0)]
    td = road(1)
    stopped_car(td, 0, 40.0)
    stopped_car(td, 0, 40.0)
    td[SCENE.agents_mask][0, 1] = True  # a second stopped car on the off-road line
    td[SCENE.agents_pose][0, 1] = torch.tensor([40.0, 9.0, 0.0])
    td[SCENE.agents_size][0, 1] = torch.tensor([5.0, 2.0])
    out = SafetySelectedPlanner(Fixed(plans)).plan(td, 3)  # collision first: the one that hits nothing
    assert out["selected"].tolist() == [[False, True, False]]
    da_first = SafetySelectedPlanner(Fixed(plans), terms=("drivable_area", "collision")).plan(td, 3)
    assert da_first["selected"].tolist() == [[True, False, False]]  # on the road beats no collision now


def test_safety_select_rejects_unknown_checks() -> None:
    with pytest.raises(ValueError, match="safety selection terms"):
        SafetySelectedPlanner(Fixed([straight(1.0)]), terms=("speeding",))


def test_braked_paths_keep_the_path_and_brake_at_the_given_rate() -> None:
    from trajhf_rl.modules.safety_select import braked_paths

    curve = torch.stack([20.0 * T, 0.3 * T**2, torch.zeros_like(T)], -1)
    b = braked_paths(curve[None, None], torch.tensor([20.0]), decels=(4.0,))[0, 0]
    # distance along the path by time t: 20 t - 2 t^2 (closed form; at most the sample's own distance)
    poly = torch.cat([torch.zeros(1, 2), curve[:, :2]])
    seg = (poly[1:] - poly[:-1]).norm(dim=-1)
    stopped = torch.minimum(T, torch.tensor(5.0))
    s_want = 20.0 * stopped - 2.0 * stopped**2
    s_got = torch.cat([torch.zeros(1), (b[1:] - b[:-1]).norm(dim=-1)]).cumsum(0) + b[0].norm()
    assert torch.allclose(s_got, s_want, atol=0.05)
    # on the sample's path: each point's lateral offset is the path's at that x
    assert torch.allclose(b[:, 1], 0.3 * (b[:, 0] / 20.0) ** 2, atol=0.02)
    assert float(seg.sum()) > float(s_want[-1])  # the braked plan stops short of the sample's end


def test_brake_fallback_stops_short_when_no_sample_is_safe() -> None:
    """All samples run into a stopped car 40 m ahead: without the fallback the plan hits it; with it the
    plan is a braked retiming of the samples' path that passes the collision check, and where any sample
    passes every check the fallback changes nothing."""
    plans = [straight(20.0), straight(20.0, y=0.2), straight(19.0)]
    td = road(2)
    stopped_car(td, 0, 40.0)
    plain = SafetySelectedPlanner(Fixed(plans)).plan(td, 3)
    fb = SafetySelectedPlanner(Fixed(plans), fallback="brake").plan(td, 3)
    assert fb["fallback_used"].tolist() == [True, False] and not plain["fallback_used"].any()
    assert float(plain["plan"][0, -1, 0]) > 70.0  # the unsafe plan drives through the car
    assert float(fb["plan"][0, -1, 0]) < 40.0 - 5.0  # stops behind it (car centre 40 m, both 5 m long)
    ok = SafetySelectedPlanner(Fixed([fb["plan"][0]]), terms=("collision",)).passed(td[:1], fb["plan"][None, :1])
    assert bool(ok.all())
    assert torch.allclose(fb["plan"][1], plain["plan"][1])  # a scene with safe samples: unchanged
    with pytest.raises(ValueError, match="fallback 'swerve'"):
        SafetySelectedPlanner(Fixed(plans), fallback="swerve")

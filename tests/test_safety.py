"""The plan-level safety terms against hand-built scenes with known answers, and their weighted sum."""

from __future__ import annotations

import pytest
import torch

from trajhf_rl.data.schema import empty_scenes
from trajhf_rl.keys import SCENE
from trajhf_rl.safety import (
    SAFETY_TERMS,
    ComfortTerm,
    DrivableAreaTerm,
    NoCollisionTerm,
    SafeDistanceTerm,
    SafetyReward,
    TTCTerm,
    hard_states,
    safety_pass_share,
)

T = torch.arange(1, 9, dtype=torch.float32) * 0.5  # the 8 waypoints' times


def straight(speed: float, y: float = 0.0) -> torch.Tensor:
    return torch.stack([speed * T, torch.full_like(T, y), torch.zeros_like(T)], -1)


def scenes(*plans: torch.Tensor, speed: float = 20.0) -> object:
    """Scenes with two 4 m lanes (y = 0 and y = 4, x from -30 to 90 m), ego 5 x 2 m at ``speed``."""
    td = empty_scenes(len(plans))
    td[SCENE.ego_size][:] = torch.tensor([5.0, 2.0])
    td[SCENE.ego_state][:, 0] = speed
    s = td[SCENE.lanes].shape[-2]
    xs = torch.linspace(-30, 90, s)
    for i, y in enumerate((0.0, 4.0)):
        td[SCENE.lanes][:, i] = torch.stack([xs, torch.full_like(xs, y)], -1)
        td[SCENE.lanes_mask][:, i] = True
        td[SCENE.lane_width][:, i] = 4.0
    td["trajectory"] = torch.stack(plans)
    return td


def add_agent(td, row: int, slot: int, x: float, y: float, vx: float = 0.0, length: float = 5.0) -> None:
    td[SCENE.agents_mask][row, slot] = True
    td[SCENE.agents_pose][row, slot] = torch.tensor([x, y, 0.0])
    td[SCENE.agents_velocity][row, slot] = torch.tensor([vx, 0.0])
    td[SCENE.agents_size][row, slot] = torch.tensor([length, 2.0])


# ----------------------------------------------------------------------------- no collision


def test_no_collision_constant_velocity_agents() -> None:
    plan = straight(20.0)
    td = scenes(plan, plan, plan, plan, plan)
    add_agent(td, 1, 0, 40.0, 0.0)  # stopped in the lane: the plan drives through it
    add_agent(td, 2, 0, 40.0, 0.0, vx=20.0)  # ahead at the same speed: never closer
    add_agent(td, 3, 0, 40.0, 4.0)  # stopped in the next lane: passed beside it
    add_agent(td, 4, 3, 40.0, 0.0)
    td[SCENE.agents_mask][4, 3] = False  # padding is not an agent
    assert NoCollisionTerm()(td).tolist() == [1.0, 0.0, 1.0, 1.0, 1.0]


def test_no_collision_excludes_being_rear_ended() -> None:
    stop = torch.zeros(8, 3)  # the ego stands still
    td = scenes(stop, stop, speed=0.0)
    # runs into the ego from behind (first overlap at 1.0 s, 4 m behind): not the ego's fault, and its
    # constant-velocity path on through the ego afterwards does not count either
    add_agent(td, 0, 0, -20.0, 0.0, vx=16.0)
    add_agent(td, 1, 0, 20.0, 0.0, vx=-20.0)  # comes at it head-on, from ahead: counts
    assert NoCollisionTerm()(td).tolist() == [1.0, 0.0]


# ----------------------------------------------------------------------------- drivable area


def test_drivable_area_lanes_and_width() -> None:
    drift = straight(20.0)
    drift[:, 1] = torch.linspace(0.5, 6.5, 8)  # ends with its left corners at y = 7.5 > 6
    change = straight(20.0)
    change[:, 1] = torch.linspace(0.5, 4.0, 8)  # a lane change to y = 4
    td = scenes(straight(20.0), drift, change)
    assert DrivableAreaTerm()(td).tolist() == [1.0, 0.0, 1.0]


def test_drivable_area_open_ends_at_the_crop_box() -> None:
    fast = straight(30.0)  # reaches x = 120 m, beyond the lanes' last point at 90 m (+ 5 m margin)
    td = scenes(fast)
    assert DrivableAreaTerm()(td).tolist() == [1.0]  # the lane was cut by the crop box: the road goes on
    assert DrivableAreaTerm(open_x=None)(td).tolist() == [0.0]
    td[SCENE.lanes_mask][:, :, -3:] = False  # now the lanes end inside the box (x ~ 80 m)
    assert DrivableAreaTerm()(td).tolist() == [0.0]


# ----------------------------------------------------------------------------- time to collision


def test_ttc_catches_a_close_approach_that_does_not_collide() -> None:
    brake = torch.tensor([8.0, 14.0, 17.0, 17.0, 17.0, 17.0, 17.0, 17.0])
    plan = torch.stack([brake, torch.zeros(8), torch.zeros(8)], -1)
    td = scenes(plan, plan, plan)
    add_agent(td, 0, 0, 25.0, 0.0)  # stopped 25 m ahead: the ego's front stops 3 m short of its rear
    add_agent(td, 1, 0, 40.0, 0.0)  # farther: room to spare at the 0.9 s projection
    add_agent(td, 2, 0, -10.0, 0.0)  # behind: not checked
    # at the second waypoint (x = 14, 9 m/s) the 0.9 s projection puts the front at 24.6 > 22.5
    assert NoCollisionTerm()(td).tolist() == [1.0, 1.0, 1.0]
    assert TTCTerm()(td).tolist() == [0.0, 1.0, 1.0]
    assert TTCTerm(horizons=(0.3,))(td).tolist() == [1.0, 1.0, 1.0]
    assert TTCTerm(max_distance=5.0)(td).tolist() == [1.0, 1.0, 1.0]


# ----------------------------------------------------------------------------- safe distance


def test_safe_distance_closed_form_margin() -> None:
    # the ego at 20 m/s; reaction 0.5 s, braking 5 m/s^2: behind a car at its speed the margin is 10 m
    plan = straight(20.0)
    td = scenes(plan, plan, plan, plan, plan, plan)
    add_agent(td, 0, 0, 14.0, 0.0, vx=20.0)  # bumper gap 9 m < 10 m: too close
    add_agent(td, 1, 0, 16.0, 0.0, vx=20.0)  # 11 m: enough
    # 15 m/s: the margin is 10 + (400 - 225) / 10 = 27.5 m; the gap 35 - 5 t drops to it at t = 1.5 s,
    # while the plans' overlap and 0.9 s TTC checks still pass (15 m left at 4 s)
    add_agent(td, 2, 0, 40.0, 0.0, vx=15.0)
    add_agent(td, 3, 0, 60.0, 0.0, vx=15.0)  # 55 m: still 35 m at 4 s
    add_agent(td, 4, 0, -8.0, 0.0, vx=20.0)  # close behind: not the ego's margin to keep
    add_agent(td, 5, 0, 14.0, 4.0, vx=20.0)  # close, but in the next lane
    assert SafeDistanceTerm(reaction=0.5, braking=5.0)(td).tolist() == [0.0, 1.0, 0.0, 1.0, 1.0, 1.0]
    assert NoCollisionTerm()(td).tolist() == [1.0] * 6
    assert TTCTerm()(td)[2].item() == 1.0
    # the default 0.3 s of reaction leaves 6 m at equal speeds: the 9 m gap is enough
    assert SafeDistanceTerm()(td)[0].item() == 1.0
    # harder braking shrinks the closing part: 6 + 175 / 20 = 14.75 m, reached at t = 4.05 s
    assert SafeDistanceTerm(braking=10.0)(td)[2].item() == 1.0


def test_safe_distance_rejects_bad_parameters() -> None:
    with pytest.raises(ValueError, match="braking > 0"):
        SafeDistanceTerm(braking=0.0)


# ----------------------------------------------------------------------------- comfort


def test_comfort_from_the_current_speed() -> None:
    swerve = straight(20.0)
    swerve[:, 2] = 0.8 * torch.sin(T * 2)  # heading swinging at up to 1.6 rad/s
    td = scenes(straight(20.0), straight(20.0), swerve)
    td[SCENE.ego_state][1, 0] = 10.0  # starts at 10 m/s, plans 20: ~20 m/s^2 at the first step
    assert ComfortTerm()(td).tolist() == [1.0, 0.0, 0.0]
    loose = dict(lon_acc=(-100, 100), lat_acc=100, jerk=1e3, lon_jerk=1e3, yaw_acc=100, yaw_rate=100)
    assert ComfortTerm(bounds=loose)(td).tolist() == [1.0, 1.0, 1.0]


# ----------------------------------------------------------------------------- the weighted sum


class Const(torch.nn.Module):
    def __init__(self, values) -> None:
        super().__init__()
        self.values = torch.tensor(values)

    def forward(self, td):
        return self.values


def test_safety_reward_is_the_weighted_sum() -> None:
    td = scenes(straight(20.0), straight(20.0), straight(20.0))
    style = Const([0.2, 0.5, 0.9])
    terms = {"collision": Const([1.0, 0.0, 1.0]), "ttc": Const([1.0, 0.0, 0.0]), "comfort": Const([0.0, 1.0, 1.0])}
    r = SafetyReward(style, {"collision": 2.0, "ttc": 0.5, "comfort": 0.0}, terms=terms)
    expect = torch.tensor([0.2, 0.5 - 2.0 - 0.5, 0.9 - 0.5])
    assert torch.allclose(r(td), expect)
    assert set(r.terms) == {"collision", "ttc"}  # weight 0 leaves comfort out
    assert r.last == pytest.approx({"style": 1.6 / 3, "collision": 2 / 3, "ttc": 1 / 3})
    # no style reward: 1 + the penalties
    alone = SafetyReward(None, {"collision": 1.0}, terms=terms)
    assert alone(td).tolist() == [1.0, 0.0, 1.0]


def test_safety_reward_with_the_real_terms_penalises_the_collision() -> None:
    plan = straight(20.0)
    td = scenes(plan, plan)
    add_agent(td, 1, 0, 40.0, 0.0)
    r = SafetyReward(Const([0.7, 0.7]), dict.fromkeys(SAFETY_TERMS, 1.0))(td)
    # scene 1 fails collision, TTC and the safe distance (the stopped car ahead), nothing else
    assert torch.allclose(r, torch.tensor([0.7, 0.7 - 3.0]))


def test_safety_reward_rejects_bad_weights() -> None:
    with pytest.raises(ValueError, match="unknown safety term.*'speeding'"):
        SafetyReward(None, {"speeding": 1.0})
    with pytest.raises(ValueError, match="'ttc' must be a number >= 0"):
        SafetyReward(None, {"ttc": -1.0})


def test_terms_reject_a_bad_trajectory_shape() -> None:
    td = scenes(straight(20.0))
    td["trajectory"] = torch.zeros(1, 8, 2)
    for term in (NoCollisionTerm(), DrivableAreaTerm(), TTCTerm(), ComfortTerm()):
        with pytest.raises(ValueError, match=r"'trajectory' must be \[N, L, 3\].*\(1, 8, 2\)"):
            term(td)


# ----------------------------------------------------------------------------- hard states


class FixedPlanner(torch.nn.Module):
    """Stand-in planner whose K samples are given plans (the same for every scene)."""

    def __init__(self, plans: list[torch.Tensor]) -> None:
        super().__init__()
        self.plans = torch.stack(plans)

    def sample(self, scenes, k, generator=None):
        return {"samples": self.plans[:k].expand(scenes.batch_size[0], k, *self.plans.shape[1:])}


def test_safety_pass_share_counts_the_samples_that_pass_every_check() -> None:
    td = scenes(straight(20.0), straight(20.0), straight(20.0))
    add_agent(td, 1, 0, 40.0, 0.0)  # stopped car in the lane 40 m ahead: only the 8 m/s plan stops short of it
    add_agent(td, 2, 0, 20.0, 4.0, vx=10.0)  # a slower car ahead in the other lane: the lane change runs into it
    plans = [straight(20.0), straight(8.0), straight(20.0, y=4.0), straight(8.0, y=8.0)]
    share = safety_pass_share(FixedPlanner(plans), td, k=4, batch_size=2)
    # scene 0: the off-road plan (y = 8) fails; scene 1: also the 20 m/s plans; scene 2: the lane change too
    assert share.tolist() == [0.75, 0.25, 0.5]
    only_dac = safety_pass_share(FixedPlanner(plans), td, k=4, terms=("drivable_area",))
    assert only_dac.tolist() == [0.75, 0.75, 0.75]
    with pytest.raises(ValueError, match="non-empty subset"):
        safety_pass_share(FixedPlanner(plans), td, terms=("speeding",))


def test_hard_states_keep_every_unsafe_group_and_a_share_of_the_rest() -> None:
    share = torch.tensor([1.0] * 1000 + [0.0, 0.5])
    keep = hard_states(share, 0.2, generator=torch.Generator().manual_seed(0))
    assert keep[-2:].all()  # every group with a failing sample is kept
    assert 0.15 < keep[:1000].float().mean() < 0.25  # about 20 % of the all-pass ones
    assert not hard_states(share, 0.0)[:1000].any()
    with pytest.raises(ValueError, match=r"keep_passing must be in \[0, 1\]"):
        hard_states(share, 1.5)

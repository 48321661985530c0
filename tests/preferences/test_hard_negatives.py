import torch

from trajhf_rl.data.dataset import stack_scenes
from trajhf_rl.data.schema import SceneSchema, empty_scenes
from trajhf_rl.data.style_stats import style_statistics
from trajhf_rl.preferences.hard_negatives import KINDS, hard_negative_pairs, leader_projection, offlane, overstyled


def straight(n=3, v0=20.0, v=24.0):
    s = empty_scenes(n)
    s["ego", "state"][:, 0] = v0
    s["future"][..., 0] = v * 0.5 * torch.arange(1, 9.0)
    s["map", "lane_width"][:, 0] = 3.5
    s["map", "lanes_mask"][:, 0] = True
    return s


def test_overstyled_exaggerates_the_deviation_from_constant_velocity():
    s = straight()
    over = overstyled(s, s["future"], torch.full((3,), 2.0))
    # x_cv = 20 m/s * t; x_c = 24 m/s * t -> 20 + 2 * 4 = 28 m/s
    torch.testing.assert_close(over[..., 0], 28.0 * 0.5 * torch.arange(1, 9.0).expand(3, 8))
    v_over = style_statistics(s, over)["speed"]
    assert (v_over > style_statistics(s)["speed"]).all()


def test_offlane_ramps_to_one_and_a_half_lane_widths():
    s = straight()
    off = offlane(s, s["future"], torch.tensor([1.0, -1.0, 1.0]))
    torch.testing.assert_close(off[:, -1, 1], torch.tensor([5.25, -5.25, 5.25]))
    torch.testing.assert_close(off[:, 0, 1], torch.tensor([5.25, -5.25, 5.25]) / 8)


def test_overlap_ends_on_the_leaders_projection(highway_scenes):
    scenes = stack_scenes(highway_scenes[0], SceneSchema())
    n = scenes.batch_size[0]
    full = hard_negative_pairs(scenes, seed=1, min_change=0.0)
    assert full.batch_size[0] == 3 * n
    assert full["pref", "kind"].tolist() == [i for i in range(len(KINDS)) for _ in range(n)]
    torch.testing.assert_close(full["pref", "chosen"], torch.cat([scenes["future"]] * 3))
    lead, has = leader_projection(scenes, 8)
    assert has.any()
    ov = full["pref", "rejected"][2 * n :]
    torch.testing.assert_close(ov[has, -1, :2], lead[has, -1])  # ramp 1 at the last waypoint
    # normal driving is close to constant velocity: some over-styled negatives barely differ and are dropped
    pairs = hard_negative_pairs(scenes, seed=1)
    assert n <= pairs.batch_size[0] < 3 * n
    change = (pairs["pref", "rejected"][..., :2] - pairs["pref", "chosen"][..., :2]).norm(dim=-1).amax(-1)
    assert (change >= 0.5).all()

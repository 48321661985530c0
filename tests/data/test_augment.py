import numpy as np
import torch

from trajhf_rl.data.augment import mirror_scenes
from trajhf_rl.data.recording import render_raster
from trajhf_rl.data.schema import SceneSchema, empty_scenes
from trajhf_rl.data.style_stats import style_statistics
from trajhf_rl.keys import PREF


def _scene():
    td = empty_scenes(1)
    t = torch.arange(1, 9.0) * 0.5
    td["ego", "state"][0] = torch.tensor([20.0, 0.5, 0.02])
    td["ego", "size"][0] = torch.tensor([5.0, 2.0])
    td["future"][0] = torch.stack([20.0 * t, 0.4 * t, torch.full((8,), 0.05)], -1)
    td["agents", "mask"][0, 0] = True
    td["agents", "size"][0, 0] = torch.tensor([5.0, 2.0])
    td["agents", "pose"][0, 0] = torch.tensor([30.0, 1.0, 0.1])
    td["agents", "velocity"][0, 0] = torch.tensor([18.0, 0.5])
    td["agents", "future"][0, 0] = torch.stack([30 + 18 * t, 1 + 0.5 * t], -1)
    td["agents", "future_mask"][0, 0] = True
    td.set(PREF.chosen, td["future"].clone())
    return td


def test_mirror_negates_lateral_geometry_and_keeps_style():
    td = _scene()
    m = mirror_scenes(td)
    torch.testing.assert_close(m["future"][..., 1], -td["future"][..., 1])
    torch.testing.assert_close(m["future"][..., 2], -td["future"][..., 2])
    torch.testing.assert_close(m["agents", "velocity"][..., 0], td["agents", "velocity"][..., 0])
    torch.testing.assert_close(m["agents", "velocity"][..., 1], -td["agents", "velocity"][..., 1])
    torch.testing.assert_close(m.get(PREF.chosen), m["future"])
    torch.testing.assert_close(m["ego", "state"][0], td["ego", "state"][0] * torch.tensor([1.0, 1.0, -1.0]))
    a, b = style_statistics(td), style_statistics(m)
    for k in ("speed", "acc", "jerk", "headway"):
        torch.testing.assert_close(a[k], b[k])
    torch.testing.assert_close(mirror_scenes(m).to_dict(), td.to_dict())  # an involution


def test_mirrored_raster_is_the_raster_of_the_mirrored_scene():
    schema = SceneSchema()
    centre = np.stack([np.linspace(-20, 80, 50), np.full(50, 3.5)], 1)
    lane = (centre, centre + [0, 1.75], centre - [0, 1.75])
    agents = np.array([[25.0, 3.7, 0.1, 5.0, 2.0]])
    bev = render_raster(schema, [lane], agents, np.array([15.0]), np.array([5.0, 2.0]))
    mirrored_lane = tuple(p * [1, -1] for p in (centre, centre - [0, 1.75], centre + [0, 1.75]))
    bev_m = render_raster(schema, [mirrored_lane], agents * [1, -1, -1, 1, 1], np.array([15.0]), np.array([5.0, 2.0]))
    td = empty_scenes(1, schema)
    td["bev"][0] = torch.from_numpy(bev)
    assert torch.equal(mirror_scenes(td)["bev"][0], torch.from_numpy(bev_m))


def test_raster_speed_channel_clips_negative_and_high_speeds():
    """An agent with a slightly negative speed (highway-env's IDM braking a stopped car, seen on merge-v0)
    rasters as standing still, one above the scale as the top level; neither overflows the uint8 channel."""
    from trajhf_rl.data.schema import RASTER_CHANNELS, RASTER_SPEED_SCALE

    schema = SceneSchema()
    centre = np.stack([np.linspace(-20, 80, 50), np.full(50, 0.0)], 1)
    lane = (centre, centre + [0, 2.0], centre - [0, 2.0])
    agents = np.array([[20.0, 0.0, 0.0, 5.0, 2.0], [50.0, 0.0, 0.0, 5.0, 2.0]])
    bev = render_raster(schema, [lane], agents, np.array([-0.3, 2 * RASTER_SPEED_SCALE]), np.array([5.0, 2.0]))
    speed, occupied = bev[RASTER_CHANNELS.index("agent_speed")], bev[RASTER_CHANNELS.index("agents")] > 0
    assert speed.max() == 255 and occupied.sum() > 0
    assert set(np.unique(speed[occupied]).tolist()) == {0, 255}  # the stopped car 0, the fast one the top level

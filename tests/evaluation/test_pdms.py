import numpy as np
import pytest

from trajhf_rl.envs.closed_loop import EpisodeLog, box_corners, boxes_intersect
from trajhf_rl.evaluation.pdms import (
    comfortable,
    ego_progress,
    motion_signals,
    pdms_combine,
    score_episode,
    summarize,
)

DT = 0.1


def straight_log(frames=120, speed=20.0, start=20, plan_every=5, ref_speed=20.0, **flags) -> EpisodeLog:
    t = np.arange(frames) * DT
    ego = np.stack([speed * t, np.zeros(frames), np.zeros(frames), np.full(frames, speed), np.zeros(frames)], 1)
    arrays = {k: np.zeros(frames, bool) for k in ("offroad", "ttc_violation", "collision", "collision_any")}
    for k, frames_on in flags.items():
        arrays[k][frames_on] = True
    return EpisodeLog(
        seed=0,
        suite="test",
        dt=DT,
        start_frame=start,
        plan_frames=list(range(start, frames - 1, plan_every)),
        ego=ego,
        headway=np.full(frames, 2.0),
        reference_x=ref_speed * t,
        **arrays,
    )


def test_pdms_closed_form():
    assert pdms_combine(1, 1, 1, 1, 1) == 1.0
    assert pdms_combine(1, 1, 0.5, 0, 1) == pytest.approx((2.5 + 2) / 12)
    assert pdms_combine(1, 0, 1, 1, 1) == 0.0
    np.testing.assert_allclose(
        pdms_combine(np.ones(2), np.ones(2), np.array([1.0, 0.0]), np.ones(2), np.zeros(2)), [10 / 12, 5 / 12]
    )


def test_ego_progress_rules():
    assert ego_progress(40.0, 80.0) == 0.5
    assert ego_progress(90.0, 80.0) == 1.0  # faster than the reference: capped at 1
    assert ego_progress(3.0, 4.9) == 1.0  # both under 5 m
    assert ego_progress(-10.0, 50.0) == 0.0  # driving backwards makes no progress


def test_motion_signals_exact_on_constant_turn():
    t = np.arange(30) * DT
    v, w = 10.0, 0.2
    ego = np.stack([np.zeros_like(t), np.zeros_like(t), w * t, np.full_like(t, v)], 1)
    sig = motion_signals(ego, DT)
    np.testing.assert_allclose(sig["yaw_rate"], w, atol=1e-9)
    np.testing.assert_allclose(sig["lat_acc"], v * w, atol=1e-9)
    np.testing.assert_allclose(sig["lon_acc"], 0.0, atol=1e-9)
    assert comfortable(sig)
    ego[:, 2] = 1.2 * t  # yaw rate 1.2 rad/s > 0.95
    assert not comfortable(motion_signals(ego, DT))


@pytest.mark.parametrize(("acc", "ok"), [(2.0, True), (2.6, False), (-4.0, True), (-4.2, False)])
def test_comfort_longitudinal_bounds(acc, ok):
    t = np.arange(41) * DT
    ego = np.stack([np.zeros_like(t), np.zeros_like(t), np.zeros_like(t), 20 + acc * t], 1)
    assert comfortable(motion_signals(ego, DT)) is ok


def test_clean_straight_drive_scores_one():
    s = score_episode(straight_log())
    np.testing.assert_allclose(s.pdms, 1.0)


def test_collision_zeroes_nc_for_the_plans_of_the_last_4_seconds():
    log = straight_log(collision=[100])
    s = score_episode(log)
    frames = np.array(log.plan_frames)
    expected = np.where((frames < 100) & (frames + 40 >= 100), 0.0, 1.0)
    np.testing.assert_array_equal(s.nc, expected)
    assert (s.pdms[expected == 0] == 0).all()


def test_offroad_ttc_and_slow_progress():
    s = score_episode(straight_log(offroad=[60]))
    assert s.dac.min() == 0 and s.dac.max() == 1
    s = score_episode(straight_log(ttc_violation=[60]))
    assert s.ttc.min() == 0 and s.pdms.min() == pytest.approx(7 / 12)
    s = score_episode(straight_log(speed=10.0, ref_speed=20.0))
    np.testing.assert_allclose(s.ep[:5], 0.5)


def test_summarize_rates_and_headway():
    logs = [straight_log(), straight_log(collision=[100], collision_any=[100])]
    out = summarize(logs)
    assert out["episodes"] == 2 and out["collision_rate"] == 0.5 and out["collision_rate_any"] == 0.5
    assert out["mean_speed"] == pytest.approx(20.0)
    assert out["headway_median"] == pytest.approx(2.0)
    assert 0 < out["pdms"] < 1


def test_box_intersection_is_oriented():
    a = box_corners(0.0, 0.0, 0.0, 4.0, 2.0)
    # an axis-aligned bounding box of this rotated box would overlap a; the rotated box does not
    b = box_corners(2.3, 1.3, -np.pi / 4, 4.0, 0.2)  # a rod along x + y = 3.6, 0.42 m beyond a's corner
    lo = b.min(0)
    assert lo[0] < 2 and lo[1] < 1  # the bounding boxes overlap
    assert not boxes_intersect(a, b[None]).any()
    assert boxes_intersect(a, box_corners(2.0, 1.1, -np.pi / 4, 4.0, 0.2)[None]).all()
    c = box_corners(np.array([3.9, 0.0, -10.0]), np.array([0.0, 1.9, 0.0]), np.zeros(3), 4.0, 2.0)
    assert boxes_intersect(a, c).tolist() == [True, True, False]
